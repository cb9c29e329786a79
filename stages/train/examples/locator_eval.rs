//! Locator error on generated phantoms: the blood-pool centroid against the atlas locator
//! ([`tavr_volume::locator`]), each measured from the truth centre (bounding-box centre of the
//! truth mesh), with the atlas built from another cohort.
//! `cargo run --release -p tavr-train --example locator_eval -- ATLAS_COHORT_DIR EVAL_COHORT_DIR [OUT.nii.gz]`
//! (cohort dirs as `pipeline phantom` writes them: `phantom-*/ct.nii.gz`, `phantom-*/truth/mesh.vtu`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use tavr_train::data::{LabelledStudy, bbox_centre, build_atlas};
use tavr_train::labels::Truth;
use tavr_volume::{AutoCentreParams, ReadOptions, auto_centre};

fn studies(dir: &Path) -> Vec<LabelledStudy> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("cohort dir")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("ct.nii.gz").exists())
        .collect();
    v.sort();
    v.into_iter()
        .map(|p| LabelledStudy {
            id: p
                .file_name()
                .expect("study dir")
                .to_string_lossy()
                .into_owned(),
            ct: p.join("ct.nii.gz"),
            truth: Truth::Mesh(p.join("truth/mesh.vtu")),
        })
        .collect()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (train, eval) = (studies(Path::new(&args[0])), studies(Path::new(&args[1])));
    let p = AutoCentreParams::default();
    let t0 = Instant::now();
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fea_templates/default-coarse");
    let template = tavr_template::bundle::Bundle::load(&bundle)
        .expect("shipped coarse bundle")
        .mesh;
    let atlas = build_atlas(&train, &template, &p).expect("atlas");
    println!(
        "atlas from {} studies in {:.1} s",
        train.len(),
        t0.elapsed().as_secs_f64()
    );
    if let Some(out) = args.get(2) {
        atlas.write(Path::new(out)).expect("write atlas");
    }
    let (mut e_pool, mut e_atlas) = (Vec::new(), Vec::new());
    for s in &eval {
        let truth = tavr_mesh::vtu::read_vtu(s.truth.path()).expect("truth");
        let c = bbox_centre(&truth.nodes);
        let vol = tavr_volume::read_volume(&s.ct, &ReadOptions::default()).expect("ct");
        let (pool, _) = auto_centre(&vol, &p).expect("pool");
        let t = Instant::now();
        let m = atlas.locate(&vol, &p).expect("locate");
        let dt = t.elapsed().as_secs_f64();
        let (a, b) = (dist(pool, c), dist(m.centre, c));
        println!(
            "{}: blood pool {a:.1} mm, atlas {b:.1} mm (score {:.2}, {dt:.2} s); atlas − truth {:?}",
            s.id,
            m.score,
            [0, 1, 2].map(|i| ((m.centre[i] - c[i]) * 10.0).round() / 10.0)
        );
        e_pool.push(a);
        e_atlas.push(b);
    }
    let stats = |v: &[f64]| {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt();
        let max = v.iter().cloned().fold(0.0, f64::max);
        format!("{m:.2} ± {sd:.2} mm (max {max:.1})")
    };
    println!(
        "blood-pool centroid: {}; atlas: {}",
        stats(&e_pool),
        stats(&e_atlas)
    );
}
