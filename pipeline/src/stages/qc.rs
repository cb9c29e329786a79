//! `qc`: element quality per component, thickness against the template, landmarks, annulus,
//! and the gates — mesh validity, anatomical plausibility and consistency with the CT
//! (`qc.json`; a failed gate is recorded there and stops the deck).

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError};

/// The `qc` stage.
pub struct Qc;

impl Stage for Qc {
    type Params = tavr_qc::QcParams;
    const ID: &'static str = "qc";
    const VERSION: u32 = tavr_qc::VERSION;
    const UPSTREAM: &'static [&'static str] = &["heart"];
    // The CT for the image-consistency gates; the bundle for the template and landmarks.
    const READS: Reads = Reads {
        ct: true,
        bundle: true,
        ..Reads::NONE
    };

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let bundle = tavr_template::bundle::Bundle::load(ctx.require_bundle()?)
            .map_err(StageError::invalid_input)?;
        let heart = ctx.upstream("heart")?.join(tavr_infer::HEART_VTU);
        let mesh = tavr_mesh::vtu::read_vtu(&heart).map_err(StageError::invalid_input)?;
        let ct = &ctx.study.ct;
        let vol = if ctx.params.image_gates {
            let v = tavr_volume::read_volume(ct, &ctx.study.read_options())
                .map_err(|e| super::volume_error(e.into(), "read", ct))?;
            Some(v)
        } else {
            None
        };
        tavr_qc::qc_stage(
            &mesh,
            &bundle.mesh,
            &bundle.landmark_indices,
            vol.as_ref(),
            ctx.params,
            out_dir,
        )
        .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
