//! The `qc` stage's contract: its parameters, version, the file it writes and the report in it.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_mesh::quality::QualitySummary;
use tavr_volume::Volume;

use crate::QcError;
use crate::image::{self, ImageChecks};
use crate::mesh_checks::{self, Annulus, LandmarkPositions, ThicknessChange};
// The params and the verdict are shared with the gate modules, so they are defined below them
// (`gate`, which imports nothing from them); this contract re-exports them.
pub use crate::gate::{QcParams, Verdict};

/// Stage version (bump when the computation changes). 2: plausibility and image gates.
/// 3: the aortic wall in a region brighter than the lumen (`image.wall_in_bright_fraction`).
pub const VERSION: u32 = 3;
/// `qc.json` format version. 2: `image`, thickness change gate, annulus gate. 3:
/// `image.wall_in_bright_fraction`.
pub const RECORD_FORMAT: u32 = 3;
/// The file the stage writes into its output directory.
pub const QC_JSON: &str = "qc.json";

/// `qc.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QcReport {
    pub record_format: u32,
    /// All fail gates passed (a deck may be written).
    pub passed: bool,
    /// Why a gate failed (empty when passed).
    pub failures: Vec<String>,
    /// Warnings (deck written, study flagged).
    pub warnings: Vec<String>,
    pub quality: QualitySummary,
    pub thickness: Vec<ThicknessChange>,
    pub annulus: Annulus,
    pub landmarks: LandmarkPositions,
    /// The CT sampled where the mesh is (`None` without a CT).
    pub image: Option<ImageChecks>,
    pub params: QcParams,
}

/// Computes the QC report of `mesh` (template connectivity, world RAS mm) against `template`,
/// sampling `ct` for the image gates when given and enabled.
pub fn qc(
    mesh: &Mesh,
    template: &Mesh,
    lm: &tavr_template::Landmarks,
    ct: Option<&Volume>,
    params: &QcParams,
) -> Result<QcReport, QcError> {
    let m = mesh_checks::measure(mesh, template, lm)?;
    let mut v = Verdict::default();
    mesh_checks::gates(&m, params, &mut v);
    let image = match ct {
        Some(ct) if params.image_gates => {
            let checks = image::measure(mesh, ct, params).ok_or_else(|| {
                QcError::Mesh("no AORTA component or a singular CT affine".into())
            })?;
            image::gates(&checks, params, &mut v);
            Some(checks)
        }
        _ => None,
    };
    Ok(QcReport {
        record_format: RECORD_FORMAT,
        passed: v.failures.is_empty(),
        failures: v.failures,
        warnings: v.warnings,
        quality: m.quality,
        thickness: m.thickness,
        annulus: m.annulus,
        landmarks: m.landmarks,
        image,
        params: params.clone(),
    })
}

/// The `qc` stage: writes `out_dir/qc.json` (always, also when a gate fails: the deck stage
/// reads it and refuses a failed mesh).
pub fn qc_stage(
    mesh: &Mesh,
    template: &Mesh,
    lm: &tavr_template::Landmarks,
    ct: Option<&Volume>,
    params: &QcParams,
    out_dir: &Path,
) -> Result<QcReport, QcError> {
    let report = qc(mesh, template, lm, ct, params)?;
    let path = out_dir.join(QC_JSON);
    let werr = |e: Box<dyn std::error::Error + Send + Sync>| QcError::Write {
        path: path.clone(),
        err: e,
    };
    std::fs::create_dir_all(out_dir).map_err(|e| werr(Box::new(e)))?;
    let text = serde_json::to_vec_pretty(&report).map_err(|e| werr(Box::new(e)))?;
    tavr_mesh::fsutil::atomic_write(&path, &text).map_err(|e| werr(Box::new(e)))?;
    Ok(report)
}

/// The verdict of a `qc.json` and the measurement the deck sizes its device by: what the
/// deck obeys, typed (the fields of [`QcReport`] of the same names).
#[derive(Debug, Clone, Deserialize)]
pub struct QcVerdict {
    pub passed: bool,
    pub failures: Vec<String>,
    pub warnings: Vec<String>,
    /// `annulus` (absent in records without one).
    #[serde(default)]
    pub annulus: Option<AnnulusSize>,
}

/// The annulus size of a `qc.json` ([`Annulus::diameter_mm`]; `None` where it was not finite,
/// which `qc.json` stores as `null`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct AnnulusSize {
    pub diameter_mm: Option<f64>,
}

/// Reads the verdict of a `qc.json` written by [`qc_stage`]. (Only the verdict: statistics of
/// empty element sets are non-finite and stored as `null`, which the full report does not
/// read back.)
pub fn read_verdict(path: &Path) -> Result<QcVerdict, QcError> {
    let rerr = |e: Box<dyn std::error::Error + Send + Sync>| QcError::Read {
        path: path.to_path_buf(),
        err: e,
    };
    let bytes = std::fs::read(path).map_err(|e| rerr(Box::new(e)))?;
    serde_json::from_slice(&bytes).map_err(|e| rerr(Box::new(e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_verdict_reads_the_annulus_size_and_tolerates_a_missing_one() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join(QC_JSON);
        let read = |text: &str| {
            std::fs::write(&p, text).expect("write");
            read_verdict(&p).expect("verdict")
        };
        let v = read(
            r#"{"passed": true, "failures": [], "warnings": ["w"], "annulus": {"centre": [0, 0, 0], "normal": [0, 0, 1], "diameter_mm": 24.5}}"#,
        );
        assert!(v.passed && v.warnings == ["w"]);
        assert_eq!(v.annulus.and_then(|a| a.diameter_mm), Some(24.5));
        // Non-finite measurements are written as null.
        let v = read(
            r#"{"passed": false, "failures": ["f"], "warnings": [], "annulus": {"centre": [null, null, null], "normal": [null, null, null], "diameter_mm": null}}"#,
        );
        assert_eq!(v.failures, ["f"]);
        assert_eq!(v.annulus.and_then(|a| a.diameter_mm), None);
        let v = read(r#"{"passed": false, "failures": [], "warnings": []}"#);
        assert!(v.annulus.is_none());
    }
}
