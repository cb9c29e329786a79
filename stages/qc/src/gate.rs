//! What every gate shares: the thresholds ([`QcParams`], part of the `qc` stage's contract in
//! [`crate::stage`], which re-exports it) and the failures and warnings they collect
//! ([`Verdict`]). Used by [`crate::mesh_checks`], [`crate::image`] and [`crate::stage`];
//! imports nothing from them.

use serde::{Deserialize, Serialize};

/// Gate thresholds (hashed into the stage key). Each bound's source is in its doc.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QcParams {
    /// Fail at or below this scaled Jacobian (Knupp's guidance: elements near 0 are
    /// degenerate; solvers reject ≤ 0).
    pub fail_scaled_jacobian: f64,
    /// Warn below this scaled Jacobian (0.5 is "acceptable" in Knupp's terms; the shipped
    /// templates start at ≥ 0.38, so 0.2 flags real degradation).
    pub warn_scaled_jacobian: f64,
    /// Warn when a thin part's mean relative thickness change (ratio, 0.15 = 15 %) exceeds this.
    pub warn_thickness_change: f64,
    /// Fail when a thin part's mean relative thickness change exceeds this. DeepCarve's
    /// half-resolution model changes thickness by 0.084 mm on average (Pak et al., IEEE TMI
    /// 2024, Table I), the shipped model by 0.125 ± 0.016 mm on held-out phantoms (0.065 before
    /// session 16; MODEL.md), a few per cent of walls and leaflets 1–2 mm thick; 0.3 is
    /// several times that and still below the 0.65–1.0 a misplaced mesh shows (issue 24):
    /// walls and leaflets a third thinner or thicker than the template were stretched over
    /// the wrong structure.
    pub fail_thickness_change: f64,
    /// Plausible annulus diameter (mm, circumcircle of the hinges). Adult aortic annuli
    /// measured by CT for TAVR lie between about 18 and 30 mm and the self-expanding and
    /// balloon-expandable device families cover annuli of 18–30 mm (e.g. Medtronic Evolut
    /// sizing chart: 18–30 mm perimeter-derived); 16–35 mm leaves room for outliers and
    /// measurement error, and refuses what is not an annulus at all.
    pub annulus_diameter_mm: [f64; 2],
    /// A contrast-filled lumen is at least this bright (HU). Unenhanced blood is 30–60 HU and
    /// myocardium and aortic wall stay under ~200 HU in the arterial phase, while the
    /// contrast-enhanced, ECG-synchronised CTA that TAVR planning rests on (SCCT expert
    /// consensus on CT before TAVI/TAVR, Blanke et al., J Cardiovasc Comput Tomogr 2019)
    /// opacifies the root to several hundred HU (the public CTA of issue 24: 400–500 HU).
    pub lumen_min_hu: f64,
    /// The lumen point must exceed the outside point by this much (HU) for the wall to be on
    /// the lumen's edge: half the contrast of opacified blood (≥ 250) over myocardium
    /// (~100–150), well above CT noise of 10–60 HU.
    pub edge_contrast_hu: f64,
    /// Fail when fewer of the aortic wall's lumen-layer hexes (fraction 0–1) sit on the
    /// lumen's edge (module docs of [`crate::image`]).
    pub min_wall_on_edge: f64,
    /// The LV elements' median HU must lie in this range: arterial-phase myocardium is about
    /// 80–160 HU; the bounds allow partial volume with the cavity and wall noise, but refuse a
    /// "myocardium" inside the contrast blood pool (≥ 250 HU) or in fat or lung (< 0 HU).
    pub myocardium_median_hu: [f64; 2],
    /// An aortic wall element lies "in a bright region" when the HU at its centroid exceeds
    /// the lumen points' median by this factor: brighter than the root's own contrast blood,
    /// which an aortic wall (soft tissue, ~40–100 HU, raised by partial volume with the lumen
    /// at most to the lumen's HU) never is, but a neighbouring vessel full of undiluted
    /// contrast (the superior vena cava, through which it arrives from an arm vein: median
    /// 1,334 HU over a 71 cm³ region beside the root of the public real CTA of issue 24,
    /// whose lumen is 466 HU) or calcium is. 1.3 is 90–150 HU above a 300–500 HU lumen: above
    /// the lumen's own variation (noise σ 10–60 HU, a slow gradient along the aorta).
    pub bright_wall_factor: f64,
    /// Warn when more of the aortic wall's elements (fraction 0–1) lie in a bright region.
    pub warn_wall_in_bright: f64,
    /// Fail when more of the aortic wall's elements (fraction 0–1) lie in a bright region:
    /// the wall runs through a contrast-filled neighbour (issue 24: the superior vena cava,
    /// 3–11 mm from the true wall, on realistic phantoms). Calcium does not explain that much:
    /// 5 % of the template's wall is ~1,450 mm³, about the *whole* valve's calcium in severe
    /// aortic stenosis at mean + 2 SD (603 ± 398 mm³ by micro-CT of 35 excised valves, Qatar
    /// Foundation Annual Research Forum, Heart Valve proceedings 2012), and most of a valve's
    /// calcium lies on its leaflets, not the wall.
    pub max_wall_in_bright: f64,
    /// At least this fraction (0–1) of the sample points must lie inside the scan.
    pub min_inside_scan: f64,
    /// Run the image gates (off only for meshes without a CT, e.g. template checks).
    pub image_gates: bool,
}

impl Default for QcParams {
    fn default() -> QcParams {
        QcParams {
            fail_scaled_jacobian: 0.05,
            warn_scaled_jacobian: 0.2,
            warn_thickness_change: 0.15,
            fail_thickness_change: 0.3,
            annulus_diameter_mm: [16.0, 35.0],
            lumen_min_hu: 150.0,
            edge_contrast_hu: 100.0,
            min_wall_on_edge: 0.5,
            myocardium_median_hu: [0.0, 250.0],
            bright_wall_factor: 1.3,
            warn_wall_in_bright: 0.02,
            max_wall_in_bright: 0.05,
            min_inside_scan: 0.9,
            image_gates: true,
        }
    }
}

/// Failures and warnings collected by the gates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Verdict {
    pub failures: Vec<String>,
    pub warnings: Vec<String>,
}

impl Verdict {
    pub fn fail(&mut self, why: impl Into<String>) {
        self.failures.push(why.into());
    }
    pub fn warn(&mut self, why: impl Into<String>) {
        self.warnings.push(why.into());
    }
}
