//! Ascending-aorta finder: the bright tubes of 16–48 mm that leave the heart upwards, and the
//! crop centre that puts the template's aortic root on one of them.
//!
//! A crop centre has to put the patient's aortic root where the template's is. On a whole
//! chest CTA the blood pool holds four chambers, the pulmonary arteries, both venae cavae
//! and the whole aorta, so a centre matched on the blood pool alone can land on any of them
//! (issue 24: on the public real CTA the blood-pool atlas centred the crop ~30 mm off, and the
//! mesh landed on the left atrium). The ascending aorta is the one structure with a shape the
//! scan shows plainly: a contrast-filled tube of 25–40 mm diameter (normal adult ascending
//! aorta ≤ 37 mm, Hager et al., J Thorac Cardiovasc Surg 2002) that runs up from the root.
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
//! 4. Which tube is the ascending aorta is not decided from the tubes alone: a ventricle's
//!    cavity in its myocardium, the superior vena cava and the pulmonary trunk are tubes by
//!    this test too, and the tracks of the aorta often run on through the LVOT into the left
//!    ventricle. [`crate::locator::BloodAtlas::locate_guided`] lets the blood-pool atlas
//!    decide: every tube of median radius ≥ `min_aorta_radius_mm` is a candidate, the atlas
//!    is matched among the crop centres that put the template's root (`root_offset_mm` from
//!    the centre) within `tolerance_mm` of the candidate's centre line (extended `below_mm`
//!    down its axis, to the root under the free-standing part), and the candidate with the
//!    best match wins.
//!
//! Written here: a slice-wise tube tracker on a coarse grid is ~200 lines, and no crate in
//! the workspace detects tubular structures.

use serde::{Deserialize, Serialize};

use crate::contrast::squared_edt_axes;
use crate::error::CropError;
use crate::lattice::{resample, world_lattice};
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

/// How the atlas locator uses the finder (`crop.auto_centre.aorta` in a cohort; module docs,
/// step 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AortaGuide {
    /// Off: the atlas alone places the crop (crop stage version 1's locator).
    pub enabled: bool,
    pub finder: AortaParams,
    /// Where the template puts its aortic root, the centroid of the three commissures,
    /// relative to the crop centre (RAS mm): measured on `fea_templates/default-coarse`
    /// (commissure centroid minus the centre of its nodes' bounding box, the point training
    /// crops are centred on, `tavr_train::data`); 20 default and 25 `realistic` phantoms put
    /// theirs at (19.0, −16.6, 18.7) ± 3 mm per axis.
    pub root_offset_mm: [f64; 3],
    /// How far below a tube's lowest free-standing cross-section the root may lie (mm): the
    /// tracker stops where the sinuses touch the atria or the RVOT (their ring holds blood),
    /// at or above the sinotubular junction; the commissures lie just under it, and the
    /// template's junction is 20 mm above its annulus (`tavr_template`'s anatomy `z_stj`).
    pub below_mm: f64,
    /// Largest distance of the template's root from the tube's centre line (mm): about an
    /// ascending-aorta radius, so the root stays inside the lumen the tube traces.
    pub tolerance_mm: f64,
}

impl Default for AortaGuide {
    fn default() -> Self {
        AortaGuide {
            enabled: true,
            finder: AortaParams::default(),
            root_offset_mm: [19.2, -17.8, 18.8],
            below_mm: 25.0,
            tolerance_mm: 10.0,
        }
    }
}

impl AortaGuide {
    /// The first field out of range as `(field, value, reason)`, field names as in a cohort.
    pub fn invalid(&self) -> Option<(&'static str, String, &'static str)> {
        let f = &self.finder;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(f.grid_mm.is_finite() && f.grid_mm >= 0.5) {
            let v = f.grid_mm.to_string();
            return Some((
                "auto_centre.aorta.finder.grid_mm",
                v,
                "must be at least 0.5 mm",
            ));
        }
        if !(f.min_hu.is_finite() && f.max_hu.is_finite() && f.max_hu > f.min_hu) {
            let v = format!("[{}, {}]", f.min_hu, f.max_hu);
            return Some((
                "auto_centre.aorta.finder.min_hu/max_hu",
                v,
                "needs min_hu < max_hu",
            ));
        }
        if !(positive(f.min_radius_mm) && f.max_radius_mm > f.min_radius_mm) {
            let v = format!("[{}, {}]", f.min_radius_mm, f.max_radius_mm);
            return Some((
                "auto_centre.aorta.finder.min_radius_mm/max_radius_mm",
                v,
                "needs 0 < min < max",
            ));
        }
        if !(0.0..=1.0).contains(&f.max_ring_fraction) {
            let v = f.max_ring_fraction.to_string();
            return Some((
                "auto_centre.aorta.finder.max_ring_fraction",
                v,
                "must be in [0, 1]",
            ));
        }
        for (name, v) in [
            ("auto_centre.aorta.finder.link_mm", f.link_mm),
            ("auto_centre.aorta.finder.min_length_mm", f.min_length_mm),
            (
                "auto_centre.aorta.finder.min_aorta_radius_mm",
                f.min_aorta_radius_mm,
            ),
            ("auto_centre.aorta.tolerance_mm", self.tolerance_mm),
        ] {
            if !positive(v) {
                return Some((name, v.to_string(), "must be finite and positive"));
            }
        }
        if !(self.below_mm.is_finite() && self.below_mm >= 0.0) {
            let v = self.below_mm.to_string();
            return Some(("auto_centre.aorta.below_mm", v, "must be finite and ≥ 0"));
        }
        if !self.root_offset_mm.iter().all(|v| v.is_finite()) {
            let v = format!("{:?}", self.root_offset_mm);
            return Some(("auto_centre.aorta.root_offset_mm", v, "must be finite"));
        }
        None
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
    /// Its cross-sections bottom to top: (centre, inscribed radius mm).
    #[serde(skip)]
    pub sections: Vec<([f64; 3], f64)>,
}

impl Tube {
    /// Distance (mm) from `x` to the tube's centre line: its cross-sections' centres joined
    /// bottom to top, extended `below_mm` down its axis from the lowest.
    pub fn distance_to_centreline(&self, x: [f64; 3], below_mm: f64) -> f64 {
        let low = [0, 1, 2].map(|a| self.bottom[a] - below_mm * self.axis[a]);
        let mut pts = vec![low];
        pts.extend(self.sections.iter().map(|s| s.0));
        if pts.len() == 1 {
            pts.push(self.bottom);
        }
        pts.windows(2)
            .map(|w| segment_distance(x, w[0], w[1]))
            .fold(f64::INFINITY, f64::min)
    }
}

fn segment_distance(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = [0, 1, 2].map(|i| b[i] - a[i]);
    let ap = [0, 1, 2].map(|i| p[i] - a[i]);
    let l2: f64 = ab.iter().map(|v| v * v).sum();
    let t = if l2 > 0.0 {
        ((0..3).map(|i| ab[i] * ap[i]).sum::<f64>() / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (0..3)
        .map(|i| (ap[i] - t * ab[i]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// What the finder saw.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AortaFinding {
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
                sections: tr.iter().map(|s| (s.x, s.r)).collect(),
            })
        })
        .collect();
    tubes.sort_by(|a, b| b.length_mm.total_cmp(&a.length_mm));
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
