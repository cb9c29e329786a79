//! `pipeline import-torch`: convert a reference DeepCarve checkpoint to a burnpack file.
//!
//! The checkpoint is the reference's `checkpoint_best.pt` (`{"model": state_dict, …}`); the
//! architecture comes from `--config` (the model folder's `config.json`, a
//! `tavr_infer::NetConfig`) or `--base`. All 26 weight tensors must map; nothing is left over.
//! The conversion is a one-off step, not a pipeline stage: its output is a model folder's
//! `weights.bpk` (the heart stage also accepts the checkpoint itself as `weights.pt`).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use tavr_infer::{NetConfig, import_torch};

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Args)]
pub struct ImportTorchArgs {
    /// Reference checkpoint (`.pt`, state dict under the key `model`).
    pub checkpoint: PathBuf,
    /// Output burnpack file (e.g. `fea_templates/<bundle>/model/weights.bpk`); written atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Architecture as JSON (`{"base": 16, "n_out": 3, …}`); defaults to the reference heart net.
    #[arg(long, conflicts_with = "base")]
    pub config: Option<PathBuf>,
    /// Base width (16 in the reference), when no `--config` is given.
    #[arg(long)]
    pub base: Option<usize>,
}

pub fn run(args: &ImportTorchArgs) -> anyhow::Result<u8> {
    let config = match (&args.config, args.base) {
        (Some(p), _) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("failed to read `{}`", p.display()))?;
            serde_json::from_str::<NetConfig>(&text).map_err(|e| {
                ExpectedError::Invalid(format!("bad net config `{}`: {e}", p.display()))
            })?
        }
        (None, Some(b)) => NetConfig::heart(b),
        (None, None) => NetConfig::default(),
    };
    let rep = import_torch(&args.checkpoint, &config, &args.out).map_err(|e| {
        ExpectedError::Invalid(format!(
            "failed to import `{}`: {e}",
            args.checkpoint.display()
        ))
    })?;
    println!(
        "imported {} tensors ({} parameters, base {}) into {} ({} bytes)",
        rep.tensors,
        rep.params,
        config.base,
        rep.out.display(),
        rep.bytes
    );
    Ok(PipelineExitCode::OK)
}
