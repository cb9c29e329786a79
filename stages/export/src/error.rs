//! The export stage's error type.

use std::path::PathBuf;

/// Errors of the export stage.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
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
}

impl ExportError {
    /// The failure class ([`tavr_mesh::ErrorClass`]), over every variant.
    pub fn class(&self) -> tavr_mesh::ErrorClass {
        match self {
            ExportError::Read { .. } | ExportError::Write { .. } => tavr_mesh::ErrorClass::External,
            ExportError::Landmarks(_) => tavr_mesh::ErrorClass::Input,
        }
    }
}
