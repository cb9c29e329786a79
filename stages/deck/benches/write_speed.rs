//! Write speed of the deck stage on a ≈ 150k-node heart, against meshio's Abaqus writer on the
//! same mesh (issue 9 acceptance: ≥ 5× faster), measured in the same run:
//!
//! ```text
//! cargo bench -p tavr-deck --bench write_speed [-- --runs N] [--bundle DIR] [--no-meshio]
//! ```
//!
//! Ours is the whole `deck_stage` (template load, split, node swap, rule check, strict
//! read-back and comparison, atomic writes of `tavr.inp` and `deck.json`); meshio's is
//! `meshio.write(..., file_format="abaqus")` of the deck as meshio reads it
//! (benches/meshio_write.py, best of the same number of runs). The ratio is printed when meshio
//! is importable (`/var/tmp/venv/bin/python` if present, else `python3`); the exit status is 1
//! when it is below 5. `--bundle DIR` keeps the generated 150k-node bundle in DIR and reuses it
//! (for profiling: `valgrind --tool=callgrind target/release/deps/write_speed-… --bench --bundle DIR --no-meshio --runs 1`).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

use tavr_deck::{DeckParams, TemplateDeckParams, deck_stage};
use tavr_template::bundle::{self, Bundle};
use tavr_template::{Grid, Resolution, procedural};

/// The fine grid with 252 instead of 180 columns: 159,753 deck nodes (heart, stent, crimper).
fn build_bundle(dir: &Path) {
    let g = Grid {
        n_theta: 252,
        ..Grid::for_resolution(Resolution::Fine)
    };
    let t = procedural::build_with(
        &Default::default(),
        g,
        &Default::default(),
        Resolution::Fine,
    );
    bundle::write_bundle(dir, &t).expect("bundle");
    let b = Bundle::load(dir).expect("load");
    tavr_deck::template_deck::write(&b, &TemplateDeckParams::default()).expect("template deck");
}

fn python() -> String {
    let venv = "/var/tmp/venv/bin/python";
    if Path::new(venv).exists() {
        venv.into()
    } else {
        "python3".into()
    }
}

fn main() -> ExitCode {
    let mut runs = 5usize;
    let mut keep: Option<PathBuf> = None;
    let mut meshio = true;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--runs" => runs = args.next().and_then(|v| v.parse().ok()).expect("--runs N"),
            "--bundle" => keep = Some(PathBuf::from(args.next().expect("--bundle DIR"))),
            "--no-meshio" => meshio = false,
            _ => {} // `cargo bench` passes --bench
        }
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = keep.unwrap_or_else(|| tmp.path().join("bundle"));
    if !dir.join(bundle::MANIFEST).exists() {
        let t0 = Instant::now();
        build_bundle(&dir);
        eprintln!(
            "built the benchmark bundle in {:.1} s",
            t0.elapsed().as_secs_f64()
        );
    }
    let b = Bundle::load(&dir).expect("load bundle");
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).expect("out dir");
    let mut ours = f64::INFINITY;
    let mut summary = None;
    for _ in 0..runs {
        let t0 = Instant::now();
        summary = Some(
            deck_stage(
                &b.mesh,
                &b,
                &DeckParams::default(),
                &tavr_deck::Provenance {
                    study: "bench".into(),
                    cohort: None,
                    model_digest: None,
                    generator: "write_speed bench".into(),
                },
                &out,
            )
            .expect("deck"),
        );
        ours = ours.min(t0.elapsed().as_secs_f64());
    }
    let s = summary.expect("at least one run");
    let deck = out.join("tavr.inp");
    let bytes = std::fs::metadata(&deck).map(|m| m.len()).unwrap_or(0);
    println!(
        "tavr-deck deck_stage: {} nodes, {} elements, {:.1} MB: best of {runs}: {ours:.3} s",
        s.n_nodes,
        s.n_elements,
        bytes as f64 / 1e6
    );
    let ours_row = format!("{ours:.3} s ({:.1} MB)", bytes as f64 / 1e6);
    let row = |theirs: &str, ratio: &str| {
        println!(
            "@row\tdeck stage, {} nodes (best of {runs})\t{ours_row}\t{theirs}\t{ratio}\t≥ 5× meshio",
            s.n_nodes
        );
    };
    if !meshio {
        row("skipped (--no-meshio)", "");
        return ExitCode::SUCCESS;
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/meshio_write.py");
    let py = python();
    let o = Command::new(&py)
        .arg(&script)
        .arg(&deck)
        .arg(out.join("meshio.inp"))
        .arg(runs.to_string())
        .output();
    let theirs: f64 = match o {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
            .trim()
            .parse()
            .expect("seconds"),
        Ok(o) => {
            let why = String::from_utf8_lossy(&o.stderr)
                .trim()
                .lines()
                .last()
                .unwrap_or("")
                .to_string();
            eprintln!("SKIP ratio: {py} {} failed: {why}", script.display());
            row(&format!("skipped: {why}"), "");
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            eprintln!("SKIP ratio: cannot run {py}: {e}");
            row(&format!("skipped: {e}"), "");
            return ExitCode::SUCCESS;
        }
    };
    let ratio = theirs / ours;
    row(
        &format!("{theirs:.3} s (meshio {})", meshio_version(&py)),
        &format!("{ratio:.1}× faster"),
    );
    println!(
        "meshio {} abaqus writer: best of {runs}: {theirs:.3} s; tavr-deck is {ratio:.1}x faster (target >= 5x)",
        meshio_version(&py)
    );
    if ratio >= 5.0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

fn meshio_version(py: &str) -> String {
    Command::new(py)
        .args(["-c", "import meshio; print(meshio.__version__)"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}
