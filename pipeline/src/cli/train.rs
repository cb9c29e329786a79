//! `pipeline train`: train the heart net on a labelled cohort (issue 7; `tavr-train`).
//!
//! Labels are each study's `truth:`: a mesh with the template's connectivity (our phantoms'
//! truth meshes, or a user's meshes fitted to the template), or label maps — one multi-label
//! NIfTI or one mask per component, e.g. as drawn in 3D Slicer — whose surfaces come from
//! marching cubes in world mm (`tavr_train::labels`; COHORT.md, "Ground truth"). The model folder gets `config.json`,
//! `weights.bpk` (best validation CD), `train.json`, `log.csv`, `val.csv`, `MODEL.md` and
//! `checkpoint/` (and `snapshots/`, the weights of every checkpoint from `--keep-weights-from`
//! on); `--resume` continues a killed run exactly.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use tavr_train::data::LabelledStudy;
use tavr_train::train::{Event, TrainParams};

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::stages::registry;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Cohort file whose studies have `truth:` (a truth mesh, or label maps: COHORT.md).
    #[arg(long)]
    pub data: PathBuf,
    /// Template bundle the model deforms (e.g. fea_templates/default-coarse).
    #[arg(long)]
    pub bundle: PathBuf,
    /// Model folder to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Crop size: 64 (2.5 mm, the paper's half-resolution variant) or 128 (1.25 mm).
    #[arg(long, default_value_t = 64)]
    pub input_size: usize,
    /// U-Net base width (16 in the paper; with --init-from, that model's).
    #[arg(long)]
    pub base_filters: Option<usize>,
    /// Total optimiser steps (batch 1).
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    /// Adam learning rate (1e-4 in the reference); may be changed on `--resume` (recorded in
    /// train.json's `changes`).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Dropout3d rate (0.4 in the reference).
    #[arg(long, default_value_t = 0.4)]
    pub dropout: f64,
    #[arg(long, default_value_t = 1234)]
    pub seed: u64,
    /// Share of the cohort's studies held out for validation (split by `--seed`; kept on
    /// `--resume`). A large cohort needs fewer than the default 20 %.
    #[arg(long, default_value_t = 0.2)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 25)]
    pub checkpoint_every: usize,
    #[arg(long, default_value_t = 100)]
    pub validate_every: usize,
    /// Truth/prediction points per mm² of surface (paper: ≈ 15).
    #[arg(long, default_value_t = 15.0)]
    pub points_per_mm2: f64,
    /// Cap on points per component.
    #[arg(long, default_value_t = 20_000)]
    pub max_points: usize,
    /// Training crops sit on the truth's centre, moved by up to this much per axis each step;
    /// 0 (default): the `crop` stage's automatic locator, as at inference. A model trained with
    /// jitter is meant for the heart stage's `recentre_passes`.
    #[arg(long, default_value_t = 0.0)]
    pub centre_jitter_mm: f64,
    /// Scale every crop's HU so that the scan's blood pool lands on this HU before the window
    /// (per-study intensity normalisation, `tavr_volume::intensity`; 400 is its default target).
    /// Recorded in the model's input.json, so inference's crop does the same. Off by default.
    #[arg(long, value_name = "HU")]
    pub normalise_blood_hu: Option<f64>,
    /// Probability of the B-spline deformation augmentation per step (reference: 0.9).
    #[arg(long, default_value_t = 0.9)]
    pub augment_chance: f64,
    /// Loss weights λ: ARAP on LV tets, ARAP on thin tets, ASqrt on thin tets (paper: 5,1,10;
    /// the Chamfer term is in mm²). May be changed on `--resume` (a fine-tuning phase).
    #[arg(long, value_delimiter = ',', default_values_t = [5.0, 1.0, 10.0])]
    pub lambda: Vec<f64>,
    /// Continue the run in `--out` from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start a new run from this trained model folder (e.g. the shipped
    /// fea_templates/default-coarse/model) instead of random weights: fine-tuning on your own
    /// labelled studies. Its net and crop size must match; its blood-pool atlas is kept.
    #[arg(long, value_name = "MODEL_DIR")]
    pub init_from: Option<PathBuf>,
    /// From this step on, keep each checkpoint's weights as `snapshots/step-NNNNNNN.bpk` in
    /// `--out` (`checkpoint/` holds only the latest), for `pipeline average-weights`: the
    /// shipped model is a mean of late checkpoints.
    #[arg(long, value_name = "STEP")]
    pub keep_weights_from: Option<usize>,
    /// Stop after this many steps of this invocation (for tests; the run stays resumable).
    #[arg(long, hide = true)]
    pub stop_after: Option<usize>,
}

pub fn run(args: &TrainArgs) -> anyhow::Result<u8> {
    let lambda = check_args(args)?;
    let studies = labelled_studies(args)?;
    let bundle = tavr_template::bundle::Bundle::load(&args.bundle).map_err(|e| {
        ExpectedError::Invalid(format!("template bundle `{}`: {e}", args.bundle.display()))
    })?;
    let params = train_params(args, lambda)?;

    let bar = indicatif::ProgressBar::new(args.steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "train [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("preparing {} studies", studies.len()));
    let t0 = Instant::now();
    let mut last_val = String::new();
    // Without a terminal indicatif draws nothing: log a line every 10 steps instead.
    let plain = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let init = args
        .init_from
        .as_ref()
        .map(|dir| tavr_train::train::InitFrom { dir: dir.clone() });
    let mut keep_failed: Option<anyhow::Error> = None;
    let state = tavr_train::train::train(
        &studies,
        &bundle,
        &params,
        &args.out,
        args.resume,
        init.as_ref(),
        args.stop_after,
        &mut |ev| match ev {
            Event::Started { next_step, .. } => {
                bar.set_position(next_step as u64);
                bar.reset_eta();
            }
            Event::Step(r) => {
                bar.set_position(r.step as u64 + 1);
                let t = r.terms;
                bar.set_message(format!(
                "loss {:.3} chamfer {:.3} mm² arap {:.4}/{:.4} asqrt {:.4} ({:.1} s/step){last_val}",
                t.total, t.chamfer, t.arap_bulk, t.arap_thin, t.asqrt, r.seconds
            ));
                if plain && (r.step + 1) % 10 == 0 {
                    eprintln!(
                        "step {}/{}: loss {:.4} chamfer {:.4} mm² arap {:.5}/{:.5} asqrt {:.5} ({:.1} s/step)",
                        r.step + 1,
                        args.steps,
                        t.total,
                        t.chamfer,
                        t.arap_bulk,
                        t.arap_thin,
                        t.asqrt,
                        r.seconds
                    );
                }
            }
            Event::Validated(v) => {
                last_val = format!(" | val CD {:.3} mm @ {}", v.cd_mm, v.step);
                if plain {
                    eprintln!("step {}: validation CD {:.3} mm", v.step, v.cd_mm);
                } else {
                    bar.println(format!("step {}: validation CD {:.3} mm", v.step, v.cd_mm));
                }
            }
            Event::Checkpoint { step } => {
                if keep_failed.is_none() && args.keep_weights_from.is_some_and(|from| step >= from)
                {
                    keep_failed = keep_weights(&args.out, step).err();
                }
            }
        },
    );
    bar.finish_and_clear();
    let state = state.map_err(|e| match e {
        tavr_train::TrainError::Exists { .. } | tavr_train::TrainError::Data { .. } => {
            ExpectedError::Invalid(e.to_string()).into()
        }
        other => anyhow::Error::new(other),
    })?;
    if let Some(err) = keep_failed {
        return Err(err.context("--keep-weights-from: a checkpoint's weights were not kept (the run itself is resumable)"));
    }
    write_train_json(args, &bundle, &params, &state)?;
    println!(
        "trained {} of {} steps in {:.0} s this run ({:.0} s in all); best validation CD {}; model in {}",
        state.next_step,
        params.steps,
        t0.elapsed().as_secs_f64(),
        state.elapsed_s,
        state
            .best_cd_mm
            .map_or("n/a".into(), |c| format!("{c:.3} mm")),
        args.out.display()
    );
    Ok(PipelineExitCode::OK)
}

/// Checks `--input-size`, `--lambda` and `--val-fraction`; returns the three loss weights.
fn check_args(args: &TrainArgs) -> anyhow::Result<[f64; 3]> {
    if args.input_size != 64 && args.input_size != 128 {
        return Err(ExpectedError::Invalid(format!(
            "--input-size must be 64 or 128, not {}",
            args.input_size
        ))
        .into());
    }
    let [l0, l1, l2] = args.lambda[..] else {
        return Err(ExpectedError::Invalid(format!(
            "--lambda takes 3 comma-separated weights, not {:?}",
            args.lambda
        ))
        .into());
    };
    if [l0, l1, l2].iter().any(|l| !(l.is_finite() && *l >= 0.0)) {
        return Err(ExpectedError::Invalid(format!(
            "--lambda weights must be finite and ≥ 0, not {:?}",
            args.lambda
        ))
        .into());
    }
    if !(args.val_fraction > 0.0 && args.val_fraction < 1.0) {
        return Err(ExpectedError::Invalid(format!(
            "--val-fraction must lie in (0, 1), not {}",
            args.val_fraction
        ))
        .into());
    }
    Ok([l0, l1, l2])
}

/// The cohort's studies with their truth (every study needs one).
fn labelled_studies(args: &TrainArgs) -> anyhow::Result<Vec<LabelledStudy>> {
    let cohort = crate::cohort::load(&args.data, registry()).map_err(ExpectedError::Cohort)?;
    let mut studies = Vec::new();
    for s in &cohort.studies {
        let Some(truth) = &s.truth else {
            return Err(ExpectedError::Invalid(format!(
                "{}: study `{}` has no `truth:`; training needs one per study (a truth mesh or label maps, COHORT.md)",
                args.data.display(),
                s.info.id
            ))
            .into());
        };
        studies.push(LabelledStudy {
            id: s.info.id.clone(),
            ct: s.info.ct.clone(),
            truth: truth.clone(),
        });
    }
    Ok(studies)
}

/// The training parameters the arguments set (the net's base width from `--init-from`'s model
/// unless `--base-filters` gives it).
fn train_params(args: &TrainArgs, lambda: [f64; 3]) -> anyhow::Result<TrainParams> {
    let mut params = TrainParams {
        input_size: args.input_size,
        lr: args.lr,
        steps: args.steps,
        seed: args.seed,
        val_fraction: args.val_fraction,
        checkpoint_every: args.checkpoint_every.max(1),
        validate_every: args.validate_every.max(1),
        centre_jitter_mm: args.centre_jitter_mm,
        ..TrainParams::default()
    };
    if let Some(hu) = args.normalise_blood_hu {
        params.normalise = tavr_volume::Normalise {
            enabled: true,
            blood_hu: hu,
            ..tavr_volume::Normalise::default()
        };
        if let Some((field, value, reason)) = params.normalise.invalid() {
            return Err(ExpectedError::Invalid(format!(
                "--normalise-blood-hu {value}: {field} {reason}"
            ))
            .into());
        }
    }
    params.augment.chance = args.augment_chance;
    params.loss.lambda = lambda;
    let base = match (args.base_filters, &args.init_from) {
        (Some(b), _) => b,
        (None, Some(dir)) => model_net(dir)?.base,
        (None, None) => 16,
    };
    params.net = tavr_infer::NetConfig {
        dropout: args.dropout,
        ..tavr_infer::NetConfig::heart(base)
    };
    params.sampling.points_per_mm2 = args.points_per_mm2;
    params.sampling.max_points = args.max_points;
    Ok(params)
}

/// Writes `train.json` into the model folder: the command, data, bundle, parameters and what
/// the run did.
fn write_train_json(
    args: &TrainArgs,
    bundle: &tavr_template::bundle::Bundle,
    params: &TrainParams,
    state: &tavr_train::train::CheckpointState,
) -> anyhow::Result<()> {
    let record = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "data": args.data,
        "bundle": bundle.manifest.name,
        "bundle_digest": bundle.digest,
        "init_from": args.init_from,
        "params": state.params,
        "crop": { "size": params.input_size, "spacing_mm": params.spacing_mm() },
        "steps_done": state.next_step,
        "changes": state.changes,
        "train_studies": state.train_ids,
        "val_studies": state.val_ids,
        "best_val_cd_mm": state.best_cd_mm,
        "training_seconds": state.elapsed_s,
    });
    let p = args.out.join("train.json");
    let mut text = serde_json::to_vec_pretty(&record)?;
    text.push(b'\n');
    tavr_mesh::fsutil::atomic_write(&p, &text)
        .with_context(|| format!("failed to write `{}`", p.display()))?;
    Ok(())
}

/// Copies the weights of the checkpoint just written (step `step`) to `out/snapshots/`.
fn keep_weights(out: &std::path::Path, step: usize) -> anyhow::Result<()> {
    let dir = tavr_train::train::latest_checkpoint(out)?
        .context("no checkpoint after a checkpoint event")?;
    let src = dir.join("weights.bpk");
    let bytes =
        std::fs::read(&src).with_context(|| format!("failed to read `{}`", src.display()))?;
    let snaps = out.join("snapshots");
    std::fs::create_dir_all(&snaps)
        .with_context(|| format!("failed to create `{}`", snaps.display()))?;
    let dst = snaps.join(format!("step-{step:07}.bpk"));
    tavr_mesh::fsutil::atomic_write(&dst, &bytes)
        .with_context(|| format!("failed to write `{}`", dst.display()))
}

/// The net of the model folder `dir` (its `config.json`).
fn model_net(dir: &std::path::Path) -> anyhow::Result<tavr_infer::NetConfig> {
    let files = tavr_infer::model::ModelFiles::from_dir(dir)
        .map_err(|e| ExpectedError::Invalid(e.to_string()))?;
    Ok(files.config)
}

#[derive(Debug, Args)]
pub struct AverageArgs {
    /// Model folder (`config.json` and weights) whose net the weight files are of.
    #[arg(long, value_name = "MODEL_DIR")]
    pub model: PathBuf,
    /// Where to write the mean weights (`.bpk`; replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Weight files (`.bpk`) of that net, e.g. the `checkpoint/step-*/weights.bpk` of one run.
    #[arg(required = true, num_args = 2..)]
    pub weights: Vec<PathBuf>,
}

/// `pipeline average-weights`: the element-wise mean of the files (stochastic weight averaging).
pub fn average(args: &AverageArgs) -> anyhow::Result<u8> {
    let cfg = model_net(&args.model)?;
    let bytes = tavr_train::train::average_weights(&cfg, &args.weights).map_err(|e| {
        let cause = std::error::Error::source(&e)
            .map(|s| format!(": {s}"))
            .unwrap_or_default();
        ExpectedError::Invalid(format!("{e}{cause}"))
    })?;
    tavr_mesh::fsutil::atomic_write(&args.out, &bytes)
        .with_context(|| format!("failed to write `{}`", args.out.display()))?;
    println!(
        "averaged {} weight files into {} (BLAKE3 {})",
        args.weights.len(),
        args.out.display(),
        blake3::hash(&bytes).to_hex()
    );
    Ok(PipelineExitCode::OK)
}
