//! The frame-alone mesh-convergence check (issue 25, item 2; stages/deck/README.md, "Frame mesh
//! and its convergence"): crimps the template deck's frame in CalculiX (nonlinear static,
//! austenite elasticity of the deck's Nitinol, `tavr_deck::frame_check`) for each mesh given as
//! `WIDTHxTHICKNESSxSEGMENTS` (default: the template's 3x3x5, then 4x4x5 and 3x3x10) and prints
//! the radial force per diameter and its change against the first mesh.
//!
//! `cargo run --release -p tavr-deck --example frame_convergence -- [--keep DIR] [--threads N] [--c3d8i] [3x3x10 …]`
//! (`--c3d8i`: incompatible-mode hexes instead of C3D8R, the bending-accurate reference).

use tavr_deck::frame_check::{self, FrameCheckParams, FrameCheckResult, FrameElement};
use tavr_deck::stent::StentParams;

fn parse_mesh(s: &str) -> Option<(usize, usize, usize)> {
    let v: Vec<usize> = s
        .split('x')
        .map(|t| t.parse().ok())
        .collect::<Option<_>>()?;
    (v.len() == 3).then(|| (v[0], v[1], v[2]))
}

fn main() {
    let mut keep: Option<std::path::PathBuf> = None;
    let mut threads = 2;
    let mut element = FrameElement::C3D8R;
    let mut meshes = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--keep" => keep = args.next().map(Into::into),
            "--threads" => threads = args.next().and_then(|t| t.parse().ok()).unwrap_or(2),
            "--c3d8i" => element = FrameElement::C3D8I,
            m => match parse_mesh(m) {
                Some(x) => meshes.push(x),
                None => {
                    eprintln!("not a mesh `WIDTHxTHICKNESSxSEGMENTS`: {m}");
                    std::process::exit(2);
                }
            },
        }
    }
    if meshes.is_empty() {
        let d = StentParams::default();
        let (w, t, m) = (
            d.width_divisions,
            d.thickness_divisions,
            d.segments_per_strut,
        );
        meshes = vec![(w, t, m), (w + 1, t + 1, m), (w, t, 2 * m)];
    }
    let mut results: Vec<FrameCheckResult> = Vec::new();
    for &(w, t, m) in &meshes {
        let p = FrameCheckParams {
            stent: StentParams {
                width_divisions: w,
                thickness_divisions: t,
                segments_per_strut: m,
                ..StentParams::default()
            },
            threads,
            element,
            ..FrameCheckParams::default()
        };
        let tmp = tempfile::tempdir().expect("temporary directory");
        let dir = match &keep {
            Some(k) => {
                let d = k.join(format!("{w}x{t}x{m}-{}", element.name()));
                std::fs::create_dir_all(&d).expect("--keep directory");
                d
            }
            None => tmp.path().to_path_buf(),
        };
        match frame_check::run(&p, &dir) {
            Ok(r) => {
                println!(
                    "{w}x{t}x{m}: {} nodes, {} {}, ccx {:.0} s",
                    r.n_nodes,
                    r.n_elements,
                    element.name(),
                    r.wall_time_s
                );
                results.push(r);
            }
            Err(e) => {
                eprintln!("{w}x{t}x{m}: {e}");
                std::process::exit(1);
            }
        }
    }
    let base = &results[0];
    println!();
    println!(
        "| mesh (w x t x seg) | hexes | outer diameter (mm) | achieved (mm) | radial force (N) | change vs first |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    for r in &results {
        for (f, f0) in r.forces.iter().zip(&base.forces) {
            println!(
                "| {}x{}x{} | {} | {} | {:.3} | {:.4} | {:+.2} % |",
                r.width_divisions,
                r.thickness_divisions,
                r.segments_per_strut,
                r.n_elements,
                f.outer_diameter_mm,
                f.achieved_outer_diameter_mm,
                f.radial_force_n,
                100.0 * (f.radial_force_n / f0.radial_force_n - 1.0)
            );
        }
    }
    println!();
    println!(
        "{}",
        serde_json::to_string(&results).expect("results as JSON")
    );
}
