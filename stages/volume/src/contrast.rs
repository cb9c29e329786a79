//! Does the scan hold a contrast-filled heart? The check that keeps non-contrast CT, scans of
//! another body region and other modalities from being meshed.
//!
//! The pipeline's model reads contrast-enhanced cardiac CTA, where the left ventricle, left
//! atrium and aortic root are opacified blood of several hundred HU; the chambers are 30–55 mm
//! across and the ascending aorta 25–40 mm. Nothing else in a scan is a region that wide and
//! that bright: unenhanced blood and myocardium are 30–60 HU, a vertebral body's cancellous
//! bone is mostly under 250 HU and its cortex thin, the skull is a shell a few mm thick, an
//! enhanced abdominal aorta is ~20 mm across, and MR intensities are not HU.
//!
//! 1. Resample the scan onto a world-aligned lattice of `grid_mm` (anchored at the world
//!    origin, as the locator's).
//! 2. Mask the voxels in `[min_hu, max_hu]` (contrast blood; denser bone and metal above).
//! 3. Exact Euclidean distance transform of the mask (separable, Felzenszwalb & Huttenlocher,
//!    "Distance transforms of sampled functions", Theory of Computing 2012): at each voxel the
//!    distance to the nearest voxel outside the mask, i.e. the radius of the widest ball of
//!    bright voxels centred there. (Written here because no crate in the tree offers a 3D
//!    EDT; the algorithm is 40 lines.)
//! 4. The *widest bright region* is the 6-connected component of the mask around the voxel
//!    of largest distance; its volume and the median HU of its core (distance ≥ 2 voxels,
//!    away from partial volume) are the evidence.
//!
//! The scan passes when it holds air (a share of voxels ≤ −500 HU: HU at all), and that
//! region is at least `min_radius_mm` in radius, `min_volume_ml` in volume and its core's
//! median is at least `min_core_hu`; else the stage is refused with the figures that failed.

use serde::{Deserialize, Serialize};

use crate::error::CropError;
use crate::lattice::{for_each_neighbour6, resample, world_lattice};
use crate::read::Volume;

/// Thresholds of the contrast check (hashed into the crop stage's key).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ContrastParams {
    /// Refuse scans that fail the check (`false` records the evidence only).
    pub required: bool,
    /// Lattice spacing (mm); grown for scans wider than 256 lattice voxels.
    pub grid_mm: f64,
    /// Contrast blood HU range (inclusive): unenhanced blood and soft tissue stay below 150
    /// HU; cortical bone and metal lie above 1000 HU.
    pub min_hu: f32,
    pub max_hu: f32,
    /// Smallest radius (mm) of the widest bright region: 11 mm is a 22 mm lumen, below every
    /// adult ascending aorta (25–40 mm) and chamber, above an abdominal aorta (~20 mm).
    pub min_radius_mm: f64,
    /// Smallest volume (ml) of the widest bright region: the LV cavity alone holds 50–150 ml.
    pub min_volume_ml: f64,
    /// Smallest median HU of the region's core: an opacified root is several hundred HU; 200
    /// HU is above dense cancellous bone of the elderly and well below diagnostic CTA.
    pub min_core_hu: f64,
    /// Smallest fraction (0–1) of the scan at air or lung HU (≤ −500): every CT of the chest
    /// has air around the body and in the lungs; an MR volume (intensities ≥ 0, not HU) has
    /// none.
    pub min_air_fraction: f64,
}

impl Default for ContrastParams {
    fn default() -> ContrastParams {
        ContrastParams {
            required: true,
            grid_mm: 2.0,
            min_hu: 150.0,
            max_hu: 1000.0,
            min_radius_mm: 11.0,
            min_volume_ml: 40.0,
            min_core_hu: 200.0,
            min_air_fraction: 0.02,
        }
    }
}

/// What the check measured (`crop.json` → `contrast`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContrastEvidence {
    /// Lattice spacing used (mm).
    pub grid_mm: f64,
    /// Volume of all mask voxels (ml).
    pub bright_ml: f64,
    /// Fraction (0–1) of the lattice voxels inside the scan at ≤ −500 HU.
    pub air_fraction: f64,
    /// Radius of the widest ball of bright voxels (mm), 0 without any.
    pub widest_radius_mm: f64,
    /// Its centre, world RAS mm.
    pub widest_centre: [f64; 3],
    /// Volume of the connected bright region around it (ml).
    pub region_ml: f64,
    /// Median HU of that region's core (NaN-free: 0 without a core).
    pub core_median_hu: f64,
    /// Whether the scan holds a contrast-filled heart by the thresholds.
    pub passed: bool,
    /// The failed criteria, in words (empty when passed).
    pub missing: Vec<String>,
}

/// Largest lattice side; the spacing grows beyond it.
const MAX_SIDE: f64 = 256.0;

/// 1D squared-distance transform of `f` (0 inside, ∞ outside) in place; `v`, `z` scratch.
fn edt_1d(f: &mut [f64], v: &mut Vec<usize>, z: &mut Vec<f64>, out: &mut Vec<f64>) {
    let n = f.len();
    v.clear();
    z.clear();
    out.clear();
    // Lower envelope of the parabolas y = (x − q)² + f(q) over the finite f(q).
    for q in 0..n {
        if !f[q].is_finite() {
            continue;
        }
        while let Some(&p) = v.last() {
            let s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q - p) as f64);
            if s <= *z.last().unwrap_or(&f64::NEG_INFINITY) {
                v.pop();
                z.pop();
            } else {
                z.push(s);
                break;
            }
        }
        if v.is_empty() {
            z.clear();
            z.push(f64::NEG_INFINITY);
        }
        v.push(q);
    }
    if v.is_empty() {
        return;
    }
    // z[i] is where parabola v[i] starts to be the lowest (z[0] = −∞).
    let mut k = 0;
    for q in 0..n {
        while k + 1 < v.len() && z[k + 1] < q as f64 {
            k += 1;
        }
        let d = q as f64 - v[k] as f64;
        out.push(d * d + f[v[k]]);
    }
    f.copy_from_slice(out);
}

/// Squared Euclidean distance (in voxels²) from every voxel to the nearest voxel where
/// `mask` is false; voxels beyond the lattice count as outside the mask.
fn squared_edt(mask: &[bool], dims: [usize; 3]) -> Vec<f64> {
    squared_edt_axes(mask, dims, &[0, 1, 2])
}

/// [`squared_edt`] over the given lattice axes only: `&[0, 1]` is the in-plane distance of
/// every axial slice (the separable transform, one 1-D pass per axis).
pub(crate) fn squared_edt_axes(mask: &[bool], dims: [usize; 3], axes: &[usize]) -> Vec<f64> {
    let [nx, ny, nz] = dims;
    // Padding by one outside voxel on each side makes the lattice boundary "outside".
    let p = [nx + 2, ny + 2, nz + 2];
    let mut d = vec![0.0f64; p[0] * p[1] * p[2]];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                if mask[i + nx * (j + ny * k)] {
                    d[(i + 1) + p[0] * ((j + 1) + p[1] * (k + 1))] = f64::INFINITY;
                }
            }
        }
    }
    // Distance to the nearest 0 (outside) voxel: run the transform of "0 outside, ∞ inside".
    let (mut v, mut z, mut out) = (Vec::new(), Vec::new(), Vec::new());
    let mut line = Vec::new();
    let strides = [1, p[0], p[0] * p[1]];
    for &axis in axes {
        let n = p[axis];
        let s = strides[axis];
        let others: Vec<usize> = (0..3).filter(|&a| a != axis).collect();
        for b in 0..p[others[1]] {
            for a in 0..p[others[0]] {
                let base = a * strides[others[0]] + b * strides[others[1]];
                line.clear();
                line.extend((0..n).map(|t| d[base + t * s]));
                // Inside voxels are ∞ on the first pass: transform the "outside" set, whose
                // values are the finite ones.
                edt_1d(&mut line, &mut v, &mut z, &mut out);
                for (t, &x) in line.iter().enumerate() {
                    d[base + t * s] = x;
                }
            }
        }
    }
    let mut res = vec![0.0; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                res[i + nx * (j + ny * k)] = d[(i + 1) + p[0] * ((j + 1) + p[1] * (k + 1))];
            }
        }
    }
    res
}

/// Measures the contrast evidence of `vol` (module docs).
pub fn measure(vol: &Volume, p: &ContrastParams) -> Result<ContrastEvidence, CropError> {
    let (lo, hi) = vol.world_bounds();
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let h = p.grid_mm.max(extent / MAX_SIDE);
    let (grid, dims) = world_lattice(vol, h);
    let mut ev = ContrastEvidence {
        grid_mm: h,
        bright_ml: 0.0,
        air_fraction: 0.0,
        widest_radius_mm: 0.0,
        widest_centre: vol.centre_world(),
        region_ml: 0.0,
        core_median_hu: 0.0,
        passed: false,
        missing: Vec::new(),
    };
    let voxel_ml = h * h * h / 1000.0;
    if dims.iter().all(|&d| d >= 1) {
        // NaN outside the scan: neither bright nor air (an oblique scan's bounding box has
        // corners outside it).
        let hu = resample(vol, &grid, dims, f32::NAN)?;
        let mask: Vec<bool> = hu.iter().map(|&v| v >= p.min_hu && v <= p.max_hu).collect();
        let inside = hu.iter().filter(|v| !v.is_nan()).count();
        let air = hu.iter().filter(|&&v| v <= -500.0).count();
        ev.air_fraction = air as f64 / inside.max(1) as f64;
        ev.bright_ml = mask.iter().filter(|&&m| m).count() as f64 * voxel_ml;
        let d2 = squared_edt(&mask, dims);
        let (best, &best_d2) = d2
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &0.0));
        if best_d2 > 0.0 {
            let [nx, ny, _] = dims;
            let ijk = [best % nx, (best / nx) % ny, best / (nx * ny)];
            // The distance to the nearest outside voxel centre; the ball of bright voxels
            // reaches half a voxel short of it.
            ev.widest_radius_mm = (best_d2.sqrt() - 0.5) * h;
            ev.widest_centre = grid.apply(ijk.map(|v| v as f64));
            let (n, core) = region(&mask, &d2, &hu, dims, best);
            ev.region_ml = n as f64 * voxel_ml;
            ev.core_median_hu = median(core);
        }
    }
    if ev.air_fraction < p.min_air_fraction {
        ev.missing.push(format!(
            "{:.1} % of the scan is at air or lung HU (≤ −500; a chest CT has ≥ {:.0} %): its \
             values are not CT Hounsfield units (an MR or a rescaled image?)",
            100.0 * ev.air_fraction,
            100.0 * p.min_air_fraction
        ));
    }
    if ev.widest_radius_mm < p.min_radius_mm {
        ev.missing.push(format!(
            "no contrast-filled heart chamber or aortic root: the widest region of {}–{} HU is \
             {:.0} mm across (a contrast-enhanced cardiac CT's aortic root, LV and LA are ≥ {:.0} \
             mm)",
            p.min_hu,
            p.max_hu,
            2.0 * ev.widest_radius_mm,
            2.0 * p.min_radius_mm
        ));
    } else {
        if ev.region_ml < p.min_volume_ml {
            ev.missing.push(format!(
                "the widest contrast-bright region holds {:.0} ml (a contrast-filled LV, LA and \
                 aortic root hold ≥ {:.0} ml)",
                ev.region_ml, p.min_volume_ml
            ));
        }
        if ev.core_median_hu < p.min_core_hu {
            ev.missing.push(format!(
                "the widest bright region's median is {:.0} HU (opacified blood in a cardiac \
                 CTA is ≥ {:.0} HU)",
                ev.core_median_hu, p.min_core_hu
            ));
        }
    }
    ev.passed = ev.missing.is_empty();
    Ok(ev)
}

/// The 6-connected component of `mask` containing `seed`: its voxel count and the HU of its
/// core voxels (squared distance ≥ 4, i.e. ≥ 2 voxels from the nearest outside voxel).
fn region(
    mask: &[bool],
    d2: &[f64],
    hu: &[f32],
    dims: [usize; 3],
    seed: usize,
) -> (usize, Vec<f64>) {
    let mut seen = vec![false; mask.len()];
    let mut stack = vec![seed];
    seen[seed] = true;
    let (mut n, mut core) = (0usize, Vec::new());
    while let Some(c) = stack.pop() {
        n += 1;
        if d2[c] >= 4.0 {
            core.push(hu[c] as f64);
        }
        for_each_neighbour6(c, dims, |q| {
            if mask[q] && !seen[q] {
                seen[q] = true;
                stack.push(q);
            }
        });
    }
    (n, core)
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_unstable_by(f64::total_cmp);
    v[v.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force squared distance to the nearest outside voxel (outside the lattice counts).
    fn brute(mask: &[bool], dims: [usize; 3]) -> Vec<f64> {
        let [nx, ny, nz] = dims;
        let mut out = vec![0.0; mask.len()];
        for k in 0..nz as i64 {
            for j in 0..ny as i64 {
                for i in 0..nx as i64 {
                    let c = i as usize + nx * (j as usize + ny * k as usize);
                    if !mask[c] {
                        continue;
                    }
                    let mut best = f64::INFINITY;
                    for kk in -1..=nz as i64 {
                        for jj in -1..=ny as i64 {
                            for ii in -1..=nx as i64 {
                                let inside = (0..nx as i64).contains(&ii)
                                    && (0..ny as i64).contains(&jj)
                                    && (0..nz as i64).contains(&kk);
                                if inside
                                    && mask[ii as usize + nx * (jj as usize + ny * kk as usize)]
                                {
                                    continue;
                                }
                                let d =
                                    ((ii - i).pow(2) + (jj - j).pow(2) + (kk - k).pow(2)) as f64;
                                best = best.min(d);
                            }
                        }
                    }
                    out[c] = best;
                }
            }
        }
        out
    }

    #[test]
    fn edt_matches_brute_force() {
        let dims = [9, 7, 8];
        // A pseudo-random mask (LCG), dense enough to have interior voxels.
        let mut s = 12345u64;
        let mask: Vec<bool> = (0..dims[0] * dims[1] * dims[2])
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 33) % 10 < 8
            })
            .collect();
        assert_eq!(squared_edt(&mask, dims), brute(&mask, dims));
    }
}
