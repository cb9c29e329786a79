//! The contract of this crate's two stages, `ca_segment` and `ca_mesh`: the stage functions,
//! their versions (part of each job's cache key with the params) and the files they read and
//! write. The pipeline's adapters (`pipeline/src/stages/ca_*.rs`) use these and nothing else.

use std::path::Path;

use tavr_volume::{ReadOptions, read_volume};

use crate::error::CalcifyError;
use crate::grid::Grid;
use crate::meshing::{CaMeshParams, CaMeshSummary, ca_mesh};
use crate::segment::{CaSegmentParams, CaSegmentSummary, ca_segment};
use tavr_tetgen_sys::WorkerCommand;

// The versions live beside the algorithms, which write them into their summaries (so that
// `meshing` and `segment` import nothing from this module).
pub use crate::meshing::CA_MESH_VERSION;
pub use crate::segment::CA_SEGMENT_VERSION;

/// `ca_segment` writes: the calcium mask (int16 0/1 on the CT's grid and affine).
pub const CA_MASK_NII: &str = "ca_mask.nii.gz";
/// `ca_segment` writes: its summary ([`CaSegmentSummary`]).
pub const CA_SEGMENT_JSON: &str = "ca_segment.json";
/// `ca_mesh` writes: the heart and calcium merged, sharing nodes (what `export`, `qc`'s picture
/// and `deck` read).
pub const HEART_CA_VTU: &str = "heart_ca.vtu";
/// `ca_mesh` writes: the calcium alone.
pub const CA_VTU: &str = "ca.vtu";
/// `ca_mesh` writes: its summary ([`CaMeshSummary`]).
pub const CA_MESH_JSON: &str = "ca_mesh.json";

/// The `ca_segment` stage: reads the CT and the predicted heart mesh, writes
/// `out_dir/`[`CA_MASK_NII`] (int16 0/1, the CT's grid and affine) and [`CA_SEGMENT_JSON`]
/// (both atomically).
pub fn ca_segment_stage(
    ct_path: &Path,
    heart_vtu: &Path,
    params: &CaSegmentParams,
    out_dir: &Path,
) -> Result<CaSegmentSummary, CalcifyError> {
    ca_segment_stage_with(ct_path, &ReadOptions::default(), heart_vtu, params, out_dir)
}

/// [`ca_segment_stage`] reading the CT with the given options (frame, DICOM series).
pub fn ca_segment_stage_with(
    ct_path: &Path,
    read: &ReadOptions,
    heart_vtu: &Path,
    params: &CaSegmentParams,
    out_dir: &Path,
) -> Result<CaSegmentSummary, CalcifyError> {
    let vol = read_volume(ct_path, read).map_err(|source| CalcifyError::ReadVolume {
        path: ct_path.into(),
        source,
    })?;
    let heart = tavr_mesh::vtu::read_vtu(heart_vtu).map_err(|source| CalcifyError::ReadMesh {
        path: heart_vtu.into(),
        source,
    })?;
    let grid = Grid::new(vol.dims, vol.affine).ok_or_else(|| CalcifyError::SingularAffine {
        path: ct_path.into(),
    })?;
    let (mask, summary) = ca_segment(&vol.data, &grid, &heart, params).map_err(|wanted| {
        CalcifyError::NoBandComponents {
            path: heart_vtu.into(),
            wanted,
        }
    })?;
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |e: tavr_volume::WriteError| CalcifyError::Write {
            path,
            source: Box::new(e),
        }
    };
    std::fs::create_dir_all(out_dir).map_err(|e| CalcifyError::Write {
        path: out_dir.into(),
        source: Box::new(e),
    })?;
    let mp = out_dir.join(CA_MASK_NII);
    tavr_volume::write_nifti_i16(&mp, vol.dims, &mask, &vol.affine).map_err(werr(&mp))?;
    let jp = out_dir.join(CA_SEGMENT_JSON);
    tavr_volume::write::write_json_atomic(&jp, &summary).map_err(werr(&jp))?;
    Ok(summary)
}

/// The `ca_mesh` stage: reads the heart mesh and `ca_mask_dir/`[`CA_MASK_NII`], writes
/// [`HEART_CA_VTU`] (merged), [`CA_VTU`] (calcium only) and [`CA_MESH_JSON`] in `out_dir`,
/// each atomically. A study without calcium gets an empty `CA` component and a note.
pub fn ca_mesh_stage(
    study: &str,
    heart_vtu: &Path,
    ca_mask_dir: &Path,
    params: &CaMeshParams,
    worker: &WorkerCommand,
    out_dir: &Path,
) -> Result<CaMeshSummary, CalcifyError> {
    let heart = tavr_mesh::vtu::read_vtu(heart_vtu).map_err(|source| CalcifyError::ReadMesh {
        path: heart_vtu.into(),
        source,
    })?;
    let mp = ca_mask_dir.join(CA_MASK_NII);
    let vol =
        read_volume(&mp, &ReadOptions::default()).map_err(|source| CalcifyError::ReadVolume {
            path: mp.clone(),
            source,
        })?;
    let grid = Grid::new(vol.dims, vol.affine)
        .ok_or_else(|| CalcifyError::SingularAffine { path: mp.clone() })?;
    let mask: Vec<i16> = vol.data.iter().map(|&v| i16::from(v > 0.5)).collect();
    let r = ca_mesh(study, &mask, &grid, &heart, params, worker)?;
    std::fs::create_dir_all(out_dir).map_err(|e| CalcifyError::Write {
        path: out_dir.into(),
        source: Box::new(e),
    })?;
    for (name, m) in [(HEART_CA_VTU, &r.merged), (CA_VTU, &r.ca)] {
        let p = out_dir.join(name);
        tavr_mesh::vtu::write_vtu(m, &p, &[]).map_err(|e| CalcifyError::Write {
            path: p.clone(),
            source: Box::new(e),
        })?;
    }
    let jp = out_dir.join(CA_MESH_JSON);
    tavr_volume::write::write_json_atomic(&jp, &r.summary).map_err(|e| CalcifyError::Write {
        path: jp.clone(),
        source: Box::new(e),
    })?;
    Ok(r.summary)
}
