//! `fea_check`: a CalculiX static lumen-pressurisation check of the same mesh (`summary.json`);
//! a mesh that does not solve fails the study here, before anyone spends cluster time on it.

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError};

/// The `fea_check` stage.
pub struct FeaCheck;

impl Stage for FeaCheck {
    type Params = tavr_deck::FeaCheckParams;
    const ID: &'static str = "fea_check";
    const VERSION: u32 = tavr_deck::FEA_CHECK_VERSION;
    const UPSTREAM: &'static [&'static str] = &["ca_mesh", "qc"];
    const READS: Reads = Reads {
        bundle: true,
        ..Reads::NONE
    };

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let mesh = super::deck::checked_mesh(ctx)?;
        let bundle = tavr_template::bundle::Bundle::load(ctx.require_bundle()?)
            .map_err(StageError::invalid_input)?;
        tavr_deck::fea_check_stage(&mesh, &bundle, ctx.params, out_dir)
            .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
