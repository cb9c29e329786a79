//! The image-consistency gates on a generated phantom study: its truth mesh passes every gate;
//! each gate fails on a study made to violate it (issue 24: "each gate has a test with a study
//! it fails").

use std::sync::OnceLock;

use tavr_phantom::{PhantomParams, Size, Study, generate_study};
use tavr_qc::{QcParams, QcReport, qc};
use tavr_template::{Resolution, procedural};
use tavr_volume::Volume;

fn study() -> &'static (Study, procedural::Template) {
    static S: OnceLock<(Study, procedural::Template)> = OnceLock::new();
    S.get_or_init(|| {
        let p = PhantomParams {
            seed: 41,
            size: Size::Small,
            resolution: Resolution::Coarse,
        };
        (
            generate_study(0, &p).expect("phantom"),
            procedural::build(Resolution::Coarse),
        )
    })
}

fn volume(s: &Study, f: impl Fn(f32) -> f32) -> Volume {
    let data = s.ct.iter().map(|&v| f(v as f32)).collect();
    Volume::new(s.params.dims, data, s.params.affine).expect("volume")
}

fn run(mesh: &tavr_mesh::Mesh, ct: &Volume) -> QcReport {
    let (s, t) = study();
    qc(
        mesh,
        &t.mesh,
        &s.patient.landmarks,
        Some(ct),
        &QcParams::default(),
    )
    .expect("qc")
}

fn failed_with(r: &QcReport, what: &str) -> bool {
    r.failures.iter().any(|f| f.contains(what))
}

#[test]
fn the_truth_mesh_passes_every_gate() {
    let (s, _) = study();
    let r = run(&s.patient.mesh, &volume(s, |v| v));
    assert!(r.passed, "{:?} {:?}", r.failures, r.image);
    let im = r.image.expect("image checks");
    assert!(im.wall_on_edge_fraction > 0.7, "{im:?}");
    assert!(im.inside_scan_fraction > 0.99, "{im:?}");
}

#[test]
fn a_mesh_20_mm_off_its_root_fails_the_edge_gate() {
    // The whole truth mesh moved 20 mm towards the apex and left: valid, plausible in size,
    // but its wall no longer separates the root's blood from the tissue around it.
    let (s, _) = study();
    let mut m = s.patient.mesh.clone();
    m.map_nodes(|x| [x[0] + 12.0, x[1], x[2] - 16.0]);
    let r = run(&m, &volume(s, |v| v));
    assert!(!r.passed);
    assert!(
        failed_with(&r, "aortic wall is not on the lumen's edge"),
        "{:?} {:?}",
        r.failures,
        r.image
    );
}

#[test]
fn an_unenhanced_scan_fails_the_lumen_gate() {
    // Issue 24's non-contrast case: every voxel above 150 HU set to 40 HU.
    let (s, _) = study();
    let r = run(
        &s.patient.mesh,
        &volume(s, |v| if v > 150.0 { 40.0 } else { v }),
    );
    assert!(
        failed_with(&r, "predicted aortic lumen is not contrast blood"),
        "{:?}",
        r.failures
    );
    // Brighter than unenhanced blood is no neighbour's contrast: no bright-wall flag.
    assert!(
        !r.failures
            .iter()
            .chain(&r.warnings)
            .any(|f| f.contains("brighter than the lumen")),
        "{:?} {:?}",
        r.failures,
        r.warnings
    );
}

#[test]
fn a_myocardium_in_the_blood_pool_fails_the_myocardium_gate() {
    // The scan's myocardium opacified like blood (every voxel in 60–200 HU set to 420 HU): the
    // LV elements now lie in "contrast", which no arterial-phase myocardium is.
    let (s, _) = study();
    let r = run(
        &s.patient.mesh,
        &volume(s, |v| {
            if (60.0..=200.0).contains(&v) {
                420.0
            } else {
                v
            }
        }),
    );
    assert!(
        failed_with(&r, "LV myocardium is not at myocardial HU"),
        "{:?} {:?}",
        r.failures,
        r.image
    );
}

#[test]
fn a_mesh_outside_the_scan_fails() {
    let (s, _) = study();
    let mut m = s.patient.mesh.clone();
    m.map_nodes(|x| [x[0], x[1], x[2] + 400.0]);
    let r = run(&m, &volume(s, |v| v));
    assert!(failed_with(&r, "lie outside the scan"), "{:?}", r.failures);
}

/// The truth mesh's aortic wall element centroids (world RAS mm).
fn wall_centroids(m: &tavr_mesh::Mesh) -> Vec<[f64; 3]> {
    let aorta = m.component_index("AORTA").expect("AORTA");
    m.component_elements(aorta)
        .map(|e| {
            let x = m.elements[e as usize].coords(&m.nodes);
            let k = x.len() as f64;
            [0, 1, 2].map(|a| x.iter().map(|p| p[a]).sum::<f64>() / k)
        })
        .collect()
}

/// The aortic wall's axis: the principal direction of its element centroids (the root and
/// ascending aorta are longer than they are wide), by power iteration on their covariance.
fn wall_axis(c: &[[f64; 3]]) -> [f64; 3] {
    let n = c.len() as f64;
    let m = [0, 1, 2].map(|a| c.iter().map(|p| p[a]).sum::<f64>() / n);
    let cov = [0, 1, 2]
        .map(|a| [0, 1, 2].map(|b| c.iter().map(|p| (p[a] - m[a]) * (p[b] - m[b])).sum::<f64>()));
    let mut v = [0.3, 0.5, 0.8];
    for _ in 0..50 {
        let w = [0, 1, 2].map(|a| (0..3).map(|b| cov[a][b] * v[b]).sum::<f64>());
        let l = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        v = w.map(|x| x / l);
    }
    v
}

/// The study's CT with `hu` within `r` mm of the wall element furthest to the patient's right
/// (+x in RAS), where the superior vena cava runs beside the ascending aorta: within `r` of
/// the line through it parallel to the wall's axis (`tube`), or of the point.
fn with_bright(s: &Study, r: f64, tube: bool, hu: f32) -> Volume {
    let cs = wall_centroids(&s.patient.mesh);
    let c = *cs
        .iter()
        .max_by(|a, b| a[0].total_cmp(&b[0]))
        .expect("wall");
    let u = if tube { wall_axis(&cs) } else { [0.0; 3] };
    let mut v = volume(s, |v| v);
    let [nx, ny, nz] = v.dims;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let p = v.voxel_to_world([i as f64, j as f64, k as f64]);
                let d = [0, 1, 2].map(|a| p[a] - c[a]);
                let along = (0..3).map(|a| d[a] * u[a]).sum::<f64>();
                if (0..3).map(|a| (d[a] - along * u[a]).powi(2)).sum::<f64>() <= r * r {
                    let n = v.index(i, j, k);
                    v.data[n] = hu;
                }
            }
        }
    }
    v
}

#[test]
fn a_wall_through_a_bright_vessel_fails_and_a_calcium_nodule_does_not() {
    // Issue 24's realistic phantoms: the wall crossed the superior vena cava, whose undiluted
    // contrast (~1,400 HU) is brighter than the root's blood. A vertical tube of it, 20 mm
    // across (the SVC's diameter), through the wall's right side.
    let (s, _) = study();
    let truth = run(&s.patient.mesh, &volume(s, |v| v));
    let f0 = truth.image.as_ref().expect("image").wall_in_bright_fraction;
    assert!(f0 < 0.01, "truth wall in bright regions: {f0}");
    let r = run(&s.patient.mesh, &with_bright(s, 10.0, true, 1400.0));
    let f = r.image.as_ref().expect("image").wall_in_bright_fraction;
    assert!(
        failed_with(&r, "the wall runs through a contrast-filled vessel"),
        "fraction {f}: {:?}",
        r.failures
    );
    // A calcium nodule of 3 mm radius (113 mm³) on the wall: not a refusal.
    let r = run(&s.patient.mesh, &with_bright(s, 3.0, false, 1400.0));
    let f = r.image.as_ref().expect("image").wall_in_bright_fraction;
    assert!(
        r.passed && f > 0.0 && f < 0.02,
        "fraction {f}: {:?}",
        r.failures
    );
}
