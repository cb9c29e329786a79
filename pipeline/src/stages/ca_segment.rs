//! `ca_segment`: calcium by HU threshold in a band around the predicted aortic root and leaflets,
//! small islands removed (`ca_mask.nii.gz`, `ca_segment.json`).

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError, StudyInfo};

/// The `ca_segment` stage.
pub struct CaSegment;

impl Stage for CaSegment {
    type Params = tavr_calcify::CaSegmentParams;
    const ID: &'static str = "ca_segment";
    const VERSION: u32 = tavr_calcify::CA_SEGMENT_VERSION;
    const UPSTREAM: &'static [&'static str] = &["heart"];
    const READS: Reads = Reads {
        ct: true,
        ..Reads::NONE
    };

    fn apply_study(params: &mut Self::Params, study: &StudyInfo) {
        if let Some(t) = study.ca_hu_threshold {
            params.hu_lower = t as f32;
            params.blood_k_sigma = None;
            params.island_level = None;
        }
    }

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let heart = ctx.upstream("heart")?.join(tavr_infer::HEART_VTU);
        let ct = &ctx.study.ct;
        tavr_calcify::ca_segment_stage_with(
            ct,
            &ctx.study.read_options(),
            &heart,
            ctx.params,
            out_dir,
        )
        .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
