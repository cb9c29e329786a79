//! Truth surfaces from label maps: a user's own segmentations (e.g. drawn in 3D Slicer) as
//! training labels, without a mesh fitted to the template.
//!
//! A study's truth is either a mesh with the template's connectivity ([`Truth::Mesh`]) or, per
//! template component, a binary mask: voxels of one value in a multi-label NIfTI
//! ([`Truth::Labels`]) or a NIfTI of its own whose non-zero voxels are the component
//! ([`Truth::Masks`]). Each mask becomes a closed triangle surface by marching cubes at the
//! 0.5 level of the 0/1 mask ([`crate::isosurface`]; the surface runs half-way between inside
//! and outside voxel centres), mapped into world RAS millimetres through the file's own
//! voxel → world affine as [`tavr_volume::read_volume`] chooses it (sform, qform or pixdim, as
//! for CTs), so a label map need not share the CT's grid or orientation. Voxels outside the
//! file count as outside, so a mask touching the edge of its grid still gives a closed surface.
//!
//! # What the loss compares
//! A mask is a solid, so its surface is the whole boundary of the component: for the LV (a
//! bulk part) that is the surface a truth mesh gives too (its outer surface), but for the thin
//! parts (aortic wall, leaflets) a truth mesh gives only the base face (the layer the paper's
//! Chamfer term uses), while a mask gives both faces and the rims. Comparing the predicted base
//! face with both faces would pull it half-way into the wall (for squared distances the optimum
//! sits a quarter of the mask's thickness inside). So for label-map truth the Chamfer term
//! compares each predicted component's **whole boundary** (both faces and rims of the thin
//! parts: [`crate::geometry::TruthSurface::Boundary`]) with the mask's surface, which has its
//! minimum where the two solids coincide. A leaflet drawn a few voxels thicker than the
//! template's leaflet (0.6–1 mm) then leaves a residual of half the excess on each face but no
//! bias of the mid-surface, and its free edge reaches out by half the excess; ASqrt keeps the
//! predicted thickness near the template's, so the net does not thicken the leaflet to match.
//! Validation CD (`val.csv`) is measured on the same surfaces; `pipeline eval` needs a truth
//! mesh (its landmark and thickness metrics use the template's node correspondence).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_volume::ReadOptions;

use crate::isosurface::{TriSurface, marching_cubes};

/// A study's ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Truth {
    /// A truth mesh (`.vtu`) with the template's connectivity (a phantom's `truth/mesh.vtu`).
    Mesh(PathBuf),
    /// One multi-label NIfTI; `map` gives each template component's label value. Non-zero
    /// values listed in `ignore` (other structures of the segmentation) are left out; any other
    /// value not in the map is an error.
    Labels {
        path: PathBuf,
        map: BTreeMap<String, i64>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        ignore: Vec<i64>,
    },
    /// One binary NIfTI mask per template component (non-zero = inside).
    Masks(BTreeMap<String, PathBuf>),
}

impl Truth {
    /// The truth mesh, for a mesh truth.
    pub fn mesh(&self) -> Option<&Path> {
        match self {
            Truth::Mesh(p) => Some(p),
            _ => None,
        }
    }

    /// The file a problem is best reported against (the mesh, the label map, or the first
    /// mask).
    pub fn path(&self) -> &Path {
        match self {
            Truth::Mesh(p) | Truth::Labels { path: p, .. } => p,
            Truth::Masks(m) => m.values().next().map_or(Path::new(""), |p| p.as_path()),
        }
    }
}

/// A truth problem: the file and the field or value at fault.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelError {
    pub path: PathBuf,
    pub reason: String,
}

/// Closed surfaces per template component, world RAS mm, in template component order.
pub type ComponentSurfaces = Vec<TriSurface>;

/// Checks that `names` (the keys of a `map` or `masks`) are exactly the template's components.
fn check_components<'a>(
    names: impl Iterator<Item = &'a String> + Clone,
    template: &Mesh,
    field: &str,
    path: &Path,
) -> Result<(), LabelError> {
    let all: Vec<&str> = template
        .components
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    let err = |reason: String| LabelError {
        path: path.to_path_buf(),
        reason,
    };
    for n in names.clone() {
        if template.component_index(n).is_none() {
            return Err(err(format!(
                "`{field}` names `{n}`, which is not a component of the template ({})",
                all.join(", ")
            )));
        }
    }
    for c in &all {
        if !names.clone().any(|n| n.eq_ignore_ascii_case(c)) {
            return Err(err(format!(
                "`{field}` has no entry for the template component `{c}` (every component needs \
                 one: {})",
                all.join(", ")
            )));
        }
    }
    Ok(())
}

fn read(path: &Path) -> Result<tavr_volume::Volume, LabelError> {
    tavr_volume::read_volume(path, &ReadOptions::default()).map_err(|e| {
        let mut reason = e.to_string();
        let mut src = std::error::Error::source(&e);
        while let Some(s) = src {
            reason.push_str(&format!(": {s}"));
            src = s.source();
        }
        LabelError {
            path: path.to_path_buf(),
            reason: format!("reading the label map: {reason}"),
        }
    })
}

/// Voxel values as integers; a value that is not one (an intensity image given by mistake) is
/// an error.
fn integer_values(vol: &tavr_volume::Volume, path: &Path) -> Result<Vec<i64>, LabelError> {
    vol.data
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if v.fract() == 0.0 && v.is_finite() {
                Ok(v as i64)
            } else {
                let d = vol.dims;
                Err(LabelError {
                    path: path.to_path_buf(),
                    reason: format!(
                        "voxel ({}, {}, {}) holds {v}, not an integer label (is this an image rather than a segmentation?)",
                        i % d[0],
                        i / d[0] % d[1],
                        i / (d[0] * d[1])
                    ),
                })
            }
        })
        .collect()
}

/// The surface of the voxels where `inside` holds, world mm.
pub fn mask_surface(
    dims: [usize; 3],
    affine: &tavr_volume::affine::Affine,
    inside: &[bool],
) -> TriSurface {
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for (n, _) in inside.iter().enumerate().filter(|(_, b)| **b) {
        let ijk = [n % dims[0], n / dims[0] % dims[1], n / (dims[0] * dims[1])];
        for a in 0..3 {
            lo[a] = lo[a].min(ijk[a] as i64);
            hi[a] = hi[a].max(ijk[a] as i64);
        }
    }
    if lo[0] > hi[0] {
        return TriSurface::default();
    }
    let value = |i: i64, j: i64, k: i64| -> f32 {
        let d = dims.map(|x| x as i64);
        if i < 0 || j < 0 || k < 0 || i >= d[0] || j >= d[1] || k >= d[2] {
            return 0.0;
        }
        f32::from(u8::from(inside[(i + d[0] * (j + d[1] * k)) as usize]))
    };
    let mut s = marching_cubes(lo.map(|x| x - 1), hi.map(|x| x + 1), 0.5, &value);
    for v in &mut s.vertices {
        *v = affine.apply(*v);
    }
    s
}

/// The truth surfaces of a label-map truth, one per template component (template order).
/// `Truth::Mesh` is not a label map and is refused (read it with [`tavr_mesh::vtu`]).
pub fn label_surfaces(truth: &Truth, template: &Mesh) -> Result<ComponentSurfaces, LabelError> {
    let ncomp = template.components.len();
    let mut out = vec![TriSurface::default(); ncomp];
    match truth {
        Truth::Mesh(p) => {
            return Err(LabelError {
                path: p.clone(),
                reason: "a truth mesh is not a label map".into(),
            });
        }
        Truth::Labels { path, map, ignore } => {
            check_components(map.keys(), template, "map", path)?;
            let err = |reason: String| LabelError {
                path: path.clone(),
                reason,
            };
            let mut by_value: BTreeMap<i64, &str> = BTreeMap::new();
            for (name, &v) in map {
                if v == 0 {
                    return Err(err(format!(
                        "`map`: `{name}` has label 0, which is the background"
                    )));
                }
                if let Some(other) = by_value.insert(v, name) {
                    return Err(err(format!(
                        "`map`: `{other}` and `{name}` both have label {v}"
                    )));
                }
                if ignore.contains(&v) {
                    return Err(err(format!(
                        "`ignore` lists {v}, the label of `{name}` in `map`"
                    )));
                }
            }
            let vol = read(path)?;
            let vals = integer_values(&vol, path)?;
            let mut count: BTreeMap<i64, usize> = BTreeMap::new();
            for &v in &vals {
                *count.entry(v).or_insert(0) += 1;
            }
            if let Some((&v, &n)) = count
                .iter()
                .find(|(v, _)| **v != 0 && !map.values().any(|m| m == *v) && !ignore.contains(*v))
            {
                return Err(err(format!(
                    "holds label {v} ({n} voxels), which `map` does not give to a component \
                     (hint: list the labels of other structures under `ignore`)"
                )));
            }
            for (name, &v) in map {
                if !count.contains_key(&v) {
                    return Err(err(format!(
                        "`map`: `{name}` has label {v}, but no voxel holds it"
                    )));
                }
                let c = template.component_index(name).expect("checked") as usize;
                let inside: Vec<bool> = vals.iter().map(|&x| x == v).collect();
                out[c] = mask_surface(vol.dims, &vol.affine, &inside);
            }
        }
        Truth::Masks(masks) => {
            let first = masks.values().next().cloned().unwrap_or_default();
            check_components(masks.keys(), template, "masks", &first)?;
            for (name, path) in masks {
                let err = |reason: String| LabelError {
                    path: path.clone(),
                    reason,
                };
                let vol = read(path)?;
                let vals = integer_values(&vol, path)?;
                let mut nonzero: Vec<i64> = vals.iter().copied().filter(|&v| v != 0).collect();
                if nonzero.is_empty() {
                    return Err(err(format!(
                        "`masks`: the mask of `{name}` has no non-zero voxel"
                    )));
                }
                nonzero.sort_unstable();
                nonzero.dedup();
                if nonzero.len() > 1 {
                    return Err(err(format!(
                        "`masks`: the mask of `{name}` holds {} different non-zero values ({:?}…); a mask is binary (for a multi-label map use `labels:` with a `map:`)",
                        nonzero.len(),
                        &nonzero[..nonzero.len().min(4)]
                    )));
                }
                let c = template.component_index(name).expect("checked") as usize;
                let inside: Vec<bool> = vals.iter().map(|&x| x != 0).collect();
                out[c] = mask_surface(vol.dims, &vol.affine, &inside);
            }
        }
    }
    Ok(out)
}

/// Centre of the bounding box of all surfaces' vertices (the label-map counterpart of the
/// truth mesh's bounding-box centre: the template frame's origin); the origin when empty.
pub fn surfaces_centre(s: &[TriSurface]) -> [f64; 3] {
    let all: Vec<[f64; 3]> = s.iter().flat_map(|x| x.vertices.iter().copied()).collect();
    crate::geometry::bbox_centre(&all)
}
