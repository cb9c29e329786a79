//! Voxel grids (a box of a CT grid, optionally refined), binary morphology, connected
//! components, and voxelisation of tets and closed surfaces.
//!
//! # Frames
//! `affine` maps grid indices (i, j, k) to world RAS mm; voxel centres sit at integer indices.

use rayon::prelude::*;
use tavr_volume::affine::Affine;

use crate::geom::{P, tet_volume};

/// A regular grid.
#[derive(Debug, Clone)]
pub struct Grid {
    pub dims: [usize; 3],
    pub affine: Affine,
    pub inv: Affine,
    /// Voxel edge lengths (mm).
    pub spacing: [f64; 3],
}

impl Grid {
    pub fn new(dims: [usize; 3], affine: Affine) -> Option<Grid> {
        let inv = affine.inverse()?;
        Some(Grid {
            dims,
            spacing: affine.column_norms(),
            affine,
            inv,
        })
    }

    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    #[inline]
    pub fn ijk(&self, n: usize) -> [usize; 3] {
        [
            n % self.dims[0],
            (n / self.dims[0]) % self.dims[1],
            n / (self.dims[0] * self.dims[1]),
        ]
    }

    pub fn world(&self, ijk: [f64; 3]) -> P {
        self.affine.apply(ijk)
    }

    pub fn voxel(&self, x: P) -> P {
        self.inv.apply(x)
    }

    /// Sub-grid of CT indices `lo..=hi`, refined `r` times per axis: fine voxel `f` has CT index
    /// `lo + (f + 0.5) / r - 0.5`.
    pub fn refined_box(&self, lo: [usize; 3], hi: [usize; 3], r: usize) -> Grid {
        let r = r.max(1);
        let dims = [0, 1, 2].map(|a| (hi[a] - lo[a] + 1) * r);
        let s = 1.0 / r as f64;
        let off = [0, 1, 2].map(|a| lo[a] as f64 - 0.5 + 0.5 * s);
        let local = Affine::scale_translate([s; 3], off);
        let affine = self.affine.then_after(&local);
        Grid::new(dims, affine).unwrap_or_else(|| self.clone())
    }

    /// World voxel volume (mm³).
    pub fn voxel_volume(&self) -> f64 {
        self.affine.det3().abs()
    }
}

/// Squared distance (mm²) from every voxel to the nearest set voxel (exact Euclidean, the
/// Felzenszwalb–Huttenlocher separable transform, anisotropic spacing).
pub fn distance_sq(mask: &[bool], g: &Grid) -> Vec<f64> {
    let [nx, ny, nz] = g.dims;
    let big = 1e30;
    let mut d: Vec<f64> = mask.iter().map(|&m| if m { 0.0 } else { big }).collect();
    // Axis 0 (rows along i), in parallel over (j, k).
    let sp = g.spacing;
    d.par_chunks_mut(nx).for_each(|row| edt_1d(row, sp[0]));
    // Axis 1: gather columns per k-slab.
    d.par_chunks_mut(nx * ny).for_each(|slab| {
        let mut col = vec![0.0; ny];
        for i in 0..nx {
            for j in 0..ny {
                col[j] = slab[i + nx * j];
            }
            edt_1d(&mut col, sp[1]);
            for j in 0..ny {
                slab[i + nx * j] = col[j];
            }
        }
    });
    // Axis 2.
    let plane = nx * ny;
    let cols: Vec<Vec<f64>> = (0..plane)
        .into_par_iter()
        .map(|p| {
            let mut col: Vec<f64> = (0..nz).map(|k| d[p + plane * k]).collect();
            edt_1d(&mut col, sp[2]);
            col
        })
        .collect();
    for (p, col) in cols.into_iter().enumerate() {
        for (k, v) in col.into_iter().enumerate() {
            d[p + plane * k] = v;
        }
    }
    d
}

/// 1-D lower envelope of parabolas (Felzenszwalb & Huttenlocher 2012), in place; `h` = sample
/// spacing. Samples ≥ 1e29 count as unset.
fn edt_1d(f: &mut [f64], h: f64) {
    let src = f.to_vec();
    let pos = |q: usize| q as f64 * h;
    let mut v: Vec<usize> = Vec::new();
    let mut z: Vec<f64> = Vec::new(); // left boundary of each parabola of the envelope
    for q in 0..src.len() {
        if src[q] >= 1e29 {
            continue;
        }
        loop {
            let Some(&p) = v.last() else {
                v.push(q);
                z.push(f64::NEG_INFINITY);
                break;
            };
            let s = ((src[q] + pos(q) * pos(q)) - (src[p] + pos(p) * pos(p)))
                / (2.0 * (pos(q) - pos(p)));
            if s <= *z.last().unwrap_or(&f64::NEG_INFINITY) {
                v.pop();
                z.pop();
                continue;
            }
            v.push(q);
            z.push(s);
            break;
        }
    }
    if v.is_empty() {
        return;
    }
    let mut k = 0;
    for (q, out) in f.iter_mut().enumerate() {
        while k + 1 < v.len() && z[k + 1] < pos(q) {
            k += 1;
        }
        let dp = pos(q) - pos(v[k]);
        *out = dp * dp + src[v[k]];
    }
}

/// Voxels within `r` mm of the mask (Euclidean ball dilation).
pub fn dilate(mask: &[bool], g: &Grid, r: f64) -> Vec<bool> {
    let d = distance_sq(mask, g);
    let r2 = r * r + 1e-9;
    d.into_iter().map(|v| v <= r2).collect()
}

/// Morphological closing with a ball of radius `r` mm.
pub fn close(mask: &[bool], g: &Grid, r: f64) -> Vec<bool> {
    if r <= 0.0 {
        return mask.to_vec();
    }
    let dil = dilate(mask, g, r);
    let inv: Vec<bool> = dil.iter().map(|&b| !b).collect();
    let back = dilate(&inv, g, r);
    back.into_iter().map(|b| !b).collect()
}

/// The 26 neighbour offsets of a voxel.
pub(crate) const NEIGHBOURS_26: [[i64; 3]; 26] = {
    let mut n = [[0i64; 3]; 26];
    let mut c = 0;
    let mut k = -1;
    while k <= 1 {
        let mut j = -1;
        while j <= 1 {
            let mut i = -1;
            while i <= 1 {
                if !(i == 0 && j == 0 && k == 0) {
                    n[c] = [i, j, k];
                    c += 1;
                }
                i += 1;
            }
            j += 1;
        }
        k += 1;
    }
    n
};

/// 26-connected components of the set voxels: (label per voxel, 0 = background; sizes, index
/// `label - 1`).
pub fn components(mask: &[bool], g: &Grid) -> (Vec<u32>, Vec<usize>) {
    components_by(mask, g, &NEIGHBOURS_26)
}

/// Connected components of the set voxels in the connectivity of [`crate::march::march`]:
/// voxels joined by an edge of its Freudenthal split (the 6 face neighbours, the face diagonals
/// and the body diagonal along +(1,1,1), each both ways: 14 neighbours). Two voxels that meet
/// only across another diagonal get separate surface sheets, so after [`fill_cavities`] each
/// component is bounded by exactly one closed sheet of the marching surface.
pub fn marching_components(mask: &[bool], g: &Grid) -> (Vec<u32>, Vec<usize>) {
    let mut nb = Vec::with_capacity(14);
    for d in 1..8i64 {
        let o = [d & 1, (d >> 1) & 1, (d >> 2) & 1];
        nb.push(o);
        nb.push(o.map(|x| -x));
    }
    components_by(mask, g, &nb)
}

/// Connected components of the set voxels, `offsets` being the neighbourhood: (label per
/// voxel, 0 = background; sizes, index `label - 1`).
fn components_by(mask: &[bool], g: &Grid, offsets: &[[i64; 3]]) -> (Vec<u32>, Vec<usize>) {
    let [nx, ny, nz] = g.dims;
    let mut label = vec![0u32; mask.len()];
    let mut sizes = Vec::new();
    let mut stack = Vec::new();
    for s in 0..mask.len() {
        if !mask[s] || label[s] != 0 {
            continue;
        }
        let l = sizes.len() as u32 + 1;
        label[s] = l;
        stack.push(s);
        let mut size = 0;
        while let Some(n) = stack.pop() {
            size += 1;
            let [i, j, k] = g.ijk(n);
            for &[di, dj, dk] in offsets {
                let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                if a < 0 || b < 0 || c < 0 || a >= nx as i64 || b >= ny as i64 || c >= nz as i64 {
                    continue;
                }
                let m = g.idx(a as usize, b as usize, c as usize);
                if mask[m] && label[m] == 0 {
                    label[m] = l;
                    stack.push(m);
                }
            }
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// Fills background voxels not 6-connected to the grid border (cavities).
pub fn fill_cavities(mask: &mut [bool], g: &Grid) {
    let [nx, ny, nz] = g.dims;
    let mut outside = vec![false; mask.len()];
    let mut stack = Vec::new();
    for n in 0..mask.len() {
        let [i, j, k] = g.ijk(n);
        if (i == 0 || j == 0 || k == 0 || i == nx - 1 || j == ny - 1 || k == nz - 1) && !mask[n] {
            outside[n] = true;
            stack.push(n);
        }
    }
    while let Some(n) = stack.pop() {
        let [i, j, k] = g.ijk(n);
        let nb = [
            (i > 0).then(|| n - 1),
            (i + 1 < nx).then(|| n + 1),
            (j > 0).then(|| n - nx),
            (j + 1 < ny).then(|| n + nx),
            (k > 0).then(|| n - nx * ny),
            (k + 1 < nz).then(|| n + nx * ny),
        ];
        for m in nb.into_iter().flatten() {
            if !mask[m] && !outside[m] {
                outside[m] = true;
                stack.push(m);
            }
        }
    }
    for (m, o) in mask.iter_mut().zip(outside) {
        if !o {
            *m = true;
        }
    }
}

/// Marks voxels whose centre lies inside (or on) any of the tets. Each tet is given by world
/// coordinates; tets outside the grid are skipped.
pub fn voxelise_tets(tets: &[[P; 4]], g: &Grid) -> Vec<bool> {
    let [nx, ny, nz] = g.dims;
    let plane = nx * ny;
    // Bucket tets by the k-slabs they touch, then fill slabs in parallel.
    let vox: Vec<[P; 4]> = tets.iter().map(|t| t.map(|p| g.voxel(p))).collect();
    let mut by_k: Vec<Vec<u32>> = vec![Vec::new(); nz];
    for (ti, v) in vox.iter().enumerate() {
        let lo = v
            .iter()
            .map(|p| p[2])
            .fold(f64::INFINITY, f64::min)
            .ceil()
            .max(0.0) as i64;
        let hi = v
            .iter()
            .map(|p| p[2])
            .fold(f64::NEG_INFINITY, f64::max)
            .floor()
            .min(nz as f64 - 1.0) as i64;
        for k in lo.max(0)..=hi {
            by_k[k as usize].push(ti as u32);
        }
    }
    let mut out = vec![false; g.len()];
    out.par_chunks_mut(plane).enumerate().for_each(|(k, slab)| {
        for &ti in &by_k[k] {
            let v = &vox[ti as usize];
            let vol = tet_volume(v[0], v[1], v[2], v[3]);
            if vol.abs() < 1e-15 {
                continue;
            }
            let lo = [0, 1].map(|a| {
                v.iter()
                    .map(|p| p[a])
                    .fold(f64::INFINITY, f64::min)
                    .ceil()
                    .max(0.0) as usize
            });
            let hi = [0, 1].map(|a| {
                v.iter()
                    .map(|p| p[a])
                    .fold(f64::NEG_INFINITY, f64::max)
                    .floor()
            });
            if hi[0] < 0.0 || hi[1] < 0.0 {
                continue;
            }
            let hi = [(hi[0] as usize).min(nx - 1), (hi[1] as usize).min(ny - 1)];
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if slab[i + nx * j] {
                        continue;
                    }
                    let p = [i as f64, j as f64, k as f64];
                    if inside_tet(p, v, vol) {
                        slab[i + nx * j] = true;
                    }
                }
            }
        }
    });
    out
}

#[inline]
pub(crate) fn inside_tet(p: P, v: &[P; 4], vol: f64) -> bool {
    let eps = -1e-9 * vol.abs();
    let s = vol.signum();
    s * tet_volume(p, v[1], v[2], v[3]) >= eps
        && s * tet_volume(v[0], p, v[2], v[3]) >= eps
        && s * tet_volume(v[0], v[1], p, v[3]) >= eps
        && s * tet_volume(v[0], v[1], v[2], p) >= eps
}

/// Marks voxels whose centre is inside a closed triangle surface (parity along +i rays).
pub fn voxelise_surface(points: &[P], tris: &[[u32; 3]], g: &Grid) -> Vec<bool> {
    let [nx, ny, nz] = g.dims;
    let vp: Vec<P> = points.iter().map(|&p| g.voxel(p)).collect();
    // Bucket triangles by (j, k) rows they may cross.
    let mut rows: std::collections::HashMap<(usize, usize), Vec<u32>> =
        std::collections::HashMap::new();
    for (ti, t) in tris.iter().enumerate() {
        let [a, b, c] = t.map(|i| vp[i as usize]);
        let lo = [1, 2].map(|x| a[x].min(b[x]).min(c[x]).ceil().max(0.0) as i64);
        let hi = [1, 2].map(|x| a[x].max(b[x]).max(c[x]).floor() as i64);
        for k in lo[1]..=hi[1].min(nz as i64 - 1) {
            for j in lo[0]..=hi[0].min(ny as i64 - 1) {
                rows.entry((j as usize, k as usize))
                    .or_default()
                    .push(ti as u32);
            }
        }
    }
    let mut out = vec![false; g.len()];
    for ((j, k), ts) in rows {
        // Intersections of the row (j, k) with triangles: solve in the (j, k) plane.
        let (y, z) = (j as f64 + 1e-7, k as f64 + 1.3e-7); // tiny offsets avoid edge double counts
        let mut xs: Vec<f64> = Vec::new();
        for &ti in &ts {
            let [a, b, c] = tris[ti as usize].map(|i| vp[i as usize]);
            let d = (b[1] - a[1]) * (c[2] - a[2]) - (c[1] - a[1]) * (b[2] - a[2]);
            if d.abs() < 1e-15 {
                continue;
            }
            let u = ((y - a[1]) * (c[2] - a[2]) - (c[1] - a[1]) * (z - a[2])) / d;
            let v = ((b[1] - a[1]) * (z - a[2]) - (y - a[1]) * (b[2] - a[2])) / d;
            if u >= 0.0 && v >= 0.0 && u + v <= 1.0 {
                xs.push(a[0] + u * (b[0] - a[0]) + v * (c[0] - a[0]));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks(2) {
            if pair.len() < 2 {
                break;
            }
            let lo = pair[0].ceil().max(0.0) as usize;
            let hi = pair[1].floor();
            if hi < 0.0 {
                continue;
            }
            for i in lo..=(hi as usize).min(nx - 1) {
                out[g.idx(i, j, k)] = true;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, s: f64) -> Grid {
        Grid::new([n, n, n], Affine::scale_translate([s; 3], [0.0; 3])).expect("invertible")
    }

    #[test]
    fn distance_sq_works() {
        let g = grid(9, 0.5);
        let mut m = vec![false; g.len()];
        m[g.idx(4, 4, 4)] = true;
        let d = distance_sq(&m, &g);
        assert_eq!(d[g.idx(4, 4, 4)], 0.0);
        assert!((d[g.idx(6, 4, 4)] - 1.0).abs() < 1e-12);
        assert!((d[g.idx(5, 5, 5)] - 0.75).abs() < 1e-12);
        assert!((d[g.idx(0, 0, 0)] - 12.0).abs() < 1e-12);
        let ball = dilate(&m, &g, 1.0);
        assert_eq!(ball.iter().filter(|b| **b).count(), 33);
    }

    #[test]
    fn components_and_cavities_work() {
        let g = grid(8, 1.0);
        let mut m = vec![false; g.len()];
        for k in 1..6 {
            for j in 1..6 {
                for i in 1..6 {
                    m[g.idx(i, j, k)] = !(i == 3 && j == 3 && k == 3);
                }
            }
        }
        m[g.idx(7, 7, 7)] = true;
        let (_, sizes) = components(&m, &g);
        assert_eq!(sizes, vec![124, 1]);
        fill_cavities(&mut m, &g);
        assert!(m[g.idx(3, 3, 3)]);
    }

    #[test]
    fn voxelise_works() {
        let g = grid(10, 1.0);
        let c = tavr_tetgen_sys::cube([1.5; 3], [5.5; 3]);
        let inside = voxelise_surface(&c.points, &c.triangles, &g);
        assert_eq!(inside.iter().filter(|b| **b).count(), 64);
        // The same cube as 6 tets (Kuhn split).
        let p = |x: usize| c.points[x];
        let tets: Vec<[P; 4]> = [
            [0, 1, 3, 7],
            [0, 3, 2, 7],
            [0, 2, 6, 7],
            [0, 6, 4, 7],
            [0, 4, 5, 7],
            [0, 5, 1, 7],
        ]
        .iter()
        .map(|t| t.map(p))
        .collect();
        let v = voxelise_tets(&tets, &g);
        assert_eq!(v, inside);
    }
}
