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

pub use error::CalcifyError;
pub use meshing::{
    CA_MESH_VERSION, CaComponentReport, CaMeshParams, CaMeshResult, CaMeshSummary, DroppedPiece,
    ca_mesh, ca_mesh_stage,
};
pub use segment::{
    CA_SEGMENT_VERSION, CaIsland, CaSegmentParams, CaSegmentSummary, ca_segment, ca_segment_stage,
    ca_segment_stage_with,
};
