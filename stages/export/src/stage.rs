//! The contract of the `export` stage: its function, params, version, the files it writes,
//! and its error type.

use std::path::Path;

use image::RgbImage;
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_volume::Volume;

pub use crate::error::ExportError;
use crate::frame::ValveFrame;
pub use crate::slice::ExportParams;
use crate::slice::{SCALE_BAR_MM, encode_png, parts, render_plane};
use crate::snapshot;

/// What the export stage wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportSummary {
    pub record_format: u32,
    /// PNG file names, by view (the five slices, `calcium` when there is calcification, then
    /// `snapshot3d`).
    pub pictures: Vec<(String, String)>,
    /// The legend's swatches, left to right: component name and RGB colour.
    pub legend: Vec<(String, [u8; 3])>,
    /// Length of the scale bar on every picture (mm).
    pub scale_bar_mm: f64,
    /// Pixel size of `snapshot3d.png` (mm; the slices use `params.pixel_mm`).
    pub snapshot_pixel_mm: f64,
    /// Calcification elements drawn (0: no calcium, or none found).
    pub ca_elements: usize,
    /// Viewer mesh file.
    pub mesh: String,
    pub params: ExportParams,
}

/// Version of the export stage (part of its jobs' cache key with the params).
// 2: Ca contours, 0.1 mm pixels, thick contours, legend and scale bar, `snapshot3d.png`.
pub const EXPORT_VERSION: u32 = 2;
/// `export` writes: the mesh with component ids and quality per cell, for ParaView / Slicer.
pub const MESH_VTU: &str = "mesh.vtu";
/// `export` writes: its summary ([`ExportSummary`]).
pub const EXPORT_JSON: &str = "export.json";

/// The export stage: `out_dir/{annulus,commissural,axial,coronal,sagittal,snapshot3d}.png`
/// (and `calcium.png`, [`ValveFrame::calcium_view`], when there is calcification),
/// `mesh.vtu` (component ids and quality per cell) and `export.json`. `mesh` has the template's
/// node indices for `landmarks` (the heart mesh, or `ca_mesh`'s merged mesh with a `CA`
/// component, which may be empty).
pub fn export_stage(
    ct: &Volume,
    mesh: &Mesh,
    landmarks: &tavr_template::Landmarks,
    params: &ExportParams,
    out_dir: &Path,
) -> Result<ExportSummary, ExportError> {
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |err: Box<dyn std::error::Error + Send + Sync>| ExportError::Write { path, err }
    };
    std::fs::create_dir_all(out_dir).map_err(|e| werr(out_dir)(Box::new(e)))?;
    let frame = ValveFrame::from_landmarks(mesh, landmarks)?;
    let parts = parts(mesh);
    // The slices' rows are parallel already; the snapshot and the PNG encoding are serial each,
    // so the pictures go in parallel too.
    use rayon::prelude::*;
    let (mut images, shot) = rayon::join(
        || {
            frame
                .views()
                .into_iter()
                .chain(frame.calcium_view(mesh).map(|p| ("calcium", p)))
                .collect::<Vec<_>>()
                .into_par_iter()
                .map(|(name, plane)| (name, render_plane(ct, mesh, &parts, &plane, params)))
                .collect::<Vec<(&str, RgbImage)>>()
        },
        || snapshot::render(mesh, &parts, &frame.snapshot_view(), params.size_px()),
    );
    images.push(("snapshot3d", shot.image));
    let encoded: Vec<(&str, Result<Vec<u8>, image::ImageError>)> = images
        .par_iter()
        .map(|(name, img)| (*name, encode_png(img)))
        .collect();
    let mut pictures = Vec::new();
    for (name, buf) in encoded {
        let file = format!("{name}.png");
        let path = out_dir.join(&file);
        let buf = buf.map_err(|e| werr(&path)(Box::new(e)))?;
        tavr_mesh::fsutil::atomic_write(&path, &buf).map_err(|e| werr(&path)(Box::new(e)))?;
        pictures.push((name.to_string(), file));
    }
    let vtu = out_dir.join(MESH_VTU);
    tavr_mesh::vtu::write_vtu(mesh, &vtu, &[]).map_err(|e| werr(&vtu)(Box::new(e)))?;
    let ca_elements = mesh
        .component_index("CA")
        .map_or(0, |c| mesh.component_elements(c).count());
    let summary = ExportSummary {
        record_format: 2,
        pictures,
        legend: parts.iter().map(|p| (p.name.clone(), p.colour.0)).collect(),
        scale_bar_mm: SCALE_BAR_MM,
        snapshot_pixel_mm: shot.pixel_mm,
        ca_elements,
        mesh: MESH_VTU.into(),
        params: params.clone(),
    };
    let json = out_dir.join(EXPORT_JSON);
    let text = serde_json::to_vec_pretty(&summary).map_err(|e| werr(&json)(Box::new(e)))?;
    tavr_mesh::fsutil::atomic_write(&json, &text).map_err(|e| werr(&json)(Box::new(e)))?;
    Ok(summary)
}
