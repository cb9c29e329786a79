//! `export`: pictures of the predicted mesh over the CT (PNG views through the valve with
//! per-component contours, calcification included, and a 3D snapshot) and a viewer `.vtu` with
//! component ids and quality per cell.
//!
//! It reads `ca_mesh`'s `heart_ca.vtu`: the heart mesh unchanged (same node indices, so the
//! bundle's landmark indices still apply) plus a `CA` component, empty when no calcium was
//! found. So export runs after `ca_mesh`, and a study whose `ca_mesh` failed has no pictures
//! (the report shows that failure instead).

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError};

/// The `export` stage.
pub struct Export;

impl Stage for Export {
    type Params = tavr_export::ExportParams;
    const ID: &'static str = "export";
    const VERSION: u32 = tavr_export::EXPORT_VERSION;
    const UPSTREAM: &'static [&'static str] = &["ca_mesh"];
    // The CT for the pictures; the bundle for the landmark node ids.
    const READS: Reads = Reads {
        ct: true,
        bundle: true,
        ..Reads::NONE
    };

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let ct = &ctx.study.ct;
        let vol = tavr_volume::read_volume(ct, &ctx.study.read_options())
            .map_err(|e| super::volume_error(e.into(), "read", ct))?;
        let bundle = tavr_template::bundle::Bundle::load(ctx.require_bundle()?)
            .map_err(StageError::invalid_input)?;
        // `tavr_calcify::ca_mesh_stage`'s merged mesh.
        let merged = ctx.upstream("ca_mesh")?.join(tavr_calcify::HEART_CA_VTU);
        let mesh = tavr_mesh::vtu::read_vtu(&merged).map_err(StageError::invalid_input)?;
        tavr_export::export_stage(&vol, &mesh, &bundle.landmark_indices, ctx.params, out_dir)
            .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
