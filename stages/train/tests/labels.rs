//! Label-map truth (`tavr_train::labels`): surfaces in world mm whatever the label map's grid,
//! the errors that name the file and field, phantoms' rasterised truth against their meshes,
//! and the acceptance test of issue 24 item 8: training from label maps reaches the CD that
//! training from the truth meshes reaches (same steps, same seed).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use tavr_train::data::{CropCentre, LabelledStudy, PointCounts};
use tavr_train::geometry::{TruthSurface, rng_for, sample_points, sample_surface, surface_of};
use tavr_train::labels::{Truth, label_surfaces};
use tavr_volume::affine::Affine;

fn bundle() -> tavr_template::bundle::Bundle {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fea_templates/default-coarse");
    tavr_template::bundle::Bundle::load(&dir).expect("shipped coarse bundle")
}

const NAMES: [&str; 5] = ["LV", "AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3"];

fn map() -> BTreeMap<String, i64> {
    NAMES
        .iter()
        .enumerate()
        .map(|(i, n)| (n.to_string(), i as i64 + 1))
        .collect()
}

/// Boxes of voxels (inclusive index ranges) on a 20×18×16 grid, one per component.
const BOXES: [[[usize; 2]; 3]; 5] = [
    [[2, 8], [3, 9], [2, 6]],
    [[10, 15], [2, 5], [8, 12]],
    [[4, 5], [12, 15], [9, 13]],
    [[12, 17], [10, 11], [3, 5]],
    [[15, 17], [13, 16], [12, 14]],
];
const DIMS: [usize; 3] = [20, 18, 16];

/// An oblique LPS grid: spacing (0.8, 0.7, 1.2) mm, x and y flipped, rotated 20° about z.
fn lps_affine() -> Affine {
    let (s, c) = 20f64.to_radians().sin_cos();
    let sp = [-0.8, -0.7, 1.2];
    let lin = [
        [c * sp[0], -s * sp[1], 0.0],
        [s * sp[0], c * sp[1], 0.0],
        [0.0, 0.0, sp[2]],
    ];
    Affine::from_linear(lin, [30.0, -12.0, 45.0])
}

fn write_labels(path: &Path, affine: &Affine, value: &dyn Fn(usize) -> i16) {
    let n = DIMS[0] * DIMS[1] * DIMS[2];
    let mut data = vec![0i16; n];
    for (c, b) in BOXES.iter().enumerate() {
        for k in b[2][0]..=b[2][1] {
            for j in b[1][0]..=b[1][1] {
                for i in b[0][0]..=b[0][1] {
                    data[i + DIMS[0] * (j + DIMS[1] * k)] = value(c);
                }
            }
        }
    }
    tavr_volume::write_nifti_i16(path, DIMS, &data, affine).expect("write labels");
}

/// World corners of a box's surface (half a voxel beyond its outer voxel centres).
fn world_box(b: &[[usize; 2]; 3], a: &Affine) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for corner in 0..8 {
        let p = [0, 1, 2].map(|ax| {
            let e = b[ax][corner >> ax & 1];
            if corner >> ax & 1 == 1 {
                e as f64 + 0.5
            } else {
                e as f64 - 0.5
            }
        });
        let w = a.apply(p);
        for ax in 0..3 {
            lo[ax] = lo[ax].min(w[ax]);
            hi[ax] = hi[ax].max(w[ax]);
        }
    }
    (lo, hi)
}

#[test]
fn label_maps_and_masks_give_surfaces_in_world_mm() {
    let tmp = tempfile::tempdir().expect("tmp");
    let template = bundle().mesh;
    let a = lps_affine();
    let seg = tmp.path().join("seg.nii.gz");
    write_labels(&seg, &a, &|c| c as i16 + 1);
    let truth = Truth::Labels {
        path: seg.clone(),
        map: map(),
        ignore: vec![],
    };
    let s = label_surfaces(&truth, &template).expect("surfaces");
    for (c, b) in BOXES.iter().enumerate() {
        let (lo, hi) = world_box(b, &a);
        let v = &s[template.component_index(NAMES[c]).expect("name") as usize].vertices;
        let (mlo, mhi) = tavr_mesh::bbox(v).expect("vertices");
        // A box's surface is convex: its vertices' bounding box is the box's (the rotated box's
        // corners are cut off by marching cubes, so only bound it from inside and outside).
        for ax in 0..3 {
            // (NIfTI stores the affine in single precision.)
            assert!(
                mlo[ax] >= lo[ax] - 1e-4 && mhi[ax] <= hi[ax] + 1e-4,
                "{c} {ax}: {mlo:?}..{mhi:?} outside {lo:?}..{hi:?}"
            );
        }
        // The surface's centroid is the box's centre in world mm.
        let centre = a.apply([0, 1, 2].map(|ax| 0.5 * (b[ax][0] + b[ax][1]) as f64));
        let mean = [0, 1, 2].map(|ax| v.iter().map(|p| p[ax]).sum::<f64>() / v.len() as f64);
        for ax in 0..3 {
            assert!(
                (mean[ax] - centre[ax]).abs() < 1e-6,
                "{c}: {mean:?} vs {centre:?}"
            );
        }
    }
    // One mask per component on another grid (RAS, 0.4 mm, other origin) covering the same
    // world boxes gives the same surfaces up to the finer staircase.
    let fine = Affine::from_linear(
        [[0.4, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 0.4]],
        [-10.0, -40.0, 30.0],
    );
    let mut masks = BTreeMap::new();
    let fdims = [120usize, 110, 90];
    let ainv = a.inverse().expect("invertible");
    for (c, b) in BOXES.iter().enumerate() {
        let mut data = vec![0i16; fdims.iter().product()];
        for k in 0..fdims[2] {
            for j in 0..fdims[1] {
                for i in 0..fdims[0] {
                    let w = fine.apply([i as f64, j as f64, k as f64]);
                    let q = ainv.apply(w);
                    if (0..3)
                        .all(|ax| q[ax] >= b[ax][0] as f64 - 0.5 && q[ax] < b[ax][1] as f64 + 0.5)
                    {
                        data[i + fdims[0] * (j + fdims[1] * k)] = 255;
                    }
                }
            }
        }
        let p = tmp
            .path()
            .join(format!("{}.nii.gz", NAMES[c].to_lowercase()));
        tavr_volume::write_nifti_i16(&p, fdims, &data, &fine).expect("mask");
        masks.insert(NAMES[c].to_string(), p);
    }
    let m = label_surfaces(&Truth::Masks(masks), &template).expect("masks");
    for c in 0..5 {
        let (v1, v2) = (&s[c].vertices, &m[c].vertices);
        let mean = |v: &[[f64; 3]]| {
            [0, 1, 2].map(|ax| v.iter().map(|p| p[ax]).sum::<f64>() / v.len() as f64)
        };
        let (c1, c2) = (mean(v1), mean(v2));
        let d = (0..3)
            .map(|ax| (c1[ax] - c2[ax]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d < 0.3, "component {c}: centroids {c1:?} vs {c2:?}");
    }
}

#[test]
fn label_problems_name_the_file_and_the_field() {
    let tmp = tempfile::tempdir().expect("tmp");
    let template = bundle().mesh;
    let a = lps_affine();
    let seg = tmp.path().join("seg.nii.gz");
    // Component 4 (LEAFLET3) is labelled 9, which the map does not know.
    write_labels(&seg, &a, &|c| if c == 4 { 9 } else { c as i16 + 1 });
    let err = |truth: Truth| label_surfaces(&truth, &template).expect_err("refused");
    let labels = |map: BTreeMap<String, i64>, ignore: Vec<i64>| Truth::Labels {
        path: seg.clone(),
        map,
        ignore,
    };
    let e = err(labels(map(), vec![]));
    assert_eq!(e.path, seg);
    assert!(
        e.reason.contains("label 9") && e.reason.contains("`map`") && e.reason.contains("ignore"),
        "{}",
        e.reason
    );
    // Ignoring 9 leaves LEAFLET3's 5 with no voxel.
    let e = err(labels(map(), vec![9]));
    assert!(
        e.reason
            .contains("`LEAFLET3` has label 5, but no voxel holds it"),
        "{}",
        e.reason
    );
    let mut m = map();
    m.remove("LEAFLET2");
    let e = err(labels(m, vec![]));
    assert!(
        e.reason
            .contains("no entry for the template component `LEAFLET2`"),
        "{}",
        e.reason
    );
    let mut m = map();
    m.insert("LEAFLET4".into(), 6);
    let e = err(labels(m, vec![]));
    assert!(
        e.reason.contains("`LEAFLET4`") && e.reason.contains("not a component"),
        "{}",
        e.reason
    );
    let mut m = map();
    m.insert("LEAFLET3".into(), 1);
    let e = err(labels(m, vec![]));
    assert!(e.reason.contains("both have label 1"), "{}", e.reason);
    // A multi-label file given as a mask, and an intensity image given as labels.
    let masks: BTreeMap<String, PathBuf> =
        NAMES.iter().map(|n| (n.to_string(), seg.clone())).collect();
    let e = err(Truth::Masks(masks));
    assert!(e.reason.contains("a mask is binary"), "{}", e.reason);
    let ct = tmp.path().join("ct.nii.gz");
    let n: usize = DIMS.iter().product();
    let data: Vec<f32> = (0..n).map(|i| i as f32 * 0.25).collect();
    tavr_volume::write_nifti_f32(&ct, DIMS, &data, &a).expect("write");
    let e = err(Truth::Labels {
        path: ct.clone(),
        map: map(),
        ignore: vec![],
    });
    assert_eq!(e.path, ct);
    assert!(e.reason.contains("not an integer label"), "{}", e.reason);
    let e = err(Truth::Labels {
        path: tmp.path().join("missing.nii.gz"),
        map: map(),
        ignore: vec![],
    });
    assert!(e.reason.contains("reading the label map"), "{}", e.reason);
}

/// Mean symmetric distance (mm) between two point clouds.
fn chamfer(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    tavr_train::eval::surface_metric(a, b).cd_mm
}

fn phantom_params() -> tavr_phantom::PhantomParams {
    tavr_phantom::PhantomParams {
        seed: 24,
        size: tavr_phantom::Size::Small,
        resolution: tavr_template::Resolution::Coarse,
    }
}

#[test]
fn a_phantoms_rasterised_truth_lies_on_its_truth_mesh() {
    let tmp = tempfile::tempdir().expect("tmp");
    let template = bundle().mesh;
    let s = tavr_phantom::generate_study(0, &phantom_params()).expect("phantom");
    let dir = tmp.path().join(&s.id);
    tavr_phantom::write_study(&dir, &s).expect("write");
    let path = tavr_phantom::labels::write_labels(&dir, &s).expect("labels");
    let truth = Truth::Labels {
        path,
        map: map(),
        ignore: vec![],
    };
    let surf = label_surfaces(&truth, &template).expect("surfaces");
    let mesh = &s.patient.mesh;
    let mut rng = rng_for(1, 2);
    let n = 20_000;
    for c in 0..5u16 {
        let tris = surface_of(mesh, c, TruthSurface::Boundary);
        let mut on_mesh = || {
            sample_points(
                &mesh.nodes,
                &tris,
                &sample_surface(&mesh.nodes, &tris, n, &mut rng),
            )
        };
        let (a, a2) = (on_mesh(), on_mesh());
        let t = &surf[c as usize];
        let b = sample_points(
            &t.vertices,
            &t.triangles,
            &sample_surface(&t.vertices, &t.triangles, n, &mut rng),
        );
        // Two samplings of the same surface are apart by a floor that shrinks with the point
        // density; the label surface may add the staircase and the leaflets' thickening.
        let (d, floor) = (chamfer(&a, &b), chamfer(&a, &a2));
        eprintln!(
            "{} ({:?}, spacing {:.2?} mm): label surface to mesh boundary {d:.3} mm (sampling floor {floor:.3} mm)",
            NAMES[c as usize], s.params.orientation, s.params.spacing
        );
        // Within half a voxel (0.68–1 mm) beyond the floor.
        assert!(
            d < floor + 0.35,
            "{}: {d} (floor {floor})",
            NAMES[c as usize]
        );
    }
}

/// Final-checkpoint weights of a training run in `out`.
fn final_weights(out: &Path) -> PathBuf {
    tavr_train::train::latest_checkpoint(out)
        .expect("checkpoint")
        .expect("a checkpoint")
        .join("weights.bpk")
}

/// Fine-tuning of the shipped model (64³ at 2.5 mm, base 8) on phantoms, once on their truth
/// meshes and once on their label maps (the same studies, steps, seed, crops: a fine-tuned model
/// keeps the shipped model's locator atlas, so both runs see the same crops), each evaluated on
/// held-out phantoms' truth meshes with the project's CD (Chamfer surfaces, as `pipeline
/// eval`). Fine-tuning is what a user with labelled scans does (`pipeline train --init-from`);
/// from random weights a run short enough for a test does not get below the rigidly placed
/// template, so it could not tell good truth from bad.
#[test]
#[ignore = "10–25 min on 2 shared cores (11 phantoms, two 40-step 64³ fine-tunings); run with \
            `cargo test --workspace --release --test labels -- --ignored --nocapture`"]
fn training_on_label_maps_reaches_the_cd_of_training_on_meshes() {
    let tmp = tempfile::tempdir().expect("tmp");
    let b = bundle();
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fea_templates/default-coarse/model");
    let (n_train, n_eval) = (8, 3);
    let mut mesh_studies = Vec::new();
    let mut label_studies = Vec::new();
    for i in 0..n_train + n_eval {
        let s = tavr_phantom::generate_study(i, &phantom_params()).expect("phantom");
        let dir = tmp.path().join(&s.id);
        tavr_phantom::write_study(&dir, &s).expect("write");
        let labels = tavr_phantom::labels::write_labels(&dir, &s).expect("labels");
        let ct = dir.join("ct.nii.gz");
        mesh_studies.push(LabelledStudy {
            id: s.id.clone(),
            ct: ct.clone(),
            truth: Truth::Mesh(dir.join("truth/mesh.vtu")),
        });
        label_studies.push(LabelledStudy {
            id: s.id.clone(),
            ct,
            truth: Truth::Labels {
                path: labels,
                map: map(),
                ignore: vec![],
            },
        });
    }
    let steps = 40;
    let cfg = tavr_infer::model::ModelFiles::from_dir(&shipped)
        .expect("shipped model")
        .config;
    // The shipped model's last fine-tuning's loss weights and point cap (MODEL.md), at a rate
    // that moves it within 40 steps.
    let mut params = tavr_train::train::TrainParams {
        input_size: 64,
        steps,
        lr: 1e-4,
        seed: 7,
        checkpoint_every: steps,
        validate_every: steps,
        val_fraction: 0.1,
        net: cfg,
        ..Default::default()
    };
    params.loss.lambda = [0.625, 0.25, 6.25];
    params.sampling.max_points = 4000;
    let prep = tavr_train::eval::Prepared::new(&b, &params).expect("prepared");
    // Held-out studies, truth meshes, crops on the truth centre: the same inputs for every net.
    let counts = PointCounts::new(&prep.template, &params.sampling);
    let eval: Vec<_> = mesh_studies[n_train..]
        .iter()
        .map(|s| {
            tavr_train::data::prepare(
                s,
                &prep.template,
                &prep.crop_params(),
                &counts,
                99,
                CropCentre::Truth {
                    margin: 0,
                    offset_vox: [0; 3],
                },
            )
            .expect("eval sample")
        })
        .collect();
    let cd_of = |weights: &Path| -> f64 {
        let mut net = params.net.init(&burn::tensor::Device::flex());
        tavr_train::train::load_weights(&mut net, weights).expect("weights");
        let cds: Vec<f64> = eval
            .iter()
            .map(|s| prep.predict_cd(&net, s, params.scaling_steps).expect("cd"))
            .collect();
        cds.iter().sum::<f64>() / cds.len() as f64
    };
    let before = cd_of(&shipped.join("weights.bpk"));
    let init = tavr_train::train::InitFrom { dir: shipped };
    let mut cds = Vec::new();
    for (name, studies) in [
        ("mesh", &mesh_studies[..n_train]),
        ("labels", &label_studies[..n_train]),
    ] {
        let out = tmp.path().join(format!("model-{name}"));
        let t = std::time::Instant::now();
        let st = tavr_train::train::train(
            studies,
            &b,
            &params,
            &out,
            false,
            Some(&init),
            None,
            &mut |_| {},
        )
        .expect("training");
        let cd = cd_of(&final_weights(&out));
        let mean = |r: &[tavr_train::train::StepRecord]| {
            r.iter().map(|r| r.terms.chamfer).sum::<f64>() / r.len() as f64
        };
        eprintln!(
            "{name} truth: {steps} steps in {:.0} s, chamfer loss (mean of 10 steps) {:.3} → {:.3} mm², held-out CD {cd:.3} mm",
            t.elapsed().as_secs_f64(),
            mean(&st.history[..10]),
            mean(&st.history[steps - 10..])
        );
        cds.push(cd);
    }
    let (mesh, labels) = (cds[0], cds[1]);
    eprintln!(
        "held-out CD: shipped model {before:.3} mm; fine-tuned on meshes {mesh:.3} mm, on label maps {labels:.3} mm ({:+.1} %)",
        100.0 * (labels - mesh) / mesh
    );
    assert!(
        (labels - mesh).abs() <= 0.1 * mesh,
        "label-map training {labels:.3} mm vs mesh training {mesh:.3} mm"
    );
}
