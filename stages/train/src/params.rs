//! What decides a training run ([`TrainParams`]) and what it records per step and per
//! validation ([`StepRecord`], [`ValRecord`]); shared by [`crate::train`], [`crate::eval`] and
//! [`crate::plot`], and importing nothing from them.

use serde::{Deserialize, Serialize};
use tavr_infer::NetConfig;

use crate::augment::AugmentParams;
use crate::data::SamplingParams;
use crate::loss::{LossTerms, LossWeights};

/// Everything that decides a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainParams {
    /// Crop size `N` (64 or 128); spacing is `fov_mm / N`.
    pub input_size: usize,
    /// Crop field of view (160 mm: 128 × 1.25 mm as in the reference).
    pub fov_mm: f64,
    pub net: NetConfig,
    pub lr: f64,
    pub steps: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub validate_every: usize,
    /// Fraction of studies held out for validation (at least one when there are two or more).
    pub val_fraction: f64,
    pub scaling_steps: u32,
    pub sampling: SamplingParams,
    pub augment: AugmentParams,
    pub loss: LossWeights,
    /// Training crops are centred on the truth mesh's bounding-box centre and moved by up to
    /// this much per axis at every step (uniform, whole voxels); validation crops by up to half
    /// of it (a fixed offset per study). 0: every crop comes from the `crop` stage's automatic
    /// locator, as inference's first pass. Absent from older checkpoints, which used 0.
    #[serde(default)]
    pub centre_jitter_mm: f64,
    /// BLAKE3 of the blood-pool atlas (`locator.nii.gz` in `--out`, [`tavr_volume::locator`])
    /// that centres the locator crops; [`train`](crate::train::train) builds it from the training studies when the
    /// folder has none. It may change on resume (recorded in `changes`); `None` in older
    /// checkpoints, whose crops came from the blood-pool centroid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub locator: Option<String>,
    /// BLAKE3 of the weights the run started from when it fine-tunes a trained model
    /// (`--init-from`, [`train`](crate::train::train)); `None`: the net's own random initialisation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<String>,
    /// Per-study intensity normalisation of every crop ([`tavr_volume::intensity`]); written to
    /// the model's `input.json`, from which inference's crop stage takes it. Off in older
    /// checkpoints.
    #[serde(default, skip_serializing_if = "tavr_volume::Normalise::is_off")]
    pub normalise: tavr_volume::Normalise,
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            input_size: 64,
            fov_mm: 160.0,
            net: NetConfig::default(),
            // The reference implementation's rate and optimiser: Adam, lr 1e-4, batch 1.
            lr: 1e-4,
            steps: 1000,
            seed: 1234,
            checkpoint_every: 25,
            validate_every: 100,
            val_fraction: 0.2,
            scaling_steps: tavr_infer::field::SCALING_STEPS,
            sampling: SamplingParams::default(),
            augment: AugmentParams::default(),
            loss: LossWeights::default(),
            centre_jitter_mm: 0.0,
            locator: None,
            init: None,
            normalise: tavr_volume::Normalise::default(),
        }
    }
}

impl TrainParams {
    pub fn spacing_mm(&self) -> f64 {
        self.fov_mm / self.input_size as f64
    }

    /// [`TrainParams::centre_jitter_mm`] in whole voxels.
    pub fn jitter_vox(&self) -> usize {
        (self.centre_jitter_mm.max(0.0) / self.spacing_mm()).round() as usize
    }
}

/// One step's record.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: usize,
    pub study: usize,
    pub terms: LossTerms,
    pub seconds: f64,
}

/// One validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
    pub step: usize,
    /// Mean over validation studies of the mean symmetric Chamfer distance (mm).
    pub cd_mm: f64,
    pub per_study: Vec<f64>,
}
