//! World-aligned lattices and trilinear resampling onto them: what the crop, the locators and
//! the contrast check share.

use rayon::prelude::*;

use crate::affine::Affine;
use crate::error::CropError;
use crate::read::Volume;

/// Trilinear resampling of `vol` onto any grid: target voxel `t` takes the source value at
/// world point `target · t`. Target data in NIfTI order (`i` fastest).
pub fn resample(
    vol: &Volume,
    target: &Affine,
    dims: [usize; 3],
    fill_hu: f32,
) -> Result<Vec<f32>, CropError> {
    Ok(resample_counting(vol, target, dims, fill_hu)?.0)
}

pub(crate) fn resample_counting(
    vol: &Volume,
    target: &Affine,
    dims: [usize; 3],
    fill: f32,
) -> Result<(Vec<f32>, usize), CropError> {
    let inv = vol.affine.inverse().ok_or(CropError::SingularSource)?;
    let expected = vol.dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if expected != Some(vol.data.len()) || vol.data.is_empty() {
        return Err(CropError::BadVolume {
            reason: format!("dims {:?} do not match {} values", vol.dims, vol.data.len()),
        });
    }
    let n = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|&n| n > 0);
    let Some(n) = n else {
        return Err(CropError::BadParam {
            field: "dims",
            value: format!("{dims:?}"),
            reason: "empty or overflowing grid",
        });
    };
    // Target voxel → source voxel: affine, so each row is a start point plus i × a fixed step.
    let m = inv.then_after(target);
    let step = m.apply_vector([1.0, 0.0, 0.0]);
    let src = Sampler::new(vol, fill);
    let [nx, ny, _] = dims;
    let mut out = vec![0f32; n];
    let outside: usize = out
        .par_chunks_mut(nx * ny)
        .enumerate()
        .map(|(k, slab)| {
            let mut outside = 0;
            for (j, row) in slab.chunks_mut(nx).enumerate() {
                let base = m.apply([0.0, j as f64, k as f64]);
                for (i, o) in row.iter_mut().enumerate() {
                    let fi = i as f64;
                    let s = [
                        base[0] + step[0] * fi,
                        base[1] + step[1] * fi,
                        base[2] + step[2] * fi,
                    ];
                    let (v, inside) = src.sample(s);
                    *o = v;
                    outside += usize::from(!inside);
                }
            }
            outside
        })
        .sum();
    Ok((out, outside))
}

struct Sampler<'a> {
    data: &'a [f32],
    n: [isize; 3],
    lim: [f64; 3],
    sx: isize,
    sy: isize,
    fill: f32,
}

impl<'a> Sampler<'a> {
    fn new(vol: &'a Volume, fill: f32) -> Self {
        let n = [
            vol.dims[0] as isize,
            vol.dims[1] as isize,
            vol.dims[2] as isize,
        ];
        Sampler {
            data: &vol.data,
            n,
            lim: [n[0] as f64 - 1.0, n[1] as f64 - 1.0, n[2] as f64 - 1.0],
            sx: n[0],
            sy: n[0] * n[1],
            fill,
        }
    }

    #[inline]
    fn at(&self, x: isize, y: isize, z: isize) -> f32 {
        if x < 0 || y < 0 || z < 0 || x >= self.n[0] || y >= self.n[1] || z >= self.n[2] {
            return self.fill;
        }
        // In range by the test above.
        self.data
            .get((x + self.sx * y + self.sy * z) as usize)
            .copied()
            .unwrap_or(self.fill)
    }

    /// Trilinear value at source voxel coordinate `s`, and whether `s` is inside the scan.
    #[inline]
    fn sample(&self, s: [f64; 3]) -> (f32, bool) {
        let [x, y, z] = s;
        // Entirely outside: every neighbour is fill (also catches NaN).
        if !(x > -1.0
            && y > -1.0
            && z > -1.0
            && x < self.n[0] as f64
            && y < self.n[1] as f64
            && z < self.n[2] as f64)
        {
            return (self.fill, false);
        }
        let inside = x >= 0.0
            && y >= 0.0
            && z >= 0.0
            && x <= self.lim[0]
            && y <= self.lim[1]
            && z <= self.lim[2];
        let (ix, iy, iz) = (floor(x), floor(y), floor(z));
        let (tx, ty, tz) = (
            (x - ix as f64) as f32,
            (y - iy as f64) as f32,
            (z - iz as f64) as f32,
        );
        let (c000, c100, c010, c110, c001, c101, c011, c111);
        if ix >= 0
            && iy >= 0
            && iz >= 0
            && ix + 1 < self.n[0]
            && iy + 1 < self.n[1]
            && iz + 1 < self.n[2]
        {
            let b = (ix + self.sx * iy + self.sy * iz) as usize;
            let (sx, sy) = (self.sx as usize, self.sy as usize);
            // All eight indices are < len by the bounds test above.
            let d = self.data;
            let g = |o: usize| d.get(b + o).copied().unwrap_or(0.0);
            c000 = g(0);
            c100 = g(1);
            c010 = g(sx);
            c110 = g(sx + 1);
            c001 = g(sy);
            c101 = g(sy + 1);
            c011 = g(sy + sx);
            c111 = g(sy + sx + 1);
        } else {
            c000 = self.at(ix, iy, iz);
            c100 = self.at(ix + 1, iy, iz);
            c010 = self.at(ix, iy + 1, iz);
            c110 = self.at(ix + 1, iy + 1, iz);
            c001 = self.at(ix, iy, iz + 1);
            c101 = self.at(ix + 1, iy, iz + 1);
            c011 = self.at(ix, iy + 1, iz + 1);
            c111 = self.at(ix + 1, iy + 1, iz + 1);
        }
        let c00 = c000 + (c100 - c000) * tx;
        let c10 = c010 + (c110 - c010) * tx;
        let c01 = c001 + (c101 - c001) * tx;
        let c11 = c011 + (c111 - c011) * tx;
        let c0 = c00 + (c10 - c00) * ty;
        let c1 = c01 + (c11 - c01) * ty;
        (c0 + (c1 - c0) * tz, inside)
    }
}

/// `x.floor() as isize` for |x| well inside isize range. `f64::floor` is a libm call on the
/// x86-64 baseline (no SSE4.1 `roundsd`), which made it the hottest part of the resampler.
#[inline]
fn floor(x: f64) -> isize {
    let t = x as isize;
    if (t as f64) > x { t - 1 } else { t }
}

/// The lattice of spacing `h` anchored at the world origin (so every orientation of a file
/// samples the same points) whose voxel centres lie inside `vol`'s bounding box: grid → world
/// affine and dims (0 along an axis the box is thinner than `h`).
pub(crate) fn world_lattice(vol: &Volume, h: f64) -> (Affine, [usize; 3]) {
    let (lo, hi) = vol.world_bounds();
    let start = lo.map(|l| (l / h).ceil());
    let dims = [0, 1, 2].map(|a| ((hi[a] / h).floor() - start[a] + 1.0).max(0.0) as usize);
    (Affine::scale_translate([h; 3], start.map(|s| s * h)), dims)
}

/// Calls `f` with the index of each of the up to six face neighbours of voxel `c` on a grid of
/// `dims` (NIfTI order, `i` fastest) that lie inside the grid.
pub(crate) fn for_each_neighbour6(c: usize, dims: [usize; 3], mut f: impl FnMut(usize)) {
    let [nx, ny, nz] = dims;
    let (i, j, k) = (c % nx, (c / nx) % ny, c / (nx * ny));
    if i > 0 {
        f(c - 1);
    }
    if i + 1 < nx {
        f(c + 1);
    }
    if j > 0 {
        f(c - nx);
    }
    if j + 1 < ny {
        f(c + nx);
    }
    if k > 0 {
        f(c - nx * ny);
    }
    if k + 1 < nz {
        f(c + nx * ny);
    }
}
