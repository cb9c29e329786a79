//! DeepCarve training and evaluation (issue 7; Pak et al., IEEE TMI 2024, §IV-C, and the losses
//! and augmentation of its reference implementation's training configuration).
//!
//! - [`data`]: labelled studies → crops (exactly as the crop stage makes them) and truth point
//!   clouds per component, from a truth mesh or from label maps ([`labels`], by marching cubes:
//!   [`isosurface`]).
//! - [`geometry`]: Chamfer surfaces, area-uniform sampling, the tets of the hex split.
//! - [`loss`]: Chamfer + ARAP + ASqrt with `λ = [5, 1, 10]`.
//! - [`augment`]: the reference's random B-spline deformation (σ 12, order 3, chance 0.9).
//! - [`train`]: Adam, batch 1, checkpoints, exact resume.
//! - [`eval`]: Table-I metrics and the two baselines.
//!
//! burn types appear here as in `tavr-infer` (training needs the autodiff device); nothing of
//! burn crosses into the pipeline crate.

pub mod augment;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod isosurface;
pub mod labels;
pub mod loss;
mod params;
pub mod plot;
pub mod train;

use std::path::PathBuf;

/// Errors of training and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("i/o error on `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("study `{study}`: `{path}`: {reason}")]
    Data {
        study: String,
        path: PathBuf,
        reason: String,
    },
    #[error("{0}")]
    Model(String),
    #[error(
        "`{path}` already holds a checkpoint (hint: pass --resume to continue it, or choose another --out)"
    )]
    Exists { path: PathBuf },
    #[error("the loss became non-finite at step {step} (study `{study}`); lower --lr")]
    Diverged { step: usize, study: String },
}
