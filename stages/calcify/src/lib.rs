//! Calcification stages (issue 8): `ca_segment` (HU window in a band around the predicted
//! aortic root and leaflets, islands removed) and `ca_mesh` (voxel-space subtraction of the
//! heart, marching tetrahedra, ray-cast extension onto the heart surface, closing, isotropic
//! remeshing, node stitching, TetGen in a crash-isolated worker). See
//! Pak et al., IEEE TMI 2024, §IV-D (the calcification meshing recipe this follows) and
//! [`meshing`] for how shared nodes are represented.
//!
//! # Frames
//! World RAS millimetres throughout; grids map indices to RAS through their affine.

pub mod bvh;
mod error;
mod geom;
pub mod grid;
pub mod locate;
pub mod march;
pub mod meshing;
pub mod metrics;
pub mod remesh;
pub mod segment;
pub mod sliver;
pub mod stage;

pub use error::CalcifyError;
pub use meshing::{
    CaComponentReport, CaMeshParams, CaMeshResult, CaMeshSummary, DroppedPiece, ca_mesh,
};
pub use segment::{CaIsland, CaSegmentParams, CaSegmentSummary, ca_segment};
pub use stage::{
    CA_MASK_NII, CA_MESH_JSON, CA_MESH_VERSION, CA_SEGMENT_JSON, CA_SEGMENT_VERSION, CA_VTU,
    HEART_CA_VTU, ca_mesh_stage, ca_segment_stage, ca_segment_stage_with,
};
