//! Ascending-aorta finder: the bright tube of 16–48 mm that leaves the heart upwards.
//!
//! Not yet used by the `crop` stage (issue 24, item 3): on the public real CTA it finds the
//! ascending aorta (radius 15 mm) where the blood-pool atlas centres the crop ~30 mm off, but
//! on the generated phantoms step 4 picks their right-heart cylinder and often misses their
//! tilted ascending aorta, so it cannot yet replace or bound the atlas. `examples/find_aorta.rs`
//! prints both locators for a list of scans.
//!
//! A crop centre has to put the patient's aortic root where the template's is. On a whole
//! chest CTA the blood pool holds four chambers, the pulmonary arteries, both venae cavae
//! and the whole aorta, so a centre matched on the blood pool alone can land on any of them
//! (issue 24: 52 mm "annulus" on the left atrium). The ascending aorta is the one structure
//! with a shape the scan shows plainly: a contrast-filled tube of 25–40 mm diameter
//! (normal adult ascending aorta ≤ 37 mm, Hager et al., J Thorac Cardiovasc Surg 2002) that
//! runs up from the root, anterior and to the right of the descending aorta and right of the
//! pulmonary trunk (Gray's Anatomy, 42nd ed., the mediastinum).
//!
//! 1. Resample the scan onto the world-aligned 2 mm lattice (axis 2 = superior), take the
//!    3×3×3 median (CT noise), threshold to contrast blood `[min_hu, max_hu]`.
//! 2. In every axial slice, the 2-D exact distance transform of the mask; its local maxima
//!    of radius `r ∈ [min_radius_mm, max_radius_mm]` whose ring `r + 2 … r + 6 mm` is mostly
//!    not blood (`≤ max_ring_fraction`) are cross-sections of a free-standing tube (a chamber
//!    or a vessel running in-plane has blood in its ring).
//! 3. Link cross-sections of adjacent slices (≤ 2 slices gap, centres ≤ `link_mm` apart) into
//!    tracks; a track of `≥ min_length_mm` is a tube, its axis the least-squares line of its
//!    centres.
//! 4. The ascending aorta is the tube of median radius ≥ `min_aorta_radius_mm` that lies
//!    most anterior-right (largest `A + ½·R` of its lowest centre: the anatomy above); its
//!    lowest cross-section is where the tube meets the heart, at the sinotubular junction
//!    or the sinuses.
//!
//! Written here: a slice-wise tube tracker on a coarse grid is ~200 lines, and no crate in
//! the workspace detects tubular structures.

use serde::{Deserialize, Serialize};

use crate::contrast::squared_edt_axes;
use crate::crop::{resample, world_lattice};
use crate::error::CropError;
use crate::read::Volume;

/// Parameters of the ascending-aorta finder (`crop.aorta` in a cohort).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AortaParams {
    /// Lattice spacing (mm).
    pub grid_mm: f64,
    /// Contrast blood HU range.
    pub min_hu: f32,
    pub max_hu: f32,
    /// Radius range of a tube cross-section (mm).
    pub min_radius_mm: f64,
    pub max_radius_mm: f64,
    /// Largest blood fraction of the ring around a cross-section.
    pub max_ring_fraction: f64,
    /// Largest move of a tube's centre between adjacent slices (mm).
    pub link_mm: f64,
    /// Shortest tube (mm along S).
    pub min_length_mm: f64,
    /// Least median radius of the ascending aorta (mm): 10 mm, a 20 mm aorta, below every
    /// adult's (Hager et al. 2002) and above most venae cavae.
    pub min_aorta_radius_mm: f64,
}

impl Default for AortaParams {
    fn default() -> Self {
        AortaParams {
            grid_mm: 2.0,
            min_hu: 150.0,
            max_hu: 1000.0,
            min_radius_mm: 8.0,
            max_radius_mm: 24.0,
            max_ring_fraction: 0.45,
            link_mm: 8.0,
            min_length_mm: 20.0,
            min_aorta_radius_mm: 10.0,
        }
    }
}

/// A tube found by the tracker (world RAS mm).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tube {
    /// Centre of its lowest and highest cross-section.
    pub bottom: [f64; 3],
    pub top: [f64; 3],
    /// Unit axis, pointing up (its S component is positive).
    pub axis: [f64; 3],
    /// Median inscribed radius of its cross-sections.
    pub radius_mm: f64,
    /// Its extent along S.
    pub length_mm: f64,
}

/// What the finder saw.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AortaFinding {
    /// The ascending aorta, if a tube qualifies.
    pub ascending: Option<Tube>,
    /// Every tube, longest first (at most 8).
    pub tubes: Vec<Tube>,
    pub grid_mm: f64,
}

#[derive(Clone, Copy)]
struct Section {
    k: usize,
    x: [f64; 3],
    r: f64,
}

/// 3×3×3 median of a lattice (edges: the voxels that exist).
fn median3(v: &[f32], dims: [usize; 3]) -> Vec<f32> {
    use rayon::prelude::*;
    let [nx, ny, nz] = dims;
    (0..v.len())
        .into_par_iter()
        .map(|c| {
            let (i, j, k) = (c % nx, (c / nx) % ny, c / (nx * ny));
            let mut w = [0f32; 27];
            let mut n = 0;
            for dk in k.saturating_sub(1)..=(k + 1).min(nz - 1) {
                for dj in j.saturating_sub(1)..=(j + 1).min(ny - 1) {
                    for di in i.saturating_sub(1)..=(i + 1).min(nx - 1) {
                        w[n] = v[di + nx * (dj + ny * dk)];
                        n += 1;
                    }
                }
            }
            let w = &mut w[..n];
            let mid = n / 2;
            *w.select_nth_unstable_by(mid, f32::total_cmp).1
        })
        .collect()
}

/// Finds the ascending aorta (module docs).
pub fn find(vol: &Volume, p: &AortaParams) -> Result<AortaFinding, CropError> {
    let h = p.grid_mm;
    let (grid, dims) = world_lattice(vol, h);
    let mut out = AortaFinding {
        ascending: None,
        tubes: Vec::new(),
        grid_mm: h,
    };
    if dims.iter().any(|&d| d < 5) {
        return Ok(out);
    }
    let hu = median3(&resample(vol, &grid, dims, -1024.0)?, dims);
    let mask: Vec<bool> = hu.iter().map(|&v| v >= p.min_hu && v <= p.max_hu).collect();
    let d2 = squared_edt_axes(&mask, dims, &[0, 1]);
    let [nx, ny, nz] = dims;
    let at = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);

    // Ring offsets (in-plane) for r from min to max radius in whole voxels.
    let ring_of = |r: f64| -> Vec<(isize, isize)> {
        let (lo, hi) = ((r + 2.0) / h, (r + 6.0) / h);
        let m = hi.ceil() as isize;
        let mut v = Vec::new();
        for dj in -m..=m {
            for di in -m..=m {
                let d = ((di * di + dj * dj) as f64).sqrt();
                if d >= lo && d <= hi {
                    v.push((di, dj));
                }
            }
        }
        v
    };
    let (rmin2, rmax2) = ((p.min_radius_mm / h).powi(2), (p.max_radius_mm / h).powi(2));
    let mut sections: Vec<Vec<Section>> = vec![Vec::new(); nz];
    for k in 0..nz {
        for j in 2..ny.saturating_sub(2) {
            for i in 2..nx.saturating_sub(2) {
                let v = d2[at(i, j, k)];
                if v < rmin2 || v > rmax2 {
                    continue;
                }
                // A local maximum of the in-plane distance over its 5×5 neighbourhood; ties
                // go to the first in scan order.
                let mut is_max = true;
                'n: for dj in -2isize..=2 {
                    for di in -2isize..=2 {
                        if di == 0 && dj == 0 {
                            continue;
                        }
                        let (a, b) = ((i as isize + di) as usize, (j as isize + dj) as usize);
                        let w = d2[at(a, b, k)];
                        if w > v || (w == v && (dj < 0 || (dj == 0 && di < 0))) {
                            is_max = false;
                            break 'n;
                        }
                    }
                }
                if !is_max {
                    continue;
                }
                let r = v.sqrt() * h;
                let ring = ring_of(r);
                let (mut blood, mut total) = (0usize, 0usize);
                for &(di, dj) in &ring {
                    let (a, b) = (i as isize + di, j as isize + dj);
                    if a < 0 || b < 0 || a >= nx as isize || b >= ny as isize {
                        continue;
                    }
                    total += 1;
                    blood += mask[at(a as usize, b as usize, k)] as usize;
                }
                if total == 0 || blood as f64 > p.max_ring_fraction * total as f64 {
                    continue;
                }
                sections[k].push(Section {
                    k,
                    x: grid.apply([i as f64, j as f64, k as f64]),
                    r,
                });
            }
        }
    }

    // Link bottom-up: each section continues the nearest track that ended one to three slices
    // below it.
    let mut tracks: Vec<Vec<Section>> = Vec::new();
    for slice in &sections {
        for s in slice {
            let mut best: Option<(usize, f64)> = None;
            for (t, tr) in tracks.iter().enumerate() {
                let l = tr[tr.len() - 1];
                if l.k >= s.k || l.k + 3 < s.k {
                    continue;
                }
                let d = ((l.x[0] - s.x[0]).powi(2) + (l.x[1] - s.x[1]).powi(2)).sqrt();
                if d < p.link_mm && best.is_none_or(|b| d < b.1) {
                    best = Some((t, d));
                }
            }
            match best {
                Some((t, _)) => tracks[t].push(*s),
                None => tracks.push(vec![*s]),
            }
        }
    }
    let mut tubes: Vec<Tube> = tracks
        .iter()
        .filter_map(|tr| {
            let (b, t) = (tr[0], tr[tr.len() - 1]);
            let length_mm = (t.k - b.k + 1) as f64 * h;
            if length_mm < p.min_length_mm {
                return None;
            }
            let mut r: Vec<f64> = tr.iter().map(|s| s.r).collect();
            r.sort_by(f64::total_cmp);
            Some(Tube {
                bottom: b.x,
                top: t.x,
                axis: axis_fit(tr),
                radius_mm: r[r.len() / 2],
                length_mm,
            })
        })
        .collect();
    tubes.sort_by(|a, b| b.length_mm.total_cmp(&a.length_mm));
    out.ascending = tubes
        .iter()
        .filter(|t| t.radius_mm >= p.min_aorta_radius_mm)
        .max_by(|a, b| {
            let s = |t: &Tube| t.bottom[1] + 0.5 * t.bottom[0];
            s(a).total_cmp(&s(b))
        })
        .cloned();
    tubes.truncate(8);
    out.tubes = tubes;
    Ok(out)
}

/// Least-squares axis of a track's centres: `x(z) = x₀ + a·z`, `y(z) = y₀ + b·z`, as the unit
/// vector `(a, b, 1)/‖·‖`.
fn axis_fit(tr: &[Section]) -> [f64; 3] {
    let n = tr.len() as f64;
    let mz = tr.iter().map(|s| s.x[2]).sum::<f64>() / n;
    let szz: f64 = tr.iter().map(|s| (s.x[2] - mz).powi(2)).sum();
    if szz <= 0.0 {
        return [0.0, 0.0, 1.0];
    }
    let slope = |a: usize| {
        let m = tr.iter().map(|s| s.x[a]).sum::<f64>() / n;
        tr.iter().map(|s| (s.x[a] - m) * (s.x[2] - mz)).sum::<f64>() / szz
    };
    let (a, b) = (slope(0), slope(1));
    let l = (a * a + b * b + 1.0).sqrt();
    [a / l, b / l, 1.0 / l]
}
