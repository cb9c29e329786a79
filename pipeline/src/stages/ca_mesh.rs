//! `ca_mesh`: calcification tets stitched onto the heart surface (shared node ids), meshed by
//! TetGen in a crash-isolated `pipeline tetgen-worker` child (`heart_ca.vtu`, `ca.vtu`,
//! `ca_mesh.json`).

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError};

/// The `ca_mesh` stage.
pub struct CaMesh;

impl Stage for CaMesh {
    type Params = tavr_calcify::CaMeshParams;
    const ID: &'static str = "ca_mesh";
    const VERSION: u32 = tavr_calcify::CA_MESH_VERSION;
    const UPSTREAM: &'static [&'static str] = &["heart", "ca_segment"];
    const READS: Reads = Reads::NONE;

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let heart = ctx.upstream("heart")?.join(tavr_infer::HEART_VTU);
        // TetGen's scratch inside the job's temp output dir: a killed run's leftovers are swept
        // with it (store::clean_tmp), never left in $TMPDIR.
        let worker = tavr_tetgen_sys::WorkerCommand::current_exe_subcommand("tetgen-worker")
            .map_err(StageError::external)?
            .scratch_in(out_dir);
        tavr_calcify::ca_mesh_stage(
            &ctx.study.id,
            &heart,
            ctx.upstream("ca_segment")?,
            ctx.params,
            &worker,
            out_dir,
        )
        .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
