//! `heart`: the DeepCarve net deforms the template bundle's mesh onto the crop
//! (`heart.vtu` in world RAS mm with the template's connectivity, `heart.json`).

use std::path::Path;

use super::{JobContext, Reads, ResourceClass, Stage, StageError};

/// The `heart` stage.
pub struct Heart;

/// The cohort's `model:` is a model folder (`config.json` + `weights.bpk` or `weights.pt`) or a
/// single weights file with the default network config.
pub(crate) fn model_files(path: &Path) -> Result<tavr_infer::ModelFiles, StageError> {
    if path.is_dir() {
        return tavr_infer::ModelFiles::from_dir(path).map_err(StageError::invalid_input);
    }
    let weights = match path.extension().and_then(|e| e.to_str()) {
        Some("bpk") => tavr_infer::Weights::Burnpack {
            path: path.to_path_buf(),
        },
        Some("pt") => tavr_infer::Weights::Torch {
            path: path.to_path_buf(),
        },
        _ => {
            return Err(StageError::new(
                super::StageErrorKind::InvalidInput,
                format!(
                    "model `{}` is neither a model folder nor a .bpk/.pt file",
                    path.display()
                ),
            ));
        }
    };
    Ok(tavr_infer::ModelFiles {
        config: tavr_infer::NetConfig::default(),
        weights,
    })
}

impl Stage for Heart {
    type Params = tavr_infer::HeartParams;
    const ID: &'static str = "heart";
    const VERSION: u32 = tavr_infer::HEART_STAGE_VERSION;
    const UPSTREAM: &'static [&'static str] = &["crop"];
    // The CT too: the re-centring passes re-crop it (tavr_infer::HeartParams::recentre_passes).
    const READS: Reads = Reads {
        ct: true,
        bundle: true,
        weights: true,
        ..Reads::NONE
    };
    const RESOURCES: ResourceClass = ResourceClass::Gpu;

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let bundle_dir = ctx.require_bundle()?;
        let bundle =
            tavr_template::bundle::Bundle::load(bundle_dir).map_err(StageError::invalid_input)?;
        let model = model_files(ctx.require_weights()?)?;
        let ct = tavr_infer::CtSource {
            path: &ctx.study.ct,
            frame: ctx.study.frame,
            series: ctx.study.series.as_deref(),
            phase: ctx.study.phase,
        };
        let summary = tavr_infer::heart_stage(
            ctx.upstream("crop")?,
            Some(ct),
            &bundle,
            &model,
            ctx.params,
            out_dir,
        )
        .map_err(|e| StageError::classified(e.class(), e))?;
        match &summary.ct_blake3 {
            Some(d) => ctx.check_source(d),
            None => Ok(()),
        }
    }
}
