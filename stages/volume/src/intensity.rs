//! Per-study intensity normalisation of the heart net's input.
//!
//! Scans differ in contrast timing, dose and tube voltage: the opacified lumen of diagnostic
//! arterial-phase cardiac CTA lies anywhere in 250–600 HU (≥ 250 HU is the target of TAVI
//! planning CT: Blanke et al., SCCT expert consensus, JACC Cardiovasc Imaging 2019;12:1–24;
//! aortic peaks near 600 HU at high iodine delivery rates: Bae, Radiology 2010;256:32–61), while
//! the net reads one fixed window ([`crate::HuWindow::HEART`]). With normalisation on, the
//! crop's HU are scaled about `anchor_hu` (water) so that the scan's blood pool lands on
//! `blood_hu` before the window is applied:
//!
//! ```text
//! hu' = anchor_hu + (hu − anchor_hu) · s,   s = clamp((blood_hu − anchor_hu) / (b − anchor_hu), min_scale, max_scale)
//! ```
//!
//! where `b` is the blood-pool HU the contrast check measures ([`crate::contrast`]: the median
//! of the core of the widest contrast-bright region, the aortic root or a left-heart chamber).
//! Water and air keep their place in the window (air only up to the window's lower clamp);
//! myocardium and fat scale with the blood pool, which keeps their contrast to it.
//!
//! The same function makes the crops of `pipeline train` and of the `crop` stage, and a model
//! trained with normalisation records its settings in `input.json`, from which a cohort's crop
//! stage takes them ([`crate::CropParams::normalise`]); so training and inference see the same
//! input. Off by default: a model trained on unscaled crops (the shipped one until a model
//! trained with it replaces it) must be run on unscaled crops.

use serde::{Deserialize, Serialize};

/// Normalisation settings (module docs); `crop.normalise` in a cohort, `normalise` in a
/// model's `input.json`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Normalise {
    pub enabled: bool,
    /// HU the scan's blood pool is scaled to. 400 HU: the middle of the training phantoms'
    /// blood (250–550 HU in the default appearance, 250–600 in the realistic one).
    pub blood_hu: f64,
    /// HU that stays fixed (0: water).
    pub anchor_hu: f64,
    /// Bounds of the scale: a scan whose blood pool is implausibly dim or bright is scaled by
    /// at most 2× either way (the contrast check refuses scans without an opacified pool).
    pub min_scale: f64,
    pub max_scale: f64,
}

impl Default for Normalise {
    fn default() -> Normalise {
        Normalise {
            enabled: false,
            blood_hu: 400.0,
            anchor_hu: 0.0,
            min_scale: 0.5,
            max_scale: 2.0,
        }
    }
}

/// What normalisation did to one scan (`crop.json` → `normalisation`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormaliseRecord {
    /// The blood-pool HU measured in the scan.
    pub measured_blood_hu: f64,
    /// The HU it was scaled to (`blood_hu`).
    pub target_blood_hu: f64,
    pub anchor_hu: f64,
    /// The scale applied about `anchor_hu`.
    pub scale: f64,
    /// Whether the scale hit `min_scale` or `max_scale`.
    pub clamped: bool,
}

impl Normalise {
    /// Whether these are the off defaults (serialised records leave them out, so cache keys
    /// and model files from before normalisation are unchanged).
    pub fn is_off(&self) -> bool {
        !self.enabled
    }

    /// The first invalid field, as (field, value, reason).
    pub fn invalid(&self) -> Option<(&'static str, String, &'static str)> {
        let finite = [
            self.blood_hu,
            self.anchor_hu,
            self.min_scale,
            self.max_scale,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite {
            return Some(("normalise", format!("{self:?}"), "needs finite numbers"));
        }
        if self.blood_hu < self.anchor_hu + 50.0 {
            return Some((
                "normalise.blood_hu",
                self.blood_hu.to_string(),
                "must be at least 50 HU above anchor_hu",
            ));
        }
        if !(self.min_scale > 0.0 && self.min_scale <= 1.0 && self.max_scale >= 1.0) {
            return Some((
                "normalise.min_scale/max_scale",
                format!("[{}, {}]", self.min_scale, self.max_scale),
                "needs 0 < min_scale ≤ 1 ≤ max_scale",
            ));
        }
        None
    }

    /// The scale for a scan whose blood pool measures `measured_hu` (module docs). A pool
    /// at or below the anchor (no contrast) gets `max_scale`, flagged as clamped.
    pub fn record(&self, measured_hu: f64) -> NormaliseRecord {
        let raw = if measured_hu > self.anchor_hu {
            (self.blood_hu - self.anchor_hu) / (measured_hu - self.anchor_hu)
        } else {
            f64::INFINITY
        };
        let scale = raw.clamp(self.min_scale, self.max_scale);
        NormaliseRecord {
            measured_blood_hu: measured_hu,
            target_blood_hu: self.blood_hu,
            anchor_hu: self.anchor_hu,
            scale,
            clamped: scale != raw,
        }
    }
}

impl NormaliseRecord {
    /// One HU value scaled.
    #[inline]
    pub fn apply(&self, hu: f32) -> f32 {
        let a = self.anchor_hu as f32;
        a + (hu - a) * self.scale as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blood_pool_lands_on_the_target_and_water_stays() {
        let n = Normalise {
            enabled: true,
            ..Normalise::default()
        };
        let r = n.record(600.0);
        assert!((r.scale - 400.0 / 600.0).abs() < 1e-12);
        assert!(!r.clamped);
        assert!((r.apply(600.0) - 400.0).abs() < 1e-3);
        assert_eq!(r.apply(0.0), 0.0);
        assert!(
            (r.apply(150.0) - 100.0).abs() < 1e-3,
            "myocardium scales with the pool"
        );
        // A dim pool is brightened at most 2×; none at all is flagged.
        assert_eq!(n.record(150.0).scale, 2.0);
        assert!(n.record(150.0).clamped);
        assert!(n.record(-20.0).clamped);
        assert_eq!(n.record(-20.0).scale, 2.0);
    }

    #[test]
    fn invalid_settings_name_their_field() {
        let bad = Normalise {
            blood_hu: 20.0,
            ..Normalise::default()
        };
        assert_eq!(bad.invalid().map(|b| b.0), Some("normalise.blood_hu"));
        let bad = Normalise {
            min_scale: 0.0,
            ..Normalise::default()
        };
        assert_eq!(
            bad.invalid().map(|b| b.0),
            Some("normalise.min_scale/max_scale")
        );
        assert_eq!(Normalise::default().invalid(), None);
    }
}
