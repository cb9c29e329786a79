//! The contrast check (`tavr_volume::contrast`) on synthetic scans of each kind issue 24 names:
//! a contrast-enhanced chest passes; the same chest with its contrast removed, an abdomen, a
//! head and an MR-like volume are refused, each with the reason that names what is missing.
//! And on the public real CTA of tests/fixtures/real-cta: it passes, and with its contrast
//! removed it is refused.
//!
//! The volumes are drawn from simple shapes at textbook HU (air −1000, lung −850, fat −100,
//! soft tissue 40–60, unenhanced blood 40, myocardium 100, contrast blood 350–450, cancellous
//! bone 250, cortical bone 900): what matters is the size and brightness of the regions the
//! check looks for, not anatomical detail.

use tavr_volume::contrast::{ContrastParams, measure};
use tavr_volume::{Affine, Volume};

/// A volume of `dims` voxels of `h` mm (RAS axes, centred on the origin) drawn by `f(x)` in
/// world mm.
fn draw(dims: [usize; 3], h: f64, f: impl Fn([f64; 3]) -> f32) -> Volume {
    let origin = dims.map(|d| -(d as f64 - 1.0) * h / 2.0);
    let aff = Affine::scale_translate([h; 3], origin);
    let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                data.push(f(aff.apply([i as f64, j as f64, k as f64])));
            }
        }
    }
    Volume::new(dims, data, aff).expect("volume")
}

fn ellipsoid(x: [f64; 3], c: [f64; 3], r: [f64; 3]) -> bool {
    (0..3).map(|a| ((x[a] - c[a]) / r[a]).powi(2)).sum::<f64>() <= 1.0
}

/// Distance of `x` from the segment a–b.
fn seg_dist(x: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = [0, 1, 2].map(|i| b[i] - a[i]);
    let ax = [0, 1, 2].map(|i| x[i] - a[i]);
    let t = ((0..3).map(|i| ab[i] * ax[i]).sum::<f64>()
        / (0..3).map(|i| ab[i] * ab[i]).sum::<f64>())
    .clamp(0.0, 1.0);
    (0..3)
        .map(|i| (ax[i] - t * ab[i]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// A contrast-enhanced chest: body, lungs, a spine of vertebral bodies, an LV (myocardium
/// around a contrast cavity of Ø 44 mm), the ascending aorta (Ø 30 mm) rising from it and a
/// descending aorta (Ø 22 mm); `blood` is the contrast HU.
fn chest(blood: f32) -> Volume {
    draw([170, 140, 120], 2.0, move |x| {
        if !ellipsoid(x, [0.0, 0.0, 0.0], [160.0, 110.0, 1e9]) {
            return -1000.0;
        }
        let lv_c = [15.0, 20.0, -30.0];
        if ellipsoid(x, lv_c, [22.0, 22.0, 35.0]) {
            return blood;
        }
        if ellipsoid(x, lv_c, [32.0, 32.0, 45.0]) {
            return 100.0;
        }
        if seg_dist(x, [0.0, 20.0, 0.0], [-10.0, 30.0, 80.0]) <= 15.0 {
            return blood;
        }
        if seg_dist(x, [20.0, -50.0, -100.0], [20.0, -50.0, 100.0]) <= 11.0 {
            return blood;
        }
        // Vertebral bodies 40 × 30 × 25 mm with 5 mm discs.
        if ellipsoid(x, [0.0, -80.0, x[2]], [20.0, 15.0, 1e9]) {
            return if (x[2] + 120.0).rem_euclid(30.0) < 25.0 {
                250.0
            } else {
                80.0
            };
        }
        if ellipsoid(x, [-80.0, -10.0, 0.0], [55.0, 75.0, 1e9])
            || ellipsoid(x, [90.0, -10.0, 0.0], [50.0, 75.0, 1e9])
        {
            return -850.0;
        }
        if !ellipsoid(x, [0.0, 0.0, 0.0], [145.0, 95.0, 1e9]) {
            return -100.0;
        }
        45.0
    })
}

fn refused_for(vol: &Volume, what: &str) {
    let ev = measure(vol, &ContrastParams::default()).expect("measure");
    assert!(!ev.passed, "passed: {ev:?}");
    assert!(
        ev.missing.iter().any(|m| m.contains(what)),
        "expected `{what}` in {:?}",
        ev.missing
    );
}

#[test]
fn contrast_enhanced_chest_passes() {
    let ev = measure(&chest(400.0), &ContrastParams::default()).expect("measure");
    assert!(ev.passed, "{ev:?}");
    // The widest ball is in the LV cavity (radius 22 mm, less half a lattice voxel's slack).
    assert!(
        (ev.widest_radius_mm - 22.0).abs() <= 2.0,
        "{}",
        ev.widest_radius_mm
    );
    assert!(
        ev.core_median_hu > 350.0 && ev.core_median_hu < 450.0,
        "{}",
        ev.core_median_hu
    );
}

#[test]
fn the_chest_with_its_contrast_removed_is_refused() {
    // Issue 24's test: every voxel above 150 HU set to 40 HU.
    let mut v = chest(400.0);
    for x in &mut v.data {
        if *x > 150.0 {
            *x = 40.0;
        }
    }
    refused_for(&v, "no contrast-filled heart chamber or aortic root");
}

#[test]
fn a_weakly_opacified_chest_is_refused_on_hu() {
    refused_for(&chest(180.0), "median is 180 HU");
}

#[test]
fn an_abdomen_is_refused() {
    // Liver (arterial phase ~90 HU), kidneys in the corticomedullary phase (a 6 mm cortex at
    // 190 HU around a 70 HU medulla), an enhanced abdominal aorta of Ø 20 mm at 350 HU,
    // vertebral bodies of 250 HU cancellous bone, bowel gas. The widest bright region is a
    // vertebral body (radius 12.5 mm, but 24 ml).
    let v = draw([170, 130, 120], 2.0, |x| {
        if !ellipsoid(x, [0.0, 0.0, 0.0], [160.0, 110.0, 1e9]) {
            return -1000.0;
        }
        if seg_dist(x, [10.0, -45.0, -200.0], [10.0, -45.0, 200.0]) <= 10.0 {
            return 350.0;
        }
        for c in [[-70.0, -40.0, 0.0], [70.0, -40.0, 0.0]] {
            if ellipsoid(x, c, [19.0, 24.0, 49.0]) {
                return 70.0;
            }
            if ellipsoid(x, c, [25.0, 30.0, 55.0]) {
                return 190.0;
            }
        }
        if ellipsoid(x, [0.0, -80.0, x[2]], [20.0, 15.0, 1e9]) {
            return if (x[2] + 120.0).rem_euclid(30.0) < 25.0 {
                250.0
            } else {
                80.0
            };
        }
        if ellipsoid(x, [-60.0, 20.0, 30.0], [80.0, 60.0, 70.0]) {
            return 90.0;
        }
        if ellipsoid(x, [40.0, 40.0, -20.0], [15.0, 15.0, 15.0]) {
            return -900.0;
        }
        40.0
    });
    refused_for(&v, "the widest contrast-bright region holds");
}

#[test]
fn a_head_is_refused() {
    // Skull: a 7 mm shell of cortical bone with diploë, brain at 35 HU, air around.
    let v = draw([110, 130, 110], 2.0, |x| {
        let c = [0.0, 0.0, 0.0];
        if !ellipsoid(x, c, [75.0, 95.0, 80.0]) {
            return -1000.0;
        }
        if !ellipsoid(x, c, [68.0, 88.0, 73.0]) {
            return 900.0;
        }
        35.0
    });
    refused_for(&v, "no contrast-filled heart chamber or aortic root");
}

#[test]
fn an_mr_like_volume_is_refused() {
    // MR intensities are not HU: background 0, tissue 300–1200.
    let v = draw([100, 100, 100], 2.0, |x| {
        if ellipsoid(x, [0.0; 3], [80.0, 80.0, 80.0]) {
            if ellipsoid(x, [0.0; 3], [40.0, 40.0, 40.0]) {
                600.0
            } else {
                900.0
            }
        } else {
            0.0
        }
    });
    refused_for(&v, "not CT Hounsfield units");
}

/// The public arterial-phase cardiac CTA (tests/fixtures/real-cta, TotalSegmentator test data,
/// Apache-2.0).
fn real_cta() -> Volume {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/real-cta/ct.nii.gz");
    tavr_volume::read_volume(&path, &tavr_volume::ReadOptions::default()).expect("real CTA")
}

#[test]
fn the_real_cta_passes() {
    let ev = measure(&real_cta(), &ContrastParams::default()).expect("measure");
    assert!(ev.passed, "{ev:?}");
    assert!(ev.core_median_hu > 300.0, "{ev:?}");
}

#[test]
fn the_real_cta_with_its_contrast_removed_is_refused() {
    // Issue 24's acceptance case: every voxel above 150 HU set to 40 HU.
    let mut v = real_cta();
    for x in &mut v.data {
        if *x > 150.0 {
            *x = 40.0;
        }
    }
    refused_for(&v, "no contrast-filled heart chamber or aortic root");
}

#[test]
fn the_real_ctas_ascending_aorta_is_a_tube_of_adult_size() {
    // The ascending-aorta finder on the real scan: its ascending aorta is a free-standing tube
    // of adult calibre (20–40 mm, Hager et al. 2002) running mostly upwards; without contrast,
    // no tube is found.
    use tavr_volume::aorta::{AortaParams, find};
    let v = real_cta();
    let f = find(&v, &AortaParams::default()).expect("find");
    assert!(
        f.tubes.iter().any(|a| (10.0..=20.0).contains(&a.radius_mm)
            && a.axis[2] > 30f64.to_radians().cos()
            && a.length_mm >= 20.0),
        "{f:?}"
    );
    let mut v = v;
    for x in &mut v.data {
        if *x > 150.0 {
            *x = 40.0;
        }
    }
    let f = find(&v, &AortaParams::default()).expect("find");
    assert!(f.tubes.is_empty(), "{f:?}");
}

#[test]
fn the_guide_keeps_the_template_root_on_the_real_ctas_aorta() {
    // With the shipped model's blood-pool atlas alone, the template's aortic root lands more
    // than 25 mm from any tube the finder sees (over the left atrium: issue 24); the guided
    // locator keeps it within the tolerance of a tube of aortic calibre.
    use tavr_volume::crop::AutoCentreParams;
    use tavr_volume::locator::{AtlasRef, BloodAtlas};
    let atlas_path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fea_templates/default-coarse/model/locator.nii.gz");
    let atlas = BloodAtlas::read(&AtlasRef::of(&atlas_path).expect("ref")).expect("atlas");
    let v = real_cta();
    let p = AutoCentreParams::default();
    let g = atlas.locate_guided(&v, &p).expect("guided");
    let root = |c: [f64; 3]| [0, 1, 2].map(|i| c[i] + p.aorta.root_offset_mm[i]);
    let tubes = tavr_volume::aorta::find(&v, &p.aorta.finder)
        .expect("find")
        .tubes;
    let nearest = |x: [f64; 3]| {
        tubes
            .iter()
            .map(|t| t.distance_to_centreline(x, p.aorta.below_mm))
            .fold(f64::INFINITY, f64::min)
    };
    assert!(nearest(root(g.atlas_alone.centre)) > 25.0, "{g:?}");
    let t = g.tube.as_ref().expect("a tube");
    assert!((10.0..=20.0).contains(&t.radius_mm), "{t:?}");
    assert!(
        t.distance_to_centreline(root(g.centre), p.aorta.below_mm) <= p.aorta.tolerance_mm + 2.0,
        "{g:?}"
    );
}

#[test]
fn a_synthetic_ascending_aorta_is_found_with_its_axis_and_radius() {
    // A 30 mm tube tilted 20° from S (400 HU) rising from a 60 mm ventricle, in 40 HU tissue
    // inside air; a 22 mm descending aorta straight up behind it.
    let tilt = 20f64.to_radians();
    let axis = [tilt.sin(), 0.0, tilt.cos()];
    let v = draw([100, 100, 120], 2.0, |x| {
        let asc_a = [0.0, 20.0, -40.0];
        let asc_b = [0, 1, 2].map(|i| asc_a[i] + 120.0 * axis[i]);
        if ellipsoid(x, [0.0, 20.0, -60.0], [30.0, 30.0, 30.0])
            || seg_dist(x, asc_a, asc_b) < 15.0
            || seg_dist(x, [-10.0, -50.0, -110.0], [-10.0, -50.0, 110.0]) < 11.0
        {
            400.0
        } else if ellipsoid(x, [0.0, 0.0, 0.0], [95.0, 95.0, 500.0]) {
            40.0
        } else {
            -1000.0
        }
    });
    let f = tavr_volume::aorta::find(&v, &Default::default()).expect("find");
    assert_eq!(f.tubes.len(), 2, "{f:?}");
    let a = f
        .tubes
        .iter()
        .find(|t| t.bottom[1] > 0.0)
        .expect("the anterior tube");
    assert!((a.radius_mm - 15.0).abs() <= 2.0, "{a:?}");
    let cos = (0..3).map(|i| a.axis[i] * axis[i]).sum::<f64>();
    assert!(
        cos > 5f64.to_radians().cos(),
        "axis {:?} vs {axis:?}",
        a.axis
    );
}
