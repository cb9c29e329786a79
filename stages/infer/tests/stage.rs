//! The `heart` stage on a synthetic CT: crop stage → heart stage → heart.vtu + heart.json.

use std::path::Path;

use tavr_infer::{
    BackendKind, HeartParams, HeartSummary, InferError, ModelFiles, NetConfig, Weights, heart_stage,
};
use tavr_template::bundle::Bundle;
use tavr_volume::{Affine, CropParams, crop_stage, write_nifti_i16};

use crate::util::checkpoint;

/// A 100³ CT at 2 mm with a bright sphere, and its 64³ crop at 2.5 mm (160 mm, the template's
/// field of view) around `centre`.
fn make_crop(dir: &Path, centre: [f64; 3]) -> std::path::PathBuf {
    let n = 100usize;
    let origin = [-100.0, -100.0, -100.0];
    let mut data = vec![-900i16; n * n * n];
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let p = [
                    origin[0] + 2.0 * i as f64,
                    origin[1] + 2.0 * j as f64,
                    origin[2] + 2.0 * k as f64,
                ];
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                data[i + n * (j + n * k)] = if r < 30.0 {
                    350
                } else if r < 45.0 {
                    60
                } else {
                    -900
                };
            }
        }
    }
    let ct = dir.join("ct.nii.gz");
    write_nifti_i16(
        &ct,
        [n; 3],
        &data,
        &Affine::scale_translate([2.0; 3], origin),
    )
    .expect("write ct");
    let crop_dir = dir.join("crop");
    let params = CropParams {
        size: 64,
        spacing_mm: 2.5,
        centre: Some(centre),
        ..CropParams::default()
    };
    crop_stage(&ct, None, &params, &crop_dir).expect("crop stage");
    crop_dir
}

fn coarse_bundle_64() -> Bundle {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fea_templates/default-coarse");
    let mut b = Bundle::load(&dir).expect("bundle");
    // Same 160 mm field of view on a 64³ grid, so the 64³ golden net can run it.
    b.manifest.crop.size = 64;
    b.manifest.crop.spacing_mm = 2.5;
    b
}

#[test]
fn heart_stage_writes_warped_template_in_world_mm() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let centre = [3.0, -4.0, 5.0];
    let crop_dir = make_crop(tmp.path(), centre);
    let bundle = coarse_bundle_64();
    let model = ModelFiles {
        config: NetConfig::heart(8),
        weights: Weights::Torch { path: checkpoint() },
    };
    let out = tmp.path().join("heart");
    let s = heart_stage(
        &crop_dir,
        None,
        &bundle,
        &model,
        &HeartParams::default(),
        &out,
    )
    .expect("heart stage");

    assert_eq!(s.n_nodes, bundle.mesh.nodes.len());
    let back = HeartSummary::read(&out).expect("heart.json");
    assert_eq!(
        (back.n_nodes, back.crop, &back.model),
        (s.n_nodes, s.crop, &s.model)
    );
    assert!((back.recentre.centre[0] - s.recentre.centre[0]).abs() < 1e-9);
    let mesh = tavr_mesh::vtu::read_vtu(&out.join("heart.vtu")).expect("heart.vtu");
    assert_eq!(mesh.nodes.len(), bundle.mesh.nodes.len());
    assert_eq!(mesh.elements.len(), bundle.mesh.elements.len());
    // Displacements are non-trivial but bounded (the golden net moves ≤ a few voxels).
    let m = &s.displacement.magnitude_mm;
    assert!(m.max > 0.1 && m.max < 30.0, "{m:?}");
    for (a, b) in mesh.nodes.iter().zip(&bundle.mesh.nodes) {
        let d: f64 = (0..3)
            .map(|k| (a[k] - (b[k] + centre[k])).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d <= m.max + 1e-6, "node moved {d} mm > max {}", m.max);
    }
    // Recentring suggestion: the predicted bbox centre, close to the template's placement.
    let r = &s.recentre;
    #[allow(clippy::needless_range_loop)] // a is an axis of four points at once
    for a in 0..3 {
        assert!((r.centre[a] - 0.5 * (r.bbox_min[a] + r.bbox_max[a])).abs() < 1e-9);
        assert!((r.centre[a] - centre[a]).abs() < 20.0, "{r:?}");
    }
    assert_eq!(s.model.weights, "torch");
    assert!(s.timings.total_s > 0.0);
}

#[test]
fn seeded_model_gives_near_identity_and_says_so() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let crop_dir = make_crop(tmp.path(), [0.0; 3]);
    let bundle = coarse_bundle_64();
    let model = ModelFiles {
        config: NetConfig::heart(4),
        weights: Weights::Seeded { seed: 7 },
    };
    let out = tmp.path().join("heart");
    let s = heart_stage(
        &crop_dir,
        None,
        &bundle,
        &model,
        &HeartParams::default(),
        &out,
    )
    .expect("heart stage");
    // Only ds3 (U(±1e−3)) is non-zero at init: well under a voxel (2.5 mm).
    assert!(
        s.displacement.magnitude_mm.max < 2.5,
        "{:?}",
        s.displacement
    );
    assert!(
        s.warnings.iter().any(|w| w.contains("not trained")),
        "{:?}",
        s.warnings
    );
    assert_eq!(s.model.weights, "seeded");
}

#[test]
fn crop_size_mismatch_is_invalid_input() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let crop_dir = make_crop(tmp.path(), [0.0; 3]);
    let mut bundle = coarse_bundle_64();
    bundle.manifest.crop.size = 128;
    let model = ModelFiles {
        config: NetConfig::heart(4),
        weights: Weights::Seeded { seed: 1 },
    };
    let err = heart_stage(
        &crop_dir,
        None,
        &bundle,
        &model,
        &HeartParams::default(),
        &tmp.path().join("o"),
    )
    .expect_err("mismatch");
    assert!(matches!(err, InferError::Mismatch { .. }), "{err}");
    assert!(err.is_invalid_input());
    assert!(!tmp.path().join("o/heart.json").exists());
}

#[test]
fn a_model_trained_on_normalised_crops_refuses_an_unscaled_crop() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let crop_dir = make_crop(tmp.path(), [0.0; 3]);
    let weights = tmp.path().join("model/weights.pt");
    std::fs::create_dir_all(weights.parent().expect("dir")).expect("mkdir");
    std::fs::copy(checkpoint(), &weights).expect("copy");
    std::fs::write(
        weights.with_file_name("input.json"),
        r#"{"size": 64, "spacing_mm": 2.5, "normalise": {"enabled": true}}"#,
    )
    .expect("write");
    let model = ModelFiles {
        config: NetConfig::heart(8),
        weights: Weights::Torch { path: weights },
    };
    let err = heart_stage(
        &crop_dir,
        None,
        &coarse_bundle_64(),
        &model,
        &HeartParams::default(),
        &tmp.path().join("o"),
    )
    .expect_err("mismatch");
    assert!(matches!(err, InferError::Mismatch { .. }), "{err}");
    assert!(err.to_string().contains("normalisation"), "{err}");
    assert!(!tmp.path().join("o/heart.json").exists());
}

#[test]
fn wgpu_without_feature_is_a_clear_error() {
    if BackendKind::Wgpu.is_built() {
        return;
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let crop_dir = make_crop(tmp.path(), [0.0; 3]);
    let model = ModelFiles {
        config: NetConfig::heart(4),
        weights: Weights::Seeded { seed: 1 },
    };
    let params = HeartParams {
        backend: BackendKind::Wgpu,
        ..HeartParams::default()
    };
    let err = heart_stage(
        &crop_dir,
        None,
        &coarse_bundle_64(),
        &model,
        &params,
        &tmp.path().join("o"),
    )
    .expect_err("not built");
    assert!(format!("{err}").contains("--features wgpu"), "{err}");
}

#[test]
fn recentring_passes_re_crop_the_ct_around_the_previous_prediction() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let centre = [3.0, -4.0, 5.0];
    let crop_dir = make_crop(tmp.path(), centre);
    let ct = tmp.path().join("ct.nii.gz");
    let bundle = coarse_bundle_64();
    let model = ModelFiles {
        config: NetConfig::heart(8),
        weights: Weights::Torch { path: checkpoint() },
    };
    let one = heart_stage(
        &crop_dir,
        None,
        &bundle,
        &model,
        &HeartParams::default(),
        &tmp.path().join("one"),
    )
    .expect("one pass");
    assert_eq!(one.passes.len(), 1);
    assert_eq!(one.ct_blake3, None);

    let params = HeartParams {
        recentre_passes: 2,
        recentre_tol_mm: 0.0,
        ..HeartParams::default()
    };
    let src = tavr_infer::CtSource {
        path: &ct,
        frame: None,
        series: None,
        phase: None,
    };
    let three = heart_stage(
        &crop_dir,
        Some(src),
        &bundle,
        &model,
        &params,
        &tmp.path().join("three"),
    )
    .expect("three passes");
    assert_eq!(three.passes.len(), 3);
    assert_eq!(three.first_crop, Some(one.crop));
    assert_eq!(three.passes[0].crop_centre, centre);
    // Pass 2 is centred where pass 1's prediction was, and the written mesh is the last pass's.
    for a in 0..3 {
        assert!((three.passes[1].crop_centre[a] - one.recentre.centre[a]).abs() < 1e-9);
    }
    assert_eq!(three.crop.centre, three.passes[2].crop_centre);
    assert!(three.ct_blake3.as_deref().is_some_and(|d| d.len() == 64));
    assert!((three.passes[0].shift_mm - one.recentre.shift_norm_mm).abs() < 1e-9);
}
