//! Training and evaluation samples: the crop the heart stage would see, plus the truth surfaces
//! as point clouds in crop millimetres (see [`crate::geometry`] for frames).
//!
//! The crop is made exactly as the `crop` stage makes it at inference (same locator, same
//! window, same resampling), so training sees the inputs the product will feed the net.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_volume::{CropGeometry, CropParams, ReadOptions};

use crate::geometry::{chamfer_surface, point_count, rng_for, sample_points, sample_surface, surface_area};
use crate::TrainError;

/// One labelled study: its CT and its truth mesh (template connectivity; `pipeline phantom`
/// writes `truth/mesh.vtu`). A user's own labels in another form are converted by the CLI.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LabelledStudy {
    pub id: String,
    pub ct: PathBuf,
    pub truth: PathBuf,
}

/// How truth point clouds are drawn (paper §IV-C: ≈ 15 points/mm², same count for truth and
/// prediction).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingParams {
    pub points_per_mm2: f64,
    pub min_points: usize,
    /// Cap per component (the paper's 150 K LV points cost more than they teach at 64³).
    pub max_points: usize,
}

impl Default for SamplingParams {
    fn default() -> Self {
        SamplingParams { points_per_mm2: 15.0, min_points: 500, max_points: 20_000 }
    }
}

/// A prepared sample.
#[derive(Clone, Debug)]
pub struct Sample {
    pub id: String,
    pub geometry: CropGeometry,
    /// Windowed crop, C order (axis 0, 1, 2) = (R, A, S), `n³` values.
    pub input: Vec<f32>,
    /// Truth points per component, crop mm.
    pub truth: Vec<Vec<[f32; 3]>>,
    /// Truth mesh nodes in crop mm (for metrics that use correspondence: landmarks, thickness).
    pub truth_nodes: Vec<[f64; 3]>,
}

/// Per-component point counts from the template's Chamfer surfaces.
pub fn component_counts(template: &Mesh, p: &SamplingParams) -> Vec<usize> {
    (0..template.components.len())
        .map(|c| {
            let tris = chamfer_surface(template, c as u16);
            point_count(surface_area(&template.nodes, &tris), p.points_per_mm2, p.min_points, p.max_points)
        })
        .collect()
}

/// Reads, crops and samples one study. `seed` fixes the truth samples.
pub fn prepare(
    study: &LabelledStudy,
    template: &Mesh,
    crop: &CropParams,
    counts: &[usize],
    seed: u64,
) -> Result<Sample, TrainError> {
    let bad = |what: &str, path: &Path, e: String| TrainError::Data {
        study: study.id.clone(),
        path: path.to_path_buf(),
        reason: format!("{what}: {e}"),
    };
    let vol = tavr_volume::read_volume(&study.ct, &ReadOptions::default())
        .map_err(|e| bad("reading the CT", &study.ct, e.to_string()))?;
    let c = tavr_volume::crop(&vol, crop).map_err(|e| bad("cropping the CT", &study.ct, e.to_string()))?;
    drop(vol);
    let truth = tavr_mesh::vtu::read_vtu_with(&study.truth, Some(&template.components))
        .map_err(|e| bad("reading the truth mesh", &study.truth, e.to_string()))?
        .mesh;
    if truth.nodes.len() != template.nodes.len() || truth.elements.len() != template.elements.len() {
        return Err(bad(
            "truth mesh",
            &study.truth,
            format!(
                "has {} nodes / {} elements, the template {} / {} (labels must have the template's connectivity)",
                truth.nodes.len(),
                truth.elements.len(),
                template.nodes.len(),
                template.elements.len()
            ),
        ));
    }
    let corner = c.geometry.corner();
    let mut truth = truth;
    truth.map_nodes(|x| [0, 1, 2].map(|a| x[a] - corner[a]));
    let pts = truth_points(&truth, counts, seed);
    let input = c.to_c_order();
    Ok(Sample { id: study.id.clone(), geometry: c.geometry, input, truth: pts, truth_nodes: truth.nodes })
}

/// Truth point clouds of a truth mesh (any frame) with the given per-component counts, on the
/// surfaces the Chamfer term compares; the same seed gives the same points.
pub fn truth_points(truth: &Mesh, counts: &[usize], seed: u64) -> Vec<Vec<[f32; 3]>> {
    let mut rng = rng_for(seed, 0x7275_7468); // "ruth"
    (0..truth.components.len())
        .map(|c| {
            let tris = chamfer_surface(truth, c as u16);
            let s = sample_surface(&truth.nodes, &tris, counts[c], &mut rng);
            sample_points(&truth.nodes, &tris, &s)
        })
        .collect()
}

/// Prepares studies in parallel (each one reads and crops a CT); the first failure names its
/// study and file. `progress` is called once per finished study.
pub fn prepare_all(
    studies: &[LabelledStudy],
    template: &Mesh,
    crop: &CropParams,
    sampling: &SamplingParams,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Sample>, TrainError> {
    let counts = component_counts(template, sampling);
    studies
        .par_iter()
        .enumerate()
        .map(|(i, s)| {
            let r = prepare(s, template, crop, &counts, seed.wrapping_add(i as u64));
            progress();
            r
        })
        .collect()
}
