//! Gradient checks (finite differences against autodiff) for the training pieces, and the
//! exact-resume property of the training loop, fine-tuning and weight averaging.

use burn::tensor::{Device, Tensor, TensorData};
use tavr_infer::{BsplineGrid, field_tensor};
use tavr_mesh::{ComponentKind, Element, Mesh};
use tavr_train::data::Sample;
use tavr_train::eval::Prepared;
use tavr_train::geometry::{TetSet, sample_points};
use tavr_train::loss::{LossConsts, LossWeights};
use tavr_train::train::{TrainParams, train_samples};

fn dev() -> Device {
    Device::flex()
}

/// The flex device's random stream is process-wide: tests that seed it or draw from it (net
/// initialisation, dropout masks) hold this lock so that they cannot reorder each other's draws.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn device_rng() -> std::sync::MutexGuard<'static, ()> {
    DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn t2(v: &[f32], r: usize, c: usize, d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [r, c]), d)
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32")
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .expect("f64")[0]
}

/// Two stacked thin hexes plus one bulk hex: every energy term is exercised.
fn small_mesh() -> Mesh {
    let mut m = Mesh::new();
    let thin = m.add_component("WALL", ComponentKind::Thin);
    let bulk = m.add_component("LV", ComponentKind::Bulk);
    let id = |x: f64, y: f64, z: f64, m: &mut Mesh| m.add_node([x, y, z]);
    let layer = |z: f64, m: &mut Mesh| -> [u32; 4] {
        [
            id(0.0, 0.0, z, m),
            id(2.0, 0.0, z, m),
            id(2.0, 2.0, z, m),
            id(0.0, 2.0, z, m),
        ]
    };
    let a = layer(0.0, &mut m);
    let b = layer(0.8, &mut m);
    let c = layer(1.6, &mut m);
    let d = layer(4.0, &mut m);
    m.add_element(
        thin,
        Element::hex([a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]),
    );
    m.add_element(
        thin,
        Element::hex([b[0], b[1], b[2], b[3], c[0], c[1], c[2], c[3]]),
    );
    m.add_element(
        bulk,
        Element::hex([c[0], c[1], c[2], c[3], d[0], d[1], d[2], d[3]]),
    );
    m
}

fn perturbed(m: &Mesh, amp: f64) -> Vec<f32> {
    m.nodes
        .iter()
        .enumerate()
        .flat_map(|(i, x)| {
            [0, 1, 2].map(|a| (x[a] + amp * ((i * 3 + a) as f64 * 1.7).sin()) as f32)
        })
        .collect()
}

/// Central differences of `f` at `x` against `grad`, relative tolerance `tol`.
fn check_fd(f: &dyn Fn(&[f32]) -> f64, x: &[f32], grad: &[f32], eps: f32, tol: f64) {
    for k in 0..x.len() {
        let (mut a, mut b) = (x.to_vec(), x.to_vec());
        a[k] += eps;
        b[k] -= eps;
        let fd = (f(&a) - f(&b)) / (2.0 * eps as f64);
        let g = grad[k] as f64;
        assert!(
            (fd - g).abs() <= tol * (1.0 + fd.abs().max(g.abs())),
            "component {k}: fd {fd:.6} vs autodiff {g:.6}"
        );
    }
}

#[test]
fn arap_and_asqrt_gradients_match_finite_differences() {
    let m = small_mesh();
    let tets = TetSet::new(&m);
    let consts = LossConsts::new(&[], &[], &tets, &LossWeights::default(), &dev());
    let nv = m.nodes.len();
    for amp in [0.0, 0.05, 0.3] {
        // amp 0 is F = I, where an SVD-based ARAP gradient is undefined; ours is 0.
        let x = perturbed(&m, amp);
        let ad = dev().autodiff();
        let v = t2(&x, nv, 3, &ad).require_grad();
        let e = consts.mesh_energy(&v);
        let g = e.backward();
        let grad = host(v.grad(&g).expect("grad"));
        let f = |x: &[f32]| scalar(consts.mesh_energy(&t2(x, nv, 3, &dev())));
        check_fd(&f, &x, &grad, 1e-3, 2e-2);
        if amp == 0.0 {
            assert!(
                grad.iter().all(|g| g.abs() < 1e-5),
                "rest shape has zero energy gradient"
            );
            assert!(f(&x).abs() < 1e-9);
        }
    }
}

#[test]
fn arap_equals_the_svd_definition() {
    // ‖F − R‖² = ‖S − I‖² = Σ (σᵢ − 1)² for det F > 0 (paper eq. 7).
    let f = nalgebra::Matrix3::new(1.2, 0.1, -0.05, 0.0, 0.9, 0.2, 0.1, -0.1, 1.1);
    let r = tavr_train::loss::nearest_rotation(&f);
    let e = (f - r).norm_squared();
    let s = f.svd(false, false).singular_values;
    let want: f64 = s.iter().map(|x| (x - 1.0).powi(2)).sum();
    assert!((e - want).abs() < 1e-12, "{e} vs {want}");
    assert!((r.determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn chamfer_gradient_matches_finite_differences() {
    let m = small_mesh();
    let tris = vec![vec![[0u32, 1, 2], [0, 2, 3]], vec![[12u32, 13, 14]]];
    let samples = vec![
        vec![
            (0u32, [0.2f32, 0.3, 0.5]),
            (1, [0.6, 0.1, 0.3]),
            (0, [0.1, 0.8, 0.1]),
        ],
        vec![(0u32, [0.3f32, 0.3, 0.4]), (0, [0.5, 0.25, 0.25])],
    ];
    let tets = TetSet::new(&m);
    let w = LossWeights {
        lambda: [0.0, 0.0, 0.0],
        chamfer: 1.0,
    };
    let consts = LossConsts::new(&tris, &samples, &tets, &w, &dev());
    let truth = vec![
        vec![
            [0.3f32, 0.4, 0.2],
            [1.5, 0.9, -0.3],
            [0.8, 1.7, 0.1],
            [1.9, 0.2, 0.05],
        ],
        vec![[0.7f32, 0.5, 1.9], [1.1, 1.4, 1.5]],
    ];
    let nv = m.nodes.len();
    let x = perturbed(&m, 0.1);
    let ad = dev().autodiff();
    let v = t2(&x, nv, 3, &ad).require_grad();
    let (l, _) = consts.loss(v.clone(), &truth);
    let grad = host(v.grad(&l.backward()).expect("grad"));
    let f = |x: &[f32]| scalar(consts.loss(t2(x, nv, 3, &dev()), &truth).0);
    check_fd(&f, &x, &grad, 1e-3, 2e-2);
    // The value is the definition: per component, mean squared NN distance both ways.
    let nodes: Vec<[f64; 3]> = x
        .chunks(3)
        .map(|c| [c[0] as f64, c[1] as f64, c[2] as f64])
        .collect();
    let mut want = 0.0;
    for c in 0..2 {
        let p = sample_points(&nodes, &tris[c], &samples[c]);
        let d2 =
            |a: [f32; 3], b: [f32; 3]| (0..3).map(|k| ((a[k] - b[k]) as f64).powi(2)).sum::<f64>();
        let ab: f64 = p
            .iter()
            .map(|a| {
                truth[c]
                    .iter()
                    .map(|b| d2(*a, *b))
                    .fold(f64::INFINITY, f64::min)
            })
            .sum::<f64>()
            / p.len() as f64;
        let ba: f64 = truth[c]
            .iter()
            .map(|b| p.iter().map(|a| d2(*a, *b)).fold(f64::INFINITY, f64::min))
            .sum::<f64>()
            / truth[c].len() as f64;
        want += (ab + ba) / 2.0;
    }
    assert!(
        (f(&x) - want).abs() < 1e-4 * want.max(1.0),
        "{} vs {want}",
        f(&x)
    );
}

/// Label-map truth lies on each component's whole boundary: compared with the predicted
/// boundaries it is met exactly by a mesh on it, and compared with the base face alone it is
/// not; a bulk component's boundary samples are its Chamfer samples.
#[test]
fn boundary_truth_is_compared_with_the_whole_boundary() {
    use tavr_train::geometry::{
        Samples, Tris, TruthSurface, chamfer_surface, rng_for, sample_surface, surface_of,
    };
    let m = small_mesh();
    let mut rng = rng_for(3, 4);
    let mut sets = |s: TruthSurface| -> (Vec<Tris>, Vec<Samples>) {
        (0..2u16)
            .map(|c| {
                let t = surface_of(&m, c, s);
                let smp = sample_surface(&m.nodes, &t, 40, &mut rng);
                (t, smp)
            })
            .unzip()
    };
    let (cs, csm) = sets(TruthSurface::Chamfer);
    let (bs, mut bsm) = sets(TruthSurface::Boundary);
    assert_eq!(cs[0], chamfer_surface(&m, 0));
    assert!(
        bs[0].len() > cs[0].len(),
        "the wall's boundary has both faces and rims"
    );
    bsm[1] = csm[1].clone();
    let tets = TetSet::new(&m);
    let w = LossWeights {
        lambda: [0.0, 0.0, 0.0],
        chamfer: 1.0,
    };
    let consts = LossConsts::with_boundary(&cs, &csm, Some((&bs, &bsm)), &tets, &w, &dev());
    assert_eq!(consts.boundary_ranges[1], consts.ranges[1]);
    assert_ne!(consts.boundary_ranges[0], consts.ranges[0]);
    let truth: Vec<Vec<[f32; 3]>> = (0..2)
        .map(|c| sample_points(&m.nodes, &bs[c], &bsm[c]))
        .collect();
    let x: Vec<f32> = m.nodes.iter().flat_map(|p| p.map(|v| v as f32)).collect();
    let v = || t2(&x, m.nodes.len(), 3, &dev());
    let (_, on_boundary) = consts.loss_on(v(), &truth, TruthSurface::Boundary);
    assert!(on_boundary.chamfer < 1e-10, "{on_boundary:?}");
    let (_, on_base) = consts.loss_on(v(), &truth, TruthSurface::Chamfer);
    assert!(on_base.chamfer > 0.05, "{on_base:?}");
}

#[test]
fn bspline_layer_gradient_matches_finite_differences() {
    // The control-point resampling and the B-spline velocity are linear maps; check the
    // autodiff gradient of a weighted sum against central differences at a few entries.
    let n = 16;
    let g = BsplineGrid::reference(n);
    let len = 3 * n * n * n;
    let logits: Vec<f32> = (0..len).map(|i| ((i as f32) * 0.37).sin() * 0.01).collect();
    let weights: Vec<f32> = (0..len).map(|i| ((i as f32) * 0.11).cos()).collect();
    let f = |l: &[f32], d: &Device| -> Tensor<1> {
        let lt = Tensor::<5>::from_data(TensorData::new(l.to_vec(), [1, 3, n, n, n]), d);
        let w = Tensor::<5>::from_data(TensorData::new(weights.clone(), [1, 3, n, n, n]), d);
        (field_tensor::velocity(field_tensor::control_points(lt, &g), &g) * w).sum()
    };
    let ad = dev().autodiff();
    let lt = Tensor::<5>::from_data(TensorData::new(logits.clone(), [1, 3, n, n, n]), &ad)
        .require_grad();
    let w = Tensor::<5>::from_data(TensorData::new(weights.clone(), [1, 3, n, n, n]), &ad);
    let out = (field_tensor::velocity(field_tensor::control_points(lt.clone(), &g), &g) * w).sum();
    let grad: Vec<f32> = lt
        .grad(&out.backward())
        .expect("grad")
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32");
    for k in [0usize, 77, 1000, 4095, 8191, len - 1] {
        let (mut a, mut b) = (logits.clone(), logits.clone());
        a[k] += 1e-2;
        b[k] -= 1e-2;
        let fd = (scalar(f(&a, &dev())) - scalar(f(&b, &dev()))) / 2e-2;
        assert!(
            (fd - grad[k] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "entry {k}: fd {fd} vs {}",
            grad[k]
        );
    }
}

#[test]
fn displacement_sampling_gradient_matches_finite_differences() {
    // Gradient of Σ w ⊙ displacement_at(u, verts) with respect to the field u.
    let n = 8;
    let len = 3 * n * n * n;
    let u: Vec<f32> = (0..len).map(|i| ((i as f32) * 0.23).sin() * 0.05).collect();
    let verts = [2.3f32, 4.1, 5.7, 6.2, 1.5, 0.4, 3.0, 3.0, 3.0];
    let f = |u: &[f32], d: &Device| -> Tensor<1> {
        let ut = Tensor::<5>::from_data(TensorData::new(u.to_vec(), [1, 3, n, n, n]), d);
        let v = t2(&verts, 3, 3, d);
        let w = t2(&[1.0, -2.0, 0.5, 0.3, 0.7, -1.1, 2.0, 0.1, 0.9], 3, 3, d);
        (field_tensor::displacement_at(ut, v) * w).sum()
    };
    let ad = dev().autodiff();
    let ut =
        Tensor::<5>::from_data(TensorData::new(u.clone(), [1, 3, n, n, n]), &ad).require_grad();
    let out = (field_tensor::displacement_at(ut.clone(), t2(&verts, 3, 3, &ad))
        * t2(&[1.0, -2.0, 0.5, 0.3, 0.7, -1.1, 2.0, 0.1, 0.9], 3, 3, &ad))
    .sum();
    let grad: Vec<f32> = ut
        .grad(&out.backward())
        .expect("grad")
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32");
    let mut checked = 0;
    for k in 0..len {
        if grad[k] == 0.0 && k % 97 != 0 {
            continue;
        }
        let (mut a, mut b) = (u.clone(), u.clone());
        a[k] += 1e-2;
        b[k] -= 1e-2;
        let fd = (scalar(f(&a, &dev())) - scalar(f(&b, &dev()))) / 2e-2;
        assert!(
            (fd - grad[k] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "entry {k}: fd {fd} vs {}",
            grad[k]
        );
        checked += 1;
    }
    assert!(checked > 24, "only {checked} entries checked");
}

fn bundle() -> tavr_template::bundle::Bundle {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fea_templates/default-coarse");
    tavr_template::bundle::Bundle::load(&dir).expect("shipped coarse bundle")
}

/// Synthetic samples: a smooth random image and the template's own surfaces shifted by a
/// per-sample offset as truth (the test checks the loop, not what it learns). A `margin` makes
/// every step also draw a centre-jitter window.
fn synthetic(prep: &Prepared, k: usize, margin: usize) -> Sample {
    let n = prep.n;
    let m = n + 2 * margin;
    let input: Vec<f32> = (0..m * m * m)
        .map(|i| (((i * (k + 3)) as f32) * 0.001).sin() * 0.5 + 0.5)
        .collect();
    let shift = [0.8 * k as f64, -0.5, 0.3];
    let nodes: Vec<[f64; 3]> = prep
        .template
        .nodes
        .iter()
        .map(|x| [0, 1, 2].map(|a| x[a] + shift[a]))
        .collect();
    let truth = prep
        .surfaces
        .iter()
        .zip(&prep.samples)
        .map(|(t, s)| sample_points(&nodes, t, s))
        .collect();
    Sample {
        id: format!("s{k}"),
        geometry: tavr_volume::CropGeometry {
            size: n,
            spacing_mm: prep.spacing,
            centre: [0.0; 3],
        },
        input,
        truth,
        surface: tavr_train::geometry::TruthSurface::Chamfer,
        truth_nodes: nodes,
        margin,
    }
}

/// A 32³ base-2 training run of `steps` steps, checkpointed and validated every 2.
fn tiny_params(steps: usize, dropout: f64) -> TrainParams {
    let mut params = TrainParams {
        input_size: 32,
        steps,
        checkpoint_every: 2,
        validate_every: 2,
        lr: 1e-3,
        ..TrainParams::default()
    };
    params.net = tavr_infer::NetConfig {
        dropout,
        ..tavr_infer::NetConfig::heart(2)
    };
    params.sampling.max_points = 300;
    params.sampling.min_points = 50;
    params
}

type Ids = (Vec<String>, Vec<String>);

/// Two synthetic training samples (centre-jitter `margin`), one validation sample, their ids.
fn tiny_data(params: &TrainParams, margin: usize) -> (Prepared, Vec<Sample>, Vec<Sample>, Ids) {
    let prep = Prepared::new(&bundle(), params).expect("prepared");
    let samples: Vec<Sample> = (0..2).map(|k| synthetic(&prep, k, margin)).collect();
    let val = vec![synthetic(&prep, 2, 0)];
    let ids = (
        vec!["s0".to_string(), "s1".to_string()],
        vec!["s2".to_string()],
    );
    (prep, samples, val, ids)
}

#[test]
fn killed_and_resumed_training_follows_the_uninterrupted_trajectory() {
    let _rng = device_rng();
    let params = tiny_params(4, 0.4);
    let (prep, samples, val, ids) = tiny_data(&params, 2);

    let full_dir = tempfile::tempdir().expect("tmp");
    let full = train_samples(
        &prep,
        &samples,
        &val,
        None,
        None,
        None,
        ids.clone(),
        &params,
        full_dir.path(),
        None,
        &mut |_| {},
    )
    .expect("uninterrupted run");

    let dir = tempfile::tempdir().expect("tmp");
    let first = train_samples(
        &prep,
        &samples,
        &val,
        None,
        None,
        None,
        ids.clone(),
        &params,
        dir.path(),
        Some(2),
        &mut |_| {},
    )
    .expect("first half");
    assert_eq!(first.next_step, 2);
    // As if the process had been killed after the checkpoint: resume from disk.
    let latest = tavr_train::train::latest_checkpoint(dir.path())
        .expect("read")
        .expect("a checkpoint");
    let st = tavr_train::train::read_state(dir.path()).expect("state");
    let resumed = train_samples(
        &prep,
        &samples,
        &val,
        Some(st),
        Some(&latest),
        None,
        ids,
        &params,
        dir.path(),
        None,
        &mut |_| {},
    )
    .expect("resumed");
    assert_eq!(resumed.history.len(), 4);
    for (a, b) in full.history.iter().zip(&resumed.history) {
        let d = (a.terms.total - b.terms.total).abs();
        assert!(
            d <= 1e-5 * a.terms.total.abs().max(1.0),
            "step {}: {} vs {}",
            a.step,
            a.terms.total,
            b.terms.total
        );
    }
    // The loss moved (the optimiser did something), and the model folder is complete.
    assert!(full.history[3].terms.total != full.history[0].terms.total);
    for f in [
        "config.json",
        "input.json",
        "weights.bpk",
        "log.csv",
        "val.csv",
        "loss_curve.svg",
        "checkpoint/LATEST",
    ] {
        assert!(dir.path().join(f).exists(), "{f} missing");
    }
}

#[test]
fn fine_tuning_starts_from_the_given_weights() {
    let _rng = device_rng();
    let params = tiny_params(2, 0.0);
    let (prep, samples, val, ids) = tiny_data(&params, 0);

    // A trained model: its weights.bpk is the one validated at step 2.
    let trained = tempfile::tempdir().expect("tmp");
    let a = train_samples(
        &prep,
        &samples,
        &val,
        None,
        None,
        None,
        ids.clone(),
        &params,
        trained.path(),
        None,
        &mut |_| {},
    )
    .expect("first run");
    let cd_a = a.validations.last().expect("validated").cd_mm;

    // A new run from those weights with a zero learning rate validates to the same CD after its
    // first step; one from random weights does not.
    let still = TrainParams {
        lr: 0.0,
        steps: 1,
        validate_every: 1,
        seed: 99,
        ..params.clone()
    };
    let w = trained.path().join("weights.bpk");
    let tuned = tempfile::tempdir().expect("tmp");
    let b_run = train_samples(
        &prep,
        &samples,
        &val,
        None,
        None,
        Some(&w),
        ids.clone(),
        &still,
        tuned.path(),
        None,
        &mut |_| {},
    )
    .expect("fine-tuning run");
    let cd_b = b_run.validations[0].cd_mm;
    assert!((cd_a - cd_b).abs() <= 1e-6 * cd_a, "{cd_a} vs {cd_b}");
    let fresh = tempfile::tempdir().expect("tmp");
    let c_run = train_samples(
        &prep,
        &samples,
        &val,
        None,
        None,
        None,
        ids,
        &still,
        fresh.path(),
        None,
        &mut |_| {},
    )
    .expect("fresh run");
    assert!(
        (c_run.validations[0].cd_mm - cd_a).abs() > 1e-4,
        "a random start validated like the trained model"
    );

    // The model folder is checked against the run's net and crop before anything is trained.
    let init = tavr_train::train::InitFrom {
        dir: trained.path().to_path_buf(),
    };
    let (_, digest) = init.check(&params).expect("matching model");
    assert_eq!(digest.len(), 64);
    let wider = TrainParams {
        net: tavr_infer::NetConfig {
            dropout: 0.0,
            ..tavr_infer::NetConfig::heart(4)
        },
        ..params.clone()
    };
    let e = init.check(&wider).expect_err("another width").to_string();
    assert!(
        e.contains("config.json") && e.contains("2 base filters") && e.contains("has 4"),
        "{e}"
    );
    let bigger = TrainParams {
        input_size: 64,
        ..params
    };
    let e = init.check(&bigger).expect_err("another crop").to_string();
    assert!(
        e.contains("input.json") && e.contains("32³") && e.contains("64³"),
        "{e}"
    );
}

/// Every parameter value of a net, in module order.
fn param_values(net: &tavr_infer::net::HeartNet) -> Vec<f32> {
    tavr_train::train::param_values(net).concat()
}

#[test]
fn averaged_weights_are_the_elementwise_mean() {
    let _rng = device_rng();
    let cfg = tavr_infer::NetConfig::heart(2);
    let d = dev();
    let dir = tempfile::tempdir().expect("tmp");
    let mut files = Vec::new();
    let mut values = Vec::new();
    for seed in [1u64, 2, 3] {
        d.seed(seed);
        let net = cfg.init(&d);
        values.push(param_values(&net));
        let f = dir.path().join(format!("w{seed}.bpk"));
        std::fs::write(&f, tavr_train::train::weights_bytes(&net).expect("bytes")).expect("write");
        files.push(f);
    }
    assert_ne!(values[0], values[1], "seeds gave the same net");
    let bytes = tavr_train::train::average_weights(&cfg, &files).expect("average");
    let mut net = cfg.init(&d);
    let mut store =
        burn::store::BurnpackStore::from_bytes(Some(burn::tensor::Bytes::from_bytes_vec(bytes)));
    let r = burn::store::ModuleSnapshot::load_from(&mut net, &mut store).expect("load");
    assert!(r.missing.is_empty() && r.errors.is_empty());
    let got = param_values(&net);
    assert_eq!(got.len(), values[0].len());
    for (i, g) in got.iter().enumerate() {
        let want = (values[0][i] as f64 + values[1][i] as f64 + values[2][i] as f64) / 3.0;
        assert!(
            (*g as f64 - want).abs() <= 1e-6 * want.abs().max(1e-3),
            "parameter value {i}: {g} vs {want}"
        );
    }
    let e = tavr_train::train::average_weights(&cfg, &[])
        .expect_err("nothing to average")
        .to_string();
    assert!(e.contains("no weight files"), "{e}");
}
