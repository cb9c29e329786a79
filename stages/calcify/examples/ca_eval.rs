//! Issue 8 acceptance figures on generated phantoms, with the truth mesh as the predicted heart:
//! `cargo run --release -p tavr-calcify --example ca_eval -- [--seed S] [--size small|full] I...`
//! prints one line per study (segmentation and mesh Dice, collisions, min scaled Jacobian,
//! shared nodes per kept component, seconds per step).

use std::process::ExitCode;
use std::time::Instant;

use tavr_calcify::grid::Grid;
use tavr_calcify::{CaMeshParams, CaSegmentParams, ca_mesh, ca_segment, metrics};
use tavr_phantom::{PhantomParams, Size, generate_study};
use tavr_template::Resolution;
use tavr_tetgen_sys::WorkerCommand;

fn main() -> ExitCode {
    // Worker mode: this binary re-executed by tetrahedralize().
    if std::env::var_os(tavr_tetgen_sys::ENV_REQUEST).is_some() {
        return tavr_tetgen_sys::worker_main();
    }
    let args = parse_args();
    let worker = WorkerCommand::new(std::env::current_exe().expect("exe"), Vec::<String>::new());
    for &i in &args.idx {
        let s = generate_study(
            i,
            &PhantomParams {
                seed: args.seed,
                size: args.size,
                resolution: args.resolution,
            },
        )
        .expect("phantom");
        let g = Grid::new(s.params.dims, s.params.affine).expect("grid");
        if std::env::var_os("CA_EDGES").is_some() {
            print_edges(&s);
            continue;
        }
        let heart = &s.patient.mesh;
        let ct: Vec<f32> = s.ct.iter().map(|&v| f32::from(v)).collect();
        let t0 = Instant::now();
        let mut sp = CaSegmentParams::default();
        if let Some(v) = std::env::var("CA_LEVEL").ok().and_then(|v| v.parse().ok()) {
            sp.island_level = Some(v);
        }
        let (mask, seg) = ca_segment(&ct, &g, heart, &sp).expect("seg");
        let t_seg = t0.elapsed().as_secs_f64();
        if args.seg_only {
            print_segmentation(&s, &mask, &seg);
            continue;
        }
        let t1 = Instant::now();
        let mp = mesh_params_from_env();
        let r = ca_mesh(&s.id, &mask, &g, heart, &mp, &worker);
        let t_mesh = t1.elapsed().as_secs_f64();
        let truth: Vec<bool> = s.ca_mask.iter().map(|&v| v > 0).collect();
        let heart_v = metrics::voxelise_mesh(heart, None, &g);
        let truth_out: Vec<bool> = truth.iter().zip(&heart_v).map(|(t, h)| *t && !*h).collect();
        let segb: Vec<bool> = mask.iter().map(|&v| v > 0).collect();
        let n_truth = truth.iter().filter(|b| **b).count();
        let n_truth_out = truth_out.iter().filter(|b| **b).count();
        let blood = s.params.hu.blood;
        let head = format!(
            "{} blood {blood:.0} noise {:.0} nodules {} truth {n_truth} (outside heart {n_truth_out}) blood~ {} thr {:.0} seg {} segDSC {:.3}",
            s.id,
            s.params.noise_sigma_hu,
            s.params.nodules.len(),
            seg.blood.as_ref().map_or("-".into(), |b| format!(
                "{:.0}±{:.0}",
                b.median_hu, b.sigma_hu
            )),
            seg.hu_seed,
            seg.n_voxels,
            metrics::dice(&segb, &truth),
        );
        match r {
            Err(e) => println!("{head} | ERROR {e}"),
            Ok(r) => {
                let masks = Masks {
                    truth: &truth,
                    truth_out: &truth_out,
                    segb: &segb,
                    heart_v: &heart_v,
                };
                let vox = print_mesh_line(&head, &r, &g, &masks, (t_seg, t_mesh));
                if std::env::var_os("CA_LOSS").is_some() {
                    print_loss(heart, &g, &masks, &vox);
                }
                if std::env::var_os("CA_VERBOSE").is_some() {
                    let sm = &r.summary;
                    println!(
                        "  subtracted {} rays {} valid {} dropped {:.1} mm³",
                        sm.subtracted_voxels, sm.rays_cast, sm.valid_rays, sm.dropped_volume_mm3
                    );
                    for c in &sm.components {
                        println!("  {c:?}");
                    }
                }
            }
        }
    }
    ExitCode::SUCCESS
}

/// The command line: `[--seed S] [--size small|full] [--seg-only] [--fine] I...`.
struct Args {
    seed: u64,
    size: Size,
    idx: Vec<usize>,
    seg_only: bool,
    resolution: Resolution,
}

fn parse_args() -> Args {
    let mut seed = 7u64;
    let mut size = Size::Small;
    let mut idx: Vec<usize> = Vec::new();
    let mut seg_only = false;
    let mut resolution = Resolution::Coarse;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seed" => seed = args.next().and_then(|s| s.parse().ok()).expect("--seed N"),
            "--seg-only" => seg_only = true,
            "--fine" => resolution = Resolution::Fine,
            "--size" => {
                size = args
                    .next()
                    .and_then(|s| s.parse().ok())
                    .expect("--size small|full")
            }
            x => idx.push(x.parse().expect("study index")),
        }
    }
    Args {
        seed,
        size,
        idx,
        seg_only,
        resolution,
    }
}

/// `CA_EDGES`: the mean surface edge length of the aortic wall and a leaflet.
fn print_edges(s: &tavr_phantom::Study) {
    let m = &s.patient.mesh;
    for name in ["AORTA", "LEAFLET1"] {
        let c = m.component_index(name).expect("comp");
        let tris = m.outer_surface(Some(c));
        let mut l = 0.0;
        for t in &tris {
            let p = t.map(|v| m.nodes[v as usize]);
            l += (0..3)
                .map(|k| {
                    let (a, b) = (p[k], p[(k + 1) % 3]);
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
                })
                .sum::<f64>()
                / 3.0;
        }
        println!(
            "{name}: mean surface edge {:.2} mm over {} tris",
            l / tris.len() as f64,
            tris.len()
        );
    }
}

/// `--seg-only`: one line on the segmentation alone.
fn print_segmentation(s: &tavr_phantom::Study, mask: &[i16], seg: &tavr_calcify::CaSegmentSummary) {
    let truth: Vec<bool> = s.ca_mask.iter().map(|&v| v > 0).collect();
    let segb: Vec<bool> = mask.iter().map(|&v| v > 0).collect();
    println!(
        "{} blood {:.0} noise {:.0} nodules {:?} truth {} blood~ {:?} thr {:.0} seeds {} grown {} seg {} segDSC {:.3}",
        s.id,
        s.params.hu.blood,
        s.params.noise_sigma_hu,
        s.params
            .nodules
            .iter()
            .map(|n| n.hu as i64)
            .collect::<Vec<_>>(),
        truth.iter().filter(|b| **b).count(),
        seg.blood
            .as_ref()
            .map(|b| (b.median_hu as i64, b.sigma_hu as i64, b.samples)),
        seg.hu_seed,
        seg.n_band_voxels,
        seg.n_grown_voxels,
        seg.n_voxels,
        metrics::dice(&segb, &truth)
    );
}

/// The meshing parameters, with the `CA_*` environment overrides.
fn mesh_params_from_env() -> CaMeshParams {
    let mut mp = CaMeshParams::default();
    if let Some(v) = std::env::var("CA_HM").ok().and_then(|v| v.parse().ok()) {
        mp.heart_margin_mm = v;
    }
    if let Some(v) = std::env::var("CA_SLIVER").ok().and_then(|v| v.parse().ok()) {
        mp.sliver_sj_min = v;
    }
    if let Some(v) = std::env::var("CA_OPT").ok().and_then(|v| v.parse().ok()) {
        mp.optimise_sj = v;
    }
    let envf = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = envf("CA_RAY") {
        mp.ray_max_mm = v;
    }
    if let Some(v) = envf("CA_ALIGN") {
        mp.align_angle_deg = v;
    }
    if let Some(v) = envf("CA_OVER") {
        mp.overshoot_mm = v;
    }
    if let Some(v) = envf("CA_SLACK") {
        mp.extend_slack_mm = v;
    }
    if let Some(v) = envf("CA_CONFORM") {
        mp.conform_mm = v;
    }
    if let Some(v) = envf("CA_CLOSE") {
        mp.closing_mm = v;
    }
    if let Ok(sw) = std::env::var("CA_SWITCHES") {
        mp.switches = sw;
    }
    mp
}

/// The CT-grid masks a study's figures compare.
struct Masks<'a> {
    truth: &'a [bool],
    /// Truth outside the heart mesh.
    truth_out: &'a [bool],
    /// The segmentation.
    segb: &'a [bool],
    /// The heart mesh voxelised.
    heart_v: &'a [bool],
}

/// The mesh figures after `head`; returns the calcium mesh voxelised on `g`.
fn print_mesh_line(
    head: &str,
    r: &tavr_calcify::CaMeshResult,
    g: &Grid,
    m: &Masks<'_>,
    (t_seg, t_mesh): (f64, f64),
) -> Vec<bool> {
    let (truth, truth_out, segb, heart_v) = (m.truth, m.truth_out, m.segb, m.heart_v);
    let sm = &r.summary;
    let ca_c = r.merged.component_index("CA").expect("CA");
    let vox = metrics::voxelise_mesh(&r.merged, Some(ca_c), g);
    let kept: Vec<usize> = sm
        .components
        .iter()
        .filter(|c| c.kept)
        .map(|c| c.shared_nodes)
        .collect();
    let dropped = sm.components.iter().filter(|c| !c.kept).count();
    let timings: Vec<String> = sm
        .timings
        .iter()
        .map(|(k, v)| format!("{k}={v:.2}"))
        .collect();
    println!(
        "{head} | tets {} DSC truth {:.3} truth-heart {:.3} seg-heart {:.3} collisions {} minAngle {:.1} minSJ {:.3} nonpos {} slivers -{}/-{} moves {} pushed {} left {:?} shared {:?} dropped {dropped} seg {t_seg:.2}s mesh {t_mesh:.2}s [{}] {}",
        sm.n_ca_tets,
        metrics::dice(&vox, truth),
        metrics::dice(&vox, truth_out),
        metrics::dice(
            &vox,
            &segb
                .iter()
                .zip(heart_v)
                .map(|(a, h)| *a && !*h)
                .collect::<Vec<_>>()
        ),
        sm.n_collisions,
        sm.surface_min_angle_deg,
        sm.min_scaled_jacobian,
        sm.n_nonpositive_jacobian,
        sm.slivers.flipped,
        sm.slivers.capped,
        sm.slivers.node_moves,
        sm.slivers.push_out_moves,
        sm.slivers.remaining_by_boundary_faces,
        kept,
        timings.join(" "),
        sm.note.as_deref().unwrap_or(""),
    );
    vox
}

/// `CA_LOSS`: where the Dice against the truth is lost.
fn print_loss(heart: &tavr_mesh::Mesh, g: &Grid, m: &Masks<'_>, vox: &[bool]) {
    let (truth, segb) = (m.truth, m.segb);
    let n_truth = truth.iter().filter(|b| **b).count();
    // Where the Dice against the truth is lost, on the CT grid: truth voxels the
    // mesh misses (not segmented / segmented but within 0.6 mm of the heart
    // surface / segmented and further out) and mesh voxels outside the truth
    // (segmented / not segmented).
    let surf = heart.outer_surface(None);
    let bvh = tavr_calcify::bvh::Bvh::new(heart.nodes.clone(), surf);
    let near = |n: usize| {
        let x = g.world(g.ijk(n).map(|v| v as f64));
        bvh.closest(x, 0.6).is_some()
    };
    let (mut miss_seg, mut miss_near, mut miss_far, mut extra_seg, mut extra) = (0, 0, 0, 0, 0);
    for n in 0..truth.len() {
        if truth[n] && !vox[n] {
            if !segb[n] {
                miss_seg += 1;
            } else if near(n) {
                miss_near += 1;
            } else {
                miss_far += 1;
            }
        } else if vox[n] && !truth[n] {
            if segb[n] {
                extra_seg += 1;
            } else {
                extra += 1;
            }
        }
    }
    println!(
        "  loss: truth {n_truth} mesh {} seg {} | missed: unsegmented {miss_seg}, segmented near heart {miss_near}, segmented far {miss_far} | extra: segmented {extra_seg}, unsegmented {extra}",
        vox.iter().filter(|b| **b).count(),
        segb.iter().filter(|b| **b).count()
    );
}
