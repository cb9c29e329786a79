//! ROI crop: trilinear resampling onto an axis-aligned RAS grid, HU windowing, and the
//! automatic ROI-centre locator.
//!
//! # Frames
//! A crop of `size` voxels per side at `spacing_mm` around `centre` (world RAS mm) has the
//! crop→world affine
//!
//! ```text
//! world(i, j, k) = corner + spacing_mm · (i, j, k),   corner = centre − size · spacing_mm / 2
//! ```
//!
//! i.e. crop array axis 0 ↔ +R, 1 ↔ +A, 2 ↔ +S, with no rotation whatever the source orientation
//! (which is what makes crops of the same anatomy identical for RAS, LPS, permuted or oblique
//! source files). Voxel 0 is centred on the ROI corner and voxel `size/2` on the centre, exactly as
//! the reference DeepCarve crop (`run_crop_volume_single` in the reference implementation's Slicer
//! module: `x_RAS = q + 1.25·v`, `q = centre − 80 mm`), so its templates and weights apply
//! unchanged.
//!
//! # Sampling
//! Source voxel centres are at integer indices (`align_corners = True` semantics). A
//! neighbour outside the scan contributes `fill_hu` (the reference's zero padding in raw
//! units = 0 HU, water), so the value blends smoothly into the fill at the scan boundary.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::affine::Affine;
use crate::contrast::ContrastEvidence;
use crate::error::CropError;
pub use crate::intensity::{Normalise, NormaliseRecord};
pub use crate::lattice::resample;
use crate::lattice::{for_each_neighbour6, resample_counting, world_lattice};
pub use crate::locator::AutoCentreParams;
use crate::read::Volume;

/// An intensity window: `y = clamp((hu − min_hu) / (max_hu − min_hu), 0, 1)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HuWindow {
    pub min_hu: f32,
    pub max_hu: f32,
}

impl HuWindow {
    /// The heart network's window, [−158, 864] HU (Pak et al., IEEE TMI 2024, §V-A).
    pub const HEART: HuWindow = HuWindow {
        min_hu: -158.0,
        max_hu: 864.0,
    };
    /// The calcification network's window, [−200, 1500] HU.
    pub const CALCIFICATION: HuWindow = HuWindow {
        min_hu: -200.0,
        max_hu: 1500.0,
    };

    /// Maps one HU value into [0, 1].
    #[inline]
    pub fn apply(&self, hu: f32) -> f32 {
        ((hu - self.min_hu) / (self.max_hu - self.min_hu)).clamp(0.0, 1.0)
    }
}

impl Default for HuWindow {
    fn default() -> Self {
        HuWindow::HEART
    }
}

/// Crop parameters. Serde-serialisable (the orchestrator hashes them into cache keys); every
/// field has a default, so `{}` is the reference crop with an automatic centre.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CropParams {
    /// Voxels per side (default 128).
    pub size: usize,
    /// Isotropic spacing in mm (default 1.25).
    pub spacing_mm: f64,
    /// HU used where the crop leaves the scan (default 0 HU, as the reference).
    pub fill_hu: f32,
    /// Normalisation window (default [−158, 864] HU).
    pub window: HuWindow,
    /// ROI centre in world RAS mm; `None` runs [`auto_centre`].
    pub centre: Option<[f64; 3]>,
    /// Locator settings, used only when `centre` is `None`.
    pub auto_centre: AutoCentreParams,
    /// The check that the scan holds a contrast-filled heart ([`crate::contrast`]; the crop
    /// stage refuses a scan that fails it).
    pub contrast: crate::contrast::ContrastParams,
    /// Per-study intensity normalisation before the window ([`crate::intensity`]); off by
    /// default, and left out of the serialised parameters (and so of cache keys) while off.
    #[serde(skip_serializing_if = "Normalise::is_off")]
    pub normalise: Normalise,
}

impl Default for CropParams {
    fn default() -> Self {
        CropParams {
            size: 128,
            spacing_mm: 1.25,
            fill_hu: 0.0,
            window: HuWindow::HEART,
            centre: None,
            auto_centre: AutoCentreParams::default(),
            contrast: crate::contrast::ContrastParams::default(),
            normalise: Normalise::default(),
        }
    }
}

impl CropParams {
    /// Checks every field; the stage calls this before reading the volume.
    pub fn validate(&self) -> Result<(), CropError> {
        let bad = |field, value: String, reason| {
            Err(CropError::BadParam {
                field,
                value,
                reason,
            })
        };
        // 512³ f32 is 512 MiB; anything larger is a typo, not a crop.
        if !(1..=512).contains(&self.size) {
            return bad("size", self.size.to_string(), "must be 1..=512 voxels");
        }
        if !(self.spacing_mm.is_finite() && self.spacing_mm > 0.0) {
            return bad(
                "spacing_mm",
                self.spacing_mm.to_string(),
                "must be finite and positive",
            );
        }
        if !self.fill_hu.is_finite() {
            return bad("fill_hu", self.fill_hu.to_string(), "must be finite");
        }
        let w = self.window;
        if !(w.min_hu.is_finite() && w.max_hu.is_finite() && w.max_hu > w.min_hu) {
            return bad(
                "window",
                format!("[{}, {}]", w.min_hu, w.max_hu),
                "needs finite min_hu < max_hu",
            );
        }
        if let Some(c) = self.centre
            && !c.iter().all(|v| v.is_finite())
        {
            return bad("centre", format!("{c:?}"), "must be finite world RAS mm");
        }
        let a = &self.auto_centre;
        if !(a.grid_mm.is_finite() && a.grid_mm >= 0.5) {
            return bad(
                "auto_centre.grid_mm",
                a.grid_mm.to_string(),
                "must be at least 0.5 mm",
            );
        }
        if !(a.min_hu.is_finite() && a.max_hu.is_finite() && a.max_hu > a.min_hu) {
            return bad(
                "auto_centre.min_hu/max_hu",
                format!("[{}, {}]", a.min_hu, a.max_hu),
                "needs min_hu < max_hu",
            );
        }
        if !(a.min_volume_ml.is_finite() && a.min_volume_ml >= 0.0) {
            return bad(
                "auto_centre.min_volume_ml",
                a.min_volume_ml.to_string(),
                "must be ≥ 0",
            );
        }
        if !(a.centrality_sigma_mm.is_finite() && a.centrality_sigma_mm > 0.0) {
            return bad(
                "auto_centre.centrality_sigma_mm",
                a.centrality_sigma_mm.to_string(),
                "must be positive",
            );
        }
        if let Some((field, value, reason)) = a.aorta.invalid() {
            return bad(field, value, reason);
        }
        if let Some((field, value, reason)) = self.normalise.invalid() {
            return bad(field, value, reason);
        }
        Ok(())
    }
}

/// Where a crop sits in the world: a cube of `size³` voxels at `spacing_mm` around `centre`.
/// See the module docs for the exact voxel→world map.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropGeometry {
    pub size: usize,
    pub spacing_mm: f64,
    /// World RAS mm; voxel `(size/2, size/2, size/2)` is centred here.
    pub centre: [f64; 3],
}

impl CropGeometry {
    /// World position of voxel (0, 0, 0): `centre − size · spacing / 2`.
    pub fn corner(&self) -> [f64; 3] {
        let h = self.size as f64 * self.spacing_mm / 2.0;
        [self.centre[0] - h, self.centre[1] - h, self.centre[2] - h]
    }

    /// The crop→world affine (crop voxel index → world RAS mm).
    pub fn affine(&self) -> Affine {
        Affine::scale_translate([self.spacing_mm; 3], self.corner())
    }

    /// The same grid moved to a new centre (the second, re-centred pass).
    pub fn recentred(&self, centre: [f64; 3]) -> CropGeometry {
        CropGeometry { centre, ..*self }
    }
}

/// How the ROI centre was chosen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CentreChoice {
    /// Given by the caller (cohort file, or a re-centre on a predicted mesh).
    Given,
    /// Centroid of the contrast blood pool found by [`auto_centre`].
    BloodPool {
        /// Volume of the chosen component after erosion (ml).
        volume_ml: f64,
        /// Its mean HU.
        mean_hu: f64,
        /// Distance of the centroid from the scan centre (mm).
        offset_from_scan_centre_mm: f64,
        /// Spacing of the grid it was found on (mm).
        grid_mm: f64,
    },
    /// Where the blood-pool atlas matched best ([`crate::locator`]).
    Atlas {
        /// Normalised correlation at the optimum (1 = perfect match).
        score: f64,
        /// Distance from the blood-pool centroid (mm), for diagnosis.
        from_blood_pool_mm: f64,
        /// Spacing of the atlas and of the search lattice (mm).
        grid_mm: f64,
        /// What the ascending-aorta guide did (`None`: it is off).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        aorta: Option<AortaGuideRecord>,
    },
    /// No blood pool was found; the scan's centre was used. A warning is recorded.
    ScanCentre { reason: String },
}

/// What the ascending-aorta guide of the atlas locator did
/// ([`crate::locator::BloodAtlas::locate_guided`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AortaGuideRecord {
    /// The tube the template's aortic root was put on; `None` when no tube qualified or no
    /// centre put the root near one, and the atlas alone placed the crop (a warning says so).
    pub tube: Option<crate::aorta::Tube>,
    /// Tubes wide enough to be the ascending aorta.
    pub candidates: usize,
    /// The atlas's own optimum (world RAS mm), and how far the guide moved the centre from it.
    pub atlas_alone: [f64; 3],
    pub moved_mm: f64,
}

/// A resampled, windowed crop.
///
/// # Shapes
/// `data.len() == size³`, NIfTI order (`i` fastest): voxel `(i, j, k)` at
/// `data[i + size·(j + size·k)]`, array axis 0 ↔ R, 1 ↔ A, 2 ↔ S.
///
/// # Units
/// `data` is windowed intensity in [0, 1] (see [`HuWindow::apply`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Crop {
    pub geometry: CropGeometry,
    /// Crop→world (RAS mm); equal to `geometry.affine()`.
    pub affine: Affine,
    pub window: HuWindow,
    pub fill_hu: f32,
    pub centre_choice: CentreChoice,
    /// The intensity normalisation applied before the window (`None`: off).
    pub normalisation: Option<NormaliseRecord>,
    /// Fraction of crop voxels whose centre lies outside the scan.
    pub outside_fraction: f64,
    pub data: Vec<f32>,
}

impl Crop {
    /// Linear index of voxel `(i, j, k)`.
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        let n = self.geometry.size;
        i + n * (j + n * k)
    }
}

/// Crops `vol` per `params`: picks the centre (given or [`auto_centre`]), resamples
/// trilinearly onto the RAS-aligned grid (module docs), normalises the intensity when
/// `params.normalise` is on ([`crate::intensity`]) and applies the window.
pub fn crop(vol: &Volume, params: &CropParams) -> Result<Crop, CropError> {
    crop_measured(vol, params, None)
}

/// [`crop`] with the scan's contrast evidence already measured with `params.contrast` (the
/// crop stage measures it for its check; normalisation takes the blood-pool HU from it).
pub fn crop_measured(
    vol: &Volume,
    params: &CropParams,
    evidence: Option<&ContrastEvidence>,
) -> Result<Crop, CropError> {
    params.validate()?;
    let normalisation = if params.normalise.enabled {
        let blood = match evidence {
            Some(e) => e.core_median_hu,
            None => crate::contrast::measure(vol, &params.contrast)?.core_median_hu,
        };
        Some(params.normalise.record(blood))
    } else {
        None
    };
    crop_scaled(vol, params, normalisation)
}

/// The same crop as `previous` (size, spacing, fill, window and the intensity scale it
/// applied) around a new `centre`: the heart stage's re-centred passes.
pub fn recrop(vol: &Volume, previous: &Crop, centre: [f64; 3]) -> Result<Crop, CropError> {
    let params = CropParams {
        size: previous.geometry.size,
        spacing_mm: previous.geometry.spacing_mm,
        fill_hu: previous.fill_hu,
        window: previous.window,
        centre: Some(centre),
        ..CropParams::default()
    };
    params.validate()?;
    crop_scaled(vol, &params, previous.normalisation)
}

fn crop_scaled(
    vol: &Volume,
    params: &CropParams,
    normalisation: Option<NormaliseRecord>,
) -> Result<Crop, CropError> {
    let (centre, centre_choice) = match params.centre {
        Some(c) => (c, CentreChoice::Given),
        None => match &params.auto_centre.atlas {
            None => auto_centre(vol, &params.auto_centre)?,
            Some(r) => atlas_centre(vol, &params.auto_centre, r)?,
        },
    };
    let geometry = CropGeometry {
        size: params.size,
        spacing_mm: params.spacing_mm,
        centre,
    };
    let (mut data, outside) =
        resample_counting(vol, &geometry.affine(), [params.size; 3], params.fill_hu)?;
    let w = params.window;
    match &normalisation {
        None => data.par_iter_mut().for_each(|v| *v = w.apply(*v)),
        Some(r) => data.par_iter_mut().for_each(|v| *v = w.apply(r.apply(*v))),
    }
    Ok(Crop {
        geometry,
        affine: geometry.affine(),
        window: w,
        fill_hu: params.fill_hu,
        centre_choice,
        normalisation,
        outside_fraction: outside as f64 / data.len() as f64,
        data,
    })
}

/// The HU (unwindowed) crop on a given geometry, e.g. for the calcification window.
pub fn crop_hu(vol: &Volume, geometry: &CropGeometry, fill_hu: f32) -> Result<Vec<f32>, CropError> {
    Ok(resample_counting(vol, &geometry.affine(), [geometry.size; 3], fill_hu)?.0)
}

/// The centre of [`crate::locator::BloodAtlas::locate`] with the atlas `r`; the scan centre
/// (with the reason) when the scan holds no contrast blood at all.
fn atlas_centre(
    vol: &Volume,
    p: &AutoCentreParams,
    r: &crate::locator::AtlasRef,
) -> Result<([f64; 3], CentreChoice), CropError> {
    let (pool, choice) = auto_centre(vol, p)?;
    if matches!(choice, CentreChoice::ScanCentre { .. }) {
        return Ok((pool, choice));
    }
    let atlas = crate::locator::BloodAtlas::read(r)?;
    let m = atlas.locate_guided(vol, p)?;
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    let aorta = p.aorta.enabled.then(|| AortaGuideRecord {
        tube: m.tube.clone(),
        candidates: m.candidates,
        atlas_alone: m.atlas_alone.centre,
        moved_mm: dist(m.centre, m.atlas_alone.centre),
    });
    Ok((
        m.centre,
        CentreChoice::Atlas {
            score: m.score,
            from_blood_pool_mm: dist(m.centre, pool),
            grid_mm: atlas.spacing_mm,
            aorta,
        },
    ))
}

/// Largest coarse-grid side the locator uses; the grid spacing grows for larger scans.
const MAX_GRID_SIDE: f64 = 200.0;

/// Finds an ROI centre automatically: the centroid of the contrast blood pool.
///
/// 1. Resample the scan onto a coarse world-aligned grid (`grid_mm`, lattice anchored at the
///    world origin so every orientation of a file samples the same points; air fill outside).
/// 2. Threshold to `[min_hu, max_hu]` and erode once (6-neighbourhood), which cuts ribs, thin
///    vessels and bridges between the heart and the spine.
/// 3. Label 6-connected components; score each by `volume_ml · exp(−d²/2σ²)` with `d` the
///    distance of its centroid from the scan centre (the heart dominates a cardiac FOV; the
///    spine and liver are off-centre or below threshold).
/// 4. Return the best component's centroid, or the scan centre if nothing qualifies.
///
/// The result is a first-pass centre; the pipeline re-centres on the predicted mesh
/// ([`CropGeometry::recentred`]).
pub fn auto_centre(
    vol: &Volume,
    p: &AutoCentreParams,
) -> Result<([f64; 3], CentreChoice), CropError> {
    let scan_centre = vol.centre_world();
    let (lo, hi) = vol.world_bounds();
    let mut h = p.grid_mm;
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    if extent / h > MAX_GRID_SIDE {
        h = extent / MAX_GRID_SIDE;
    }
    let (grid, dims) = world_lattice(vol, h);
    if dims.iter().any(|&d| d < 3) {
        let reason = format!("scan is too thin for the {h:.1} mm locator grid");
        return Ok((scan_centre, CentreChoice::ScanCentre { reason }));
    }
    let hu = resample(vol, &grid, dims, -1024.0)?;
    let [nx, ny, nz] = dims;
    let idx = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);
    let mask: Vec<bool> = hu.iter().map(|&v| v >= p.min_hu && v <= p.max_hu).collect();
    let mut eroded = vec![false; mask.len()];
    for k in 1..nz - 1 {
        for j in 1..ny - 1 {
            for i in 1..nx - 1 {
                let c = idx(i, j, k);
                eroded[c] = mask[c]
                    && mask[c - 1]
                    && mask[c + 1]
                    && mask[c - nx]
                    && mask[c + nx]
                    && mask[c - nx * ny]
                    && mask[c + nx * ny];
            }
        }
    }

    // Connected components by an explicit stack (no recursion depth to overflow).
    let mut label = vec![0u32; mask.len()];
    let mut best: Option<(f64, [f64; 3], f64, f64)> = None; // (score, centroid, ml, mean_hu)
    let mut stack = Vec::new();
    let mut next = 0u32;
    let voxel_ml = h * h * h / 1000.0;
    for seed in 0..eroded.len() {
        if !eroded[seed] || label[seed] != 0 {
            continue;
        }
        next += 1;
        label[seed] = next;
        stack.push(seed);
        let (mut count, mut sum, mut sum_hu) = (0usize, [0f64; 3], 0f64);
        while let Some(c) = stack.pop() {
            let (i, j, k) = (c % nx, (c / nx) % ny, c / (nx * ny));
            count += 1;
            sum[0] += i as f64;
            sum[1] += j as f64;
            sum[2] += k as f64;
            sum_hu += f64::from(hu[c]);
            for_each_neighbour6(c, dims, |n| {
                if eroded[n] && label[n] == 0 {
                    label[n] = next;
                    stack.push(n);
                }
            });
        }
        let ml = count as f64 * voxel_ml;
        if ml < p.min_volume_ml {
            continue;
        }
        let n = count as f64;
        let centroid = grid.apply([sum[0] / n, sum[1] / n, sum[2] / n]);
        let d2: f64 = (0..3).map(|a| (centroid[a] - scan_centre[a]).powi(2)).sum();
        let score = ml * (-d2 / (2.0 * p.centrality_sigma_mm.powi(2))).exp();
        if best.is_none_or(|b| score > b.0) {
            best = Some((score, centroid, ml, sum_hu / n));
        }
    }
    Ok(match best {
        Some((_, c, volume_ml, mean_hu)) => {
            let d: f64 = (0..3)
                .map(|a| (c[a] - scan_centre[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            (
                c,
                CentreChoice::BloodPool {
                    volume_ml,
                    mean_hu,
                    offset_from_scan_centre_mm: d,
                    grid_mm: h,
                },
            )
        }
        None => {
            let reason = format!(
                "no component of at least {} ml in [{}, {}] HU (non-contrast scan?)",
                p.min_volume_ml, p.min_hu, p.max_hu
            );
            (scan_centre, CentreChoice::ScanCentre { reason })
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(dims: [usize; 3], aff: Affine) -> Volume {
        // f(world) = x + 2y + 3z, linear, so trilinear interpolation reproduces it exactly.
        let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = aff.apply([i as f64, j as f64, k as f64]);
                    data.push((p[0] + 2.0 * p[1] + 3.0 * p[2]) as f32);
                }
            }
        }
        Volume::new(dims, data, aff).expect("valid volume")
    }

    #[test]
    fn resample_reproduces_linear_field() {
        let src = Affine::from_linear(
            [[0.0, -0.9, 0.0], [0.8, 0.0, 0.0], [0.0, 0.0, 1.1]],
            [30.0, -5.0, -20.0],
        );
        let vol = ramp([40, 50, 30], src);
        let geo = CropGeometry {
            size: 16,
            spacing_mm: 1.25,
            centre: [12.0, 15.0, -5.0],
        };
        let out = crop_hu(&vol, &geo, -1000.0).expect("crop");
        let aff = geo.affine();
        for (n, v) in out.iter().enumerate() {
            let (i, j, k) = (n % 16, (n / 16) % 16, n / 256);
            let p = aff.apply([i as f64, j as f64, k as f64]);
            let want = p[0] + 2.0 * p[1] + 3.0 * p[2];
            assert!(
                (f64::from(*v) - want).abs() < 1e-3,
                "{i} {j} {k}: {v} vs {want}"
            );
        }
    }

    #[test]
    fn outside_is_filled() {
        let vol = ramp([4, 4, 4], Affine::IDENTITY);
        let geo = CropGeometry {
            size: 8,
            spacing_mm: 1.0,
            centre: [100.0, 100.0, 100.0],
        };
        let out = crop_hu(&vol, &geo, 7.0).expect("crop");
        assert!(out.iter().all(|&v| v == 7.0));
    }

    #[test]
    fn geometry_matches_reference_convention() {
        let geo = CropGeometry {
            size: 128,
            spacing_mm: 1.25,
            centre: [10.0, 20.0, 30.0],
        };
        let a = geo.affine();
        assert_eq!(a.apply([0.0; 3]), [-70.0, -60.0, -50.0]);
        assert_eq!(a.apply([64.0; 3]), [10.0, 20.0, 30.0]);
        assert_eq!(geo.recentred([0.0; 3]).affine().apply([64.0; 3]), [0.0; 3]);
    }

    #[test]
    fn window_maps_zero_hu_like_reference() {
        assert!((HuWindow::HEART.apply(0.0) - 0.1546).abs() < 1e-4);
        assert_eq!(HuWindow::HEART.apply(-2000.0), 0.0);
        assert_eq!(HuWindow::HEART.apply(5000.0), 1.0);
    }

    #[test]
    fn params_reject_nonsense() {
        let p = CropParams {
            spacing_mm: f64::NAN,
            ..CropParams::default()
        };
        assert!(matches!(
            p.validate(),
            Err(CropError::BadParam {
                field: "spacing_mm",
                ..
            })
        ));
        let p = CropParams {
            window: HuWindow {
                min_hu: 5.0,
                max_hu: 5.0,
            },
            ..CropParams::default()
        };
        assert!(matches!(
            p.validate(),
            Err(CropError::BadParam {
                field: "window",
                ..
            })
        ));
        let p: CropParams = serde_json::from_str("{}").expect("defaults");
        assert_eq!(p, CropParams::default());
        assert!(serde_json::from_str::<CropParams>(r#"{"sise": 3}"#).is_err());
    }

    /// Soft tissue at 50 HU with a 30 mm ball of contrast blood at `blood` HU.
    fn ball_scan(blood: f32) -> Volume {
        let dims = [60, 60, 60];
        let aff = Affine::scale_translate([2.0; 3], [-60.0; 3]);
        let mut data = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = aff.apply([i as f64, j as f64, k as f64]);
                    let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                    data.push(if d < 30.0 { blood } else { 50.0 });
                }
            }
        }
        Volume::new(dims, data, aff).expect("valid")
    }

    #[test]
    fn normalisation_gives_two_doses_of_contrast_one_crop() {
        let on = CropParams {
            size: 32,
            spacing_mm: 3.0,
            centre: Some([0.0; 3]),
            normalise: Normalise {
                enabled: true,
                ..Normalise::default()
            },
            ..CropParams::default()
        };
        // 600 HU blood and 30 HU tissue is 400 HU blood and 20 HU tissue at two thirds the dose.
        let mut hi = ball_scan(600.0);
        hi.data
            .iter_mut()
            .for_each(|v| *v = if *v > 100.0 { *v } else { 30.0 });
        let mut lo = ball_scan(400.0);
        lo.data
            .iter_mut()
            .for_each(|v| *v = if *v > 100.0 { *v } else { 20.0 });
        let a = crop(&hi, &on).expect("crop");
        let b = crop(&lo, &on).expect("crop");
        let ra = a.normalisation.expect("recorded");
        assert!((ra.measured_blood_hu - 600.0).abs() < 1e-3, "{ra:?}");
        assert!((ra.scale - 2.0 / 3.0).abs() < 1e-9 && !ra.clamped);
        assert_eq!(b.normalisation.expect("recorded").scale, 1.0);
        let worst = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-5, "normalised crops differ by {worst}");
        // Off: the window alone, so the two doses differ.
        let off = CropParams {
            normalise: Normalise::default(),
            ..on.clone()
        };
        let c = crop(&hi, &off).expect("crop");
        assert!(c.normalisation.is_none());
        assert!(c.data.iter().zip(&b.data).any(|(x, y)| (x - y).abs() > 0.1));
        // Off is left out of the serialised parameters (and so of cache keys).
        let text = serde_json::to_string(&off).expect("json");
        assert!(!text.contains("normalise"), "{text}");
        assert!(
            serde_json::to_string(&on)
                .expect("json")
                .contains("normalise")
        );
        // A re-centred crop keeps the first crop's scale.
        let r = recrop(&hi, &a, [3.0, 0.0, 0.0]).expect("recrop");
        assert_eq!(r.normalisation, a.normalisation);
        assert_eq!(r.geometry.centre, [3.0, 0.0, 0.0]);
        let again = crop(
            &hi,
            &CropParams {
                centre: Some([3.0, 0.0, 0.0]),
                ..on.clone()
            },
        )
        .expect("crop");
        assert_eq!(r.data, again.data);
    }

    #[test]
    fn auto_centre_finds_central_blob() {
        // Background 0 HU, a bright 30 mm ball off-centre, a small bright speck elsewhere.
        let dims = [100, 100, 80];
        let aff = Affine::scale_translate([2.0; 3], [-100.0, -100.0, -80.0]);
        let ball = [12.0, -8.0, 5.0];
        let mut data = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = aff.apply([i as f64, j as f64, k as f64]);
                    let d = ((p[0] - ball[0]).powi(2)
                        + (p[1] - ball[1]).powi(2)
                        + (p[2] - ball[2]).powi(2))
                    .sqrt();
                    let s = ((p[0] + 70.0).powi(2) + (p[1] - 60.0).powi(2) + p[2].powi(2)).sqrt();
                    data.push(if d < 30.0 || s < 4.0 { 400.0 } else { 0.0 });
                }
            }
        }
        let vol = Volume::new(dims, data, aff).expect("valid");
        let (c, choice) = auto_centre(&vol, &AutoCentreParams::default()).expect("locator");
        assert!(
            matches!(choice, CentreChoice::BloodPool { .. }),
            "{choice:?}"
        );
        for a in 0..3 {
            assert!((c[a] - ball[a]).abs() < 1.5, "{c:?}");
        }
    }

    #[test]
    fn auto_centre_prefers_the_heart_over_the_spine() {
        // A chest-like scan (2 mm): air outside a soft-tissue body, lungs, a contrast-filled
        // heart (350 HU ball + ascending aorta), a trabecular spine column (300 HU) behind it,
        // bright cortical ribs (1400 HU, above the locator range) and a 120 HU liver below.
        let dims = [130, 110, 80];
        let aff = Affine::scale_translate([2.0; 3], [-130.0, -110.0, -80.0]);
        let heart = [15.0, 10.0, 0.0];
        let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let [x, y, z] = aff.apply([i as f64, j as f64, k as f64]);
                    let body = (x / 120.0).powi(2) + (y / 95.0).powi(2) < 1.0;
                    let ring = ((x / 112.0).powi(2) + (y / 88.0).powi(2) - 1.0).abs() < 0.04;
                    let lung = ((x.abs() - 65.0) / 45.0).powi(2) + (y / 60.0).powi(2) < 1.0;
                    let d_heart =
                        ((x - heart[0]).powi(2) + (y - heart[1]).powi(2) + (z - heart[2]).powi(2))
                            .sqrt();
                    let aorta = (x - 5.0).powi(2) + (y - 20.0).powi(2) < 14.0f64.powi(2) && z > 0.0;
                    let spine = x.powi(2) + (y + 70.0).powi(2) < 18.0f64.powi(2);
                    let liver = z < -45.0 && x < 0.0 && body;
                    let v = if !body {
                        -1000.0
                    } else if ring {
                        1400.0
                    } else if d_heart < 45.0 || aorta {
                        350.0
                    } else if spine {
                        300.0
                    } else if lung {
                        -800.0
                    } else if liver {
                        120.0
                    } else {
                        40.0
                    };
                    data.push(v);
                }
            }
        }
        let vol = Volume::new(dims, data, aff).expect("valid");
        let (c, choice) = auto_centre(&vol, &AutoCentreParams::default()).expect("locator");
        assert!(
            matches!(choice, CentreChoice::BloodPool { .. }),
            "{choice:?}"
        );
        // The aorta pulls the centroid up a little; the spine must not win.
        let d = ((c[0] - heart[0]).powi(2) + (c[1] - heart[1]).powi(2) + (c[2] - heart[2]).powi(2))
            .sqrt();
        assert!(d < 20.0, "centre {c:?} is {d} mm from the heart");
    }
}
