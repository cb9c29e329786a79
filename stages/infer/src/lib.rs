//! Heart-mesh inference: the DeepCarve heart net (Pak et al., IEEE TMI 2024) in burn 0.22.1,
//! its B-spline / scaling-and-squaring displacement head, and the template warp.
//!
//! Every number follows the DeepCarve reference implementation
//! (github.com/danpak94/Deep-Cardiac-Volumetric-Mesh, commit f012a05: the net in
//! `dcvm/models/unet3d_mtm_only_displacements.py`, B-spline and scaling and squaring in
//! `dcvm/transforms/airlab_transforms.py`, the vertex warp in
//! `dcvm/transforms/verts_transforms.py`), so the reference's published checkpoints run unchanged
//! (after [`import_torch`]).
//!
//! # Stage API (what the orchestrator calls)
//! ```text
//! heart_stage(crop_dir, Option<CtSource>, &Bundle, &ModelFiles, &HeartParams, out_dir) -> Result<HeartSummary, InferError>
//!     writes out_dir/heart.vtu, then out_dir/heart.json
//! import_torch(checkpoint.pt, &NetConfig, out.bpk) -> Result<ImportReport, InferError>
//! ```
//! Put [`HEART_STAGE_VERSION`] and [`ModelFiles::digest`] in the stage's cache key;
//! [`HeartParams`] is a serde type with defaults and `deny_unknown_fields`.
//! [`InferError::is_invalid_input`] tells bad data from environment failures.
//!
//! # Modules
//! - [`net`]: the U-Net (burn `Module`), reference initialisation, parameter count.
//! - [`field`]: control points, B-spline velocity, scaling and squaring, vertex sampling on
//!   plain `Vec<f32>` (the inference path).
//! - [`field_tensor`]: the same on burn tensors, differentiable (for training).
//! - [`model`]: weights (`.bpk`, PyTorch `.pt`, seeded), [`HeartModel::predict`].
//! - [`stage`]: the `heart` stage and `heart.json`.
//! - [`refine`]: image-driven refinement after the net (the aortic wall onto the scan's
//!   contrast edge by a smooth field; `heart.refine`).
//! - [`thickness`]: the leaflets set back to the template's thickness after the warp
//!   (`heart.keep_leaflet_thickness`).
//! - [`train_ops`]: differentiable host ops for training on autodiff flex (3×3×3 conv,
//!   InstanceNorm + LReLU, LReLU) as a burn backend extension; [`net`] uses them there.
//!
//! # Backends
//! `flex` (default, CPU) and `wgpu` (cargo feature, off by default: it costs ≈ 22 min to
//! build). burn types appear only in [`net`], [`field_tensor`], [`train_ops`] and
//! [`HeartModel::net`]; the
//! stage API is plain Rust. On Mesa's lavapipe the wgpu path runs 64³ inputs; 128³ fails there
//! (lavapipe caps storage buffers at 128 MiB and a `2b × 128³` f32 activation is 256 MiB).
//! On real GPUs cubecl requests the adapter's own limits, i.e. its maximum buffer size.
//!
//! # Weights
//! Trained weights ship in `fea_templates/default-coarse/model` (its `MODEL.md` says how they
//! were trained). Tests build seeded random weights in the test ([`model::Weights::Seeded`]);
//! nothing in this crate pretends they are trained.

mod backend;
mod cpu_conv;
pub mod field;
pub mod field_tensor;
mod host_forward;
mod host_norm;
pub mod malloc;
pub mod model;
pub mod net;
pub mod refine;
pub mod stage;
pub mod thickness;
mod topology;
pub mod train_ops;

use std::path::PathBuf;

pub use backend::BackendKind;
pub use field::BsplineGrid;
pub use model::{HeartModel, ImportReport, ModelFiles, Prediction, Weights, import_torch};
pub use net::NetConfig;
pub use stage::{
    CtSource, HEART_JSON, HEART_RECORD_FORMAT, HEART_STAGE_VERSION, HEART_VTU, HeartParams,
    HeartSummary, PassRecord, check_crop_grid, expected_grid, heart_stage,
};

/// Errors of the heart stage and model IO.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InferError {
    /// Re-cropping the CT for a re-centring pass failed.
    #[error("could not read or re-crop the CT `{path}` (re-centring or refinement): {reason}")]
    Recrop { path: PathBuf, reason: String },
    /// Reading a file or writing an output failed.
    #[error("i/o error on `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The crop stage output could not be read.
    #[error("failed to read the crop")]
    Crop(#[source] tavr_volume::VolumeError),
    /// Weights or model config are unusable.
    #[error("model `{path}`: {reason}")]
    Model { path: PathBuf, reason: String },
    /// The crop, template and model do not fit together.
    #[error("{reason}")]
    Mismatch { reason: String },
    /// The input volume has an unsupported size.
    #[error("input of size {n}: {reason}")]
    InputSize { n: usize, reason: String },
    /// The backend was not compiled in.
    #[error("backend `{backend}` is not built (hint: rebuild with `--features {backend}`)")]
    BackendNotBuilt { backend: &'static str },
    /// The backend failed at run time.
    #[error("backend failure: {reason}")]
    Backend { reason: String },
    /// Writing or serialising an output failed.
    #[error("failed to write `{path}`: {reason}")]
    Mesh { path: PathBuf, reason: String },
}

impl InferError {
    /// The failure class ([`tavr_mesh::ErrorClass`]), over every variant. The study's data
    /// (its crop, a crop that does not fit the model) is `Input`; model files, backends and I/O
    /// are the environment's (`External`), as they fail every study alike.
    pub fn class(&self) -> tavr_mesh::ErrorClass {
        use tavr_mesh::ErrorClass as C;
        match self {
            InferError::Crop(e) => {
                if e.is_invalid_input() {
                    C::Input
                } else {
                    C::External
                }
            }
            InferError::Mismatch { .. } | InferError::InputSize { .. } => C::Input,
            InferError::Recrop { .. }
            | InferError::Io { .. }
            | InferError::Model { .. }
            | InferError::BackendNotBuilt { .. }
            | InferError::Backend { .. }
            | InferError::Mesh { .. } => C::External,
        }
    }

    /// Whether this study's data is at fault (as opposed to the environment or the model).
    pub fn is_invalid_input(&self) -> bool {
        self.class() == tavr_mesh::ErrorClass::Input
    }
}
