//! Training and evaluation samples: the crop the heart stage would see, plus the truth surfaces
//! as point clouds in crop millimetres (see [`crate::geometry`] for frames).
//!
//! The crop is made as the `crop` stage makes it at inference (same window, same resampling).
//! Its centre is either the stage's automatic locator ([`CropCentre::Locator`]) or the truth
//! mesh's bounding-box centre (the template frame's origin) moved by a known offset
//! ([`CropCentre::Truth`]): training on crops jittered around the truth teaches the net to undo
//! an offset without learning the locator's bias, which is what the heart stage's re-centring
//! passes need (the loop the reference implementation's 3D Slicer module offers by hand: place
//! roughly → run → re-centre on the prediction → run again).

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_volume::{CropGeometry, CropParams, ReadOptions};

use crate::TrainError;
use crate::geometry::{
    TruthSurface, point_count, rng_for, sample_points, sample_surface, surface_area, surface_of,
};
use crate::labels::{ComponentSurfaces, Truth};
// Defined below this module so that labels need not import it.
pub use crate::geometry::bbox_centre;

/// One labelled study: its CT and its truth, a mesh with the template's connectivity
/// (`pipeline phantom` writes `truth/mesh.vtu`) or label maps ([`crate::labels`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LabelledStudy {
    pub id: String,
    pub ct: PathBuf,
    pub truth: Truth,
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
        SamplingParams {
            points_per_mm2: 15.0,
            min_points: 500,
            max_points: 20_000,
        }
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
    /// Which surfaces `truth` lies on (a truth mesh's Chamfer surfaces, or a label map's whole
    /// component boundaries).
    pub surface: TruthSurface,
    /// Truth mesh nodes in crop mm (for metrics that use correspondence: landmarks,
    /// thickness); empty for label-map truth, which has no node correspondence.
    pub truth_nodes: Vec<[f64; 3]>,
    /// Extra voxels on every side: `input` is `(n + 2·margin)³` and each training step takes an
    /// `n³` window at a random offset ([`Sample::window`]). 0 for validation and evaluation.
    pub margin: usize,
}

impl Sample {
    /// The `n³` window whose first voxel is `start` (each in `0..=2·margin`) and the truth
    /// points in that window's frame.
    pub fn window(&self, n: usize, start: [usize; 3]) -> (Vec<f32>, Vec<Vec<[f32; 3]>>) {
        let m = n + 2 * self.margin;
        debug_assert_eq!(self.input.len(), m * m * m);
        let mut out = Vec::with_capacity(n * n * n);
        for i in 0..n {
            for j in 0..n {
                let row = ((start[0] + i) * m + start[1] + j) * m + start[2];
                out.extend_from_slice(&self.input[row..row + n]);
            }
        }
        let s = self.geometry.spacing_mm as f32;
        let off = start.map(|v| v as f32 * s);
        let truth = self
            .truth
            .iter()
            .map(|c| c.iter().map(|p| [0, 1, 2].map(|a| p[a] - off[a])).collect())
            .collect();
        (out, truth)
    }
}

/// Where a training crop is centred.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CropCentre {
    /// The `crop` stage's automatic locator (what inference's first pass sees).
    Locator,
    /// The truth's bounding-box centre (a truth mesh's nodes, or a label map's surfaces) plus
    /// `offset_vox` voxels, with `margin` extra
    /// voxels on every side (see [`Sample::margin`]).
    Truth { margin: usize, offset_vox: [i64; 3] },
}

/// Per-component point counts from the template's Chamfer surfaces.
pub fn component_counts(template: &Mesh, p: &SamplingParams) -> Vec<usize> {
    component_counts_on(template, p, TruthSurface::Chamfer)
}

/// Per-component point counts from the template's surfaces of kind `surface`.
pub fn component_counts_on(
    template: &Mesh,
    p: &SamplingParams,
    surface: TruthSurface,
) -> Vec<usize> {
    (0..template.components.len())
        .map(|c| {
            let tris = surface_of(template, c as u16, surface);
            point_count(
                surface_area(&template.nodes, &tris),
                p.points_per_mm2,
                p.min_points,
                p.max_points,
            )
        })
        .collect()
}

/// Truth point counts per component for both kinds of truth ([`component_counts_on`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PointCounts {
    pub chamfer: Vec<usize>,
    pub boundary: Vec<usize>,
}

impl PointCounts {
    pub fn new(template: &Mesh, p: &SamplingParams) -> PointCounts {
        PointCounts {
            chamfer: component_counts_on(template, p, TruthSurface::Chamfer),
            boundary: component_counts_on(template, p, TruthSurface::Boundary),
        }
    }
}

/// A study's truth as read: a mesh (template connectivity) or label-map surfaces (world mm).
pub enum ReadTruth {
    Mesh(Mesh),
    Labels(ComponentSurfaces),
}

impl ReadTruth {
    /// Which surfaces its points lie on.
    pub fn surface(&self) -> TruthSurface {
        match self {
            ReadTruth::Mesh(_) => TruthSurface::Chamfer,
            ReadTruth::Labels(_) => TruthSurface::Boundary,
        }
    }

    /// The bounding-box centre (where the training labels put the template frame's origin).
    pub fn centre(&self) -> [f64; 3] {
        match self {
            ReadTruth::Mesh(m) => bbox_centre(&m.nodes),
            ReadTruth::Labels(s) => crate::labels::surfaces_centre(s),
        }
    }

    /// Moves the truth by `-corner` (world mm → crop mm).
    fn shift(&mut self, corner: [f64; 3]) {
        let f = |x: [f64; 3]| [0, 1, 2].map(|a| x[a] - corner[a]);
        match self {
            ReadTruth::Mesh(m) => m.map_nodes(f),
            ReadTruth::Labels(s) => s
                .iter_mut()
                .for_each(|t| t.vertices.iter_mut().for_each(|v| *v = f(*v))),
        }
    }

    /// Point clouds per component (area-uniform, the same seed gives the same points).
    pub fn points(&self, counts: &PointCounts, seed: u64) -> Vec<Vec<[f32; 3]>> {
        match self {
            ReadTruth::Mesh(m) => truth_points(m, &counts.chamfer, seed),
            ReadTruth::Labels(s) => {
                let mut rng = rng_for(seed, 0x7275_7468); // "ruth"
                s.iter()
                    .zip(&counts.boundary)
                    .map(|(t, &n)| {
                        let smp = sample_surface(&t.vertices, &t.triangles, n, &mut rng);
                        sample_points(&t.vertices, &t.triangles, &smp)
                    })
                    .collect()
            }
        }
    }
}

/// Reads a study's truth: the mesh (checked against the template's connectivity) or the label
/// maps' surfaces. Errors name the study and the file.
pub fn read_truth(study: &LabelledStudy, template: &Mesh) -> Result<ReadTruth, TrainError> {
    let bad = |what: &str, path: &Path, e: String| TrainError::Data {
        study: study.id.clone(),
        path: path.to_path_buf(),
        reason: format!("{what}: {e}"),
    };
    let Truth::Mesh(path) = &study.truth else {
        return crate::labels::label_surfaces(&study.truth, template)
            .map(ReadTruth::Labels)
            .map_err(|e| bad("truth", &e.path, e.reason));
    };
    let truth = tavr_mesh::vtu::read_vtu_with(path, Some(&template.components))
        .map_err(|e| bad("reading the truth mesh", path, e.to_string()))?
        .mesh;
    if truth.nodes.len() != template.nodes.len() || truth.elements.len() != template.elements.len()
    {
        return Err(bad(
            "truth mesh",
            path,
            format!(
                "has {} nodes / {} elements, the template {} / {} (a truth mesh must have the template's connectivity; label maps need not: see `truth: {{labels: …}}` in COHORT.md)",
                truth.nodes.len(),
                truth.elements.len(),
                template.nodes.len(),
                template.elements.len()
            ),
        ));
    }
    Ok(ReadTruth::Mesh(truth))
}

/// Reads, crops and samples one study. `seed` fixes the truth samples.
pub fn prepare(
    study: &LabelledStudy,
    template: &Mesh,
    crop: &CropParams,
    counts: &PointCounts,
    seed: u64,
    centre: CropCentre,
) -> Result<Sample, TrainError> {
    let bad = |what: &str, path: &Path, e: String| TrainError::Data {
        study: study.id.clone(),
        path: path.to_path_buf(),
        reason: format!("{what}: {e}"),
    };
    let mut truth = read_truth(study, template)?;
    let (crop, margin) = match centre {
        CropCentre::Locator => (crop.clone(), 0),
        CropCentre::Truth { margin, offset_vox } => {
            let c = truth.centre();
            let centre = [0, 1, 2].map(|a| c[a] + offset_vox[a] as f64 * crop.spacing_mm);
            (
                CropParams {
                    size: crop.size + 2 * margin,
                    centre: Some(centre),
                    ..crop.clone()
                },
                margin,
            )
        }
    };
    let vol = tavr_volume::read_volume(&study.ct, &ReadOptions::default())
        .map_err(|e| bad("reading the CT", &study.ct, e.to_string()))?;
    let c = tavr_volume::crop(&vol, &crop)
        .map_err(|e| bad("cropping the CT", &study.ct, e.to_string()))?;
    drop(vol);
    truth.shift(c.geometry.corner());
    let pts = truth.points(counts, seed);
    let surface = truth.surface();
    let input = c.to_c_order();
    Ok(Sample {
        id: study.id.clone(),
        geometry: c.geometry,
        input,
        truth: pts,
        surface,
        truth_nodes: match truth {
            ReadTruth::Mesh(m) => m.nodes,
            ReadTruth::Labels(_) => Vec::new(),
        },
        margin,
    })
}

/// Truth point clouds of a truth mesh (any frame) with the given per-component counts, on the
/// surfaces the Chamfer term compares; the same seed gives the same points.
pub fn truth_points(truth: &Mesh, counts: &[usize], seed: u64) -> Vec<Vec<[f32; 3]>> {
    let mut rng = rng_for(seed, 0x7275_7468); // "ruth"
    (0..truth.components.len())
        .map(|c| {
            let tris = crate::geometry::chamfer_surface(truth, c as u16);
            let s = sample_surface(&truth.nodes, &tris, counts[c], &mut rng);
            sample_points(&truth.nodes, &tris, &s)
        })
        .collect()
}

/// Prepares studies in parallel (each one reads and crops a CT); the first failure names its
/// study and file. `centre(i)` places study `i`'s crop; `progress` is called once per finished
/// study.
pub fn prepare_all(
    studies: &[LabelledStudy],
    template: &Mesh,
    crop: &CropParams,
    sampling: &SamplingParams,
    seed: u64,
    centre: &(dyn Fn(usize) -> CropCentre + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Sample>, TrainError> {
    let counts = PointCounts::new(template, sampling);
    studies
        .par_iter()
        .enumerate()
        .map(|(i, s)| {
            let r = prepare(
                s,
                template,
                crop,
                &counts,
                seed.wrapping_add(i as u64),
                centre(i),
            );
            progress();
            r
        })
        .collect()
}

/// Spacing (mm) and side (voxels, odd) of the blood-pool atlas `pipeline train` builds: the
/// locator's 4 mm grid ([`tavr_volume::AutoCentreParams`]) over 164 mm, the model field of
/// view (160 mm) plus one voxel.
pub const ATLAS_SPACING_MM: f64 = 4.0;
pub const ATLAS_SIDE: usize = 41;

/// The blood-pool atlas of `studies` around their truth centres (the centre the training
/// labels put the template at: the truth mesh's bounding-box centre), for
/// [`tavr_volume::locator`]. Reads the studies two at a time.
pub fn build_atlas(
    studies: &[LabelledStudy],
    template: &Mesh,
    p: &tavr_volume::AutoCentreParams,
) -> Result<tavr_volume::locator::BloodAtlas, TrainError> {
    use rayon::prelude::*;
    let one = |study: &LabelledStudy| -> Result<tavr_volume::locator::AtlasBuilder, TrainError> {
        let bad = |what: &str, path: &Path, e: String| TrainError::Data {
            study: study.id.clone(),
            path: path.to_path_buf(),
            reason: format!("{what}: {e}"),
        };
        let centre = read_truth(study, template)?.centre();
        let vol = tavr_volume::read_volume(&study.ct, &ReadOptions::default())
            .map_err(|e| bad("reading the CT", &study.ct, e.to_string()))?;
        let mut b = tavr_volume::locator::AtlasBuilder::new(ATLAS_SPACING_MM, ATLAS_SIDE);
        b.add(&vol, centre, p)
            .map_err(|e| bad("atlas", &study.ct, e.to_string()))?;
        Ok(b)
    };
    let parts: Vec<_> = studies
        .par_iter()
        .with_max_len(1)
        .map(one)
        .collect::<Result<_, _>>()?;
    let mut all = tavr_volume::locator::AtlasBuilder::new(ATLAS_SPACING_MM, ATLAS_SIDE);
    for b in &parts {
        all.merge(b);
    }
    all.finish()
        .ok_or_else(|| TrainError::Model("no studies for the locator atlas".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_is_the_sub_block_and_moves_the_truth_with_it() {
        let (n, margin) = (3, 2);
        let m = n + 2 * margin;
        let value = |i: usize, j: usize, k: usize| (100 * i + 10 * j + k) as f32;
        let mut input = Vec::new();
        for i in 0..m {
            for j in 0..m {
                for k in 0..m {
                    input.push(value(i, j, k));
                }
            }
        }
        let s = Sample {
            id: "s".into(),
            geometry: CropGeometry {
                size: m,
                spacing_mm: 2.5,
                centre: [0.0; 3],
            },
            input,
            truth: vec![vec![[10.0, 5.0, 2.5]]],
            surface: TruthSurface::Chamfer,
            truth_nodes: Vec::new(),
            margin,
        };
        let start = [1, 4, 0];
        let (w, t) = s.window(n, start);
        assert_eq!(w.len(), n * n * n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    assert_eq!(
                        w[(i * n + j) * n + k],
                        value(i + start[0], j + start[1], k + start[2])
                    );
                }
            }
        }
        assert_eq!(t, vec![vec![[7.5, -5.0, 2.5]]]);
    }
}
