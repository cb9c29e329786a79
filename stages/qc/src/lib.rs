//! Quality control of a predicted heart mesh: the gate the deck obeys.
//!
//! - [`mesh_checks`]: element quality per component (Verdict metrics), wall and leaflet
//!   thickness against the template, landmarks and the annulus; gates on element validity,
//!   thickness change and the annulus diameter's anatomical plausibility.
//! - [`image`]: the CT sampled where the mesh is; gates on a contrast-filled lumen, an aortic
//!   wall on the lumen's edge and LV myocardium at myocardial HU.
//! - [`stage`]: the contract (params, version, `qc.json`, the report type the deck reads).
//!
//! A failed gate does not fail the stage: `qc.json` records it (`passed: false`, the reasons
//! in `failures`) and the `deck` stage refuses the mesh, so the figures stay for the report.
//!
//! # Frames
//! Meshes, landmarks and the annulus are in world RAS mm; the CT is sampled through its own
//! voxel→RAS affine.

mod gate;
pub mod image;
pub mod mesh_checks;
pub mod stage;

use std::path::PathBuf;

pub use mesh_checks::circumcircle;
pub use stage::{
    AnnulusSize, QC_JSON, QcParams, QcReport, QcVerdict, VERSION, qc, qc_stage, read_verdict,
};

/// Errors of the QC stage.
#[derive(Debug, thiserror::Error)]
pub enum QcError {
    #[error("failed to read `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("mesh has no usable landmarks: {0}")]
    Landmarks(String),
    #[error("mesh cannot be checked: {0}")]
    Mesh(String),
}

/// The failure classes of [`QcError::class`] (shared by every stage crate).
pub use tavr_mesh::ErrorClass;

impl QcError {
    pub fn class(&self) -> ErrorClass {
        match self {
            QcError::Read { .. } | QcError::Write { .. } => ErrorClass::External,
            QcError::Landmarks(_) | QcError::Mesh(_) => ErrorClass::Input,
        }
    }
}
