//! The geometric head of the DeepCarve heart net in plain Rust (no burn types): control-point
//! resampling of the logits, the discrete B-spline velocity field, scaling and squaring, and
//! sampling the final field at template vertices.
//!
//! This is the inference path: it runs on `Vec<f32>` after the U-Net, parallel with rayon. The
//! differentiable twin used for training lives in [`crate::field_tensor`]; a test checks that
//! both agree.
//!
//! # Shapes
//! A field is `[3, N, N, N]` in C order (`index = ((c·N + d)·N + h)·N + w`), the network's
//! `[C, D, H, W]` layout. Control points are `[3, M, M, M]` with `M = BsplineGrid::cp`.
//!
//! # Units and channels (the reference implementation's `Diffeomorphic`, `airlab_transforms.py`)
//! Displacements are in **normalised units**: 1 unit = `(N − 1)/2` voxels (63.5 at 128³).
//! Channel 0 is the displacement along W (array axis 2), channel 1 along H (axis 1), channel 2
//! along D (axis 0): the `grid_sample` (x, y, z) convention of the reference.
//!
//! # Conventions reproduced on purpose
//! - Control point `j` samples the logits at voxel `(N − 1)·j/(M − 1)` (align-corners grid) but
//!   its B-spline basis is centred on voxel `σ·j − start` (`3j − 2` at 128³, `3j − 3` at 64³;
//!   `conv_transpose3d` in `airlab_transforms.py`). The trained weights depend on this mismatch.
//! - Sampling is trilinear with zero padding: every corner outside `[0, N − 1]` counts as 0
//!   with unchanged weights (`Tri0`: PyTorch `grid_sample`, `padding_mode="zeros"`,
//!   `align_corners=True`).

use rayon::prelude::*;

/// Default number of scaling-and-squaring steps (`Diffeomorphic(scaling=10)`).
pub const SCALING_STEPS: u32 = 10;

/// Geometry of the B-spline control-point lattice for an `N³` grid (the reference's
/// `_KernelTransformation._initialize`).
#[derive(Clone, Debug, PartialEq)]
pub struct BsplineGrid {
    /// Grid size per axis, `N`.
    pub n: usize,
    /// Control-point spacing (transposed-convolution stride), voxels.
    pub sigma: usize,
    /// Number of box-filter passes.
    pub order: usize,
    /// Control points per axis: `⌈N/σ⌉ + 2` (45 at 128³, 24 at 64³).
    pub cp: usize,
    /// 1-D kernel: `box^(order+1) / σ^order`, `σ(order+1) − order` taps (9 taps, sum 3, at σ 3).
    pub taps: Vec<f32>,
    /// Transposed-convolution padding, `(taps − 1)/2`.
    pub pad: usize,
    /// First kept index of the transposed-convolution output (`σ + crop_start`).
    pub start: usize,
}

impl BsplineGrid {
    /// The lattice for an `n³` grid with the given stride and order.
    ///
    /// # Panics
    /// Panics if `sigma == 0`, `n < 2`, or the crop would start before the output (never for
    /// the sizes the reference supports).
    pub fn new(n: usize, sigma: usize, order: usize) -> BsplineGrid {
        assert!(
            sigma >= 1 && n >= 2,
            "bad B-spline grid n={n} sigma={sigma}"
        );
        let cp_inner = n.div_ceil(sigma);
        let inner = (sigma * cp_inner) as i64 - (sigma as i64 - 1);
        let diff = inner - n as i64;
        let sgn = diff.signum();
        let floor_half = (diff.abs() / 2) * sgn;
        // numpy remainder takes the sign of the divisor: (−1) mod 2 = 1.
        let crop_start = floor_half + diff.rem_euclid(2) * sgn;
        let start = sigma as i64 + crop_start;
        assert!(start >= 0, "B-spline crop starts before the output");
        let taps = kernel_1d(sigma, order);
        BsplineGrid {
            n,
            sigma,
            order,
            cp: cp_inner + 2,
            pad: (taps.len() - 1) / 2,
            taps,
            start: start as usize,
        }
    }

    /// The reference lattice: σ = 3, order 3.
    pub fn reference(n: usize) -> BsplineGrid {
        BsplineGrid::new(n, 3, 3)
    }

    /// Control-point resampling matrix `R[j][o]` (`cp × n`, row-major): control point `j`
    /// is the logits trilinearly sampled at voxel `(n − 1)·j/(cp − 1)` per axis.
    ///
    /// The position is computed the way `affine_grid` + `grid_sample(align_corners=True)`
    /// compute it in float32: `g = linspace(−1, 1, cp)[j]`, `p = (g + 1)/2 · (n − 1)`.
    pub fn resample_matrix(&self) -> Vec<f32> {
        let (m, n) = (self.cp, self.n);
        let mut r = vec![0f32; m * n];
        for j in 0..m {
            let g = linspace_f32(m, j);
            let p = (g + 1.0) / 2.0 * (n as f32 - 1.0);
            let p0 = p.floor();
            let w1 = p - p0;
            let i0 = p0 as i64;
            for (i, w) in [(i0, 1.0 - w1), (i0 + 1, w1)] {
                if (0..n as i64).contains(&i) {
                    r[j * n + i as usize] += w;
                }
            }
        }
        r
    }

    /// Velocity basis matrix `W[o][i]` (`n × cp`, row-major): `taps[o + start + pad − σ·i]`
    /// where that index is a tap, else 0. The separable form of the reference's
    /// `conv_transpose3d(cp, K, stride=σ, padding=pad, groups=3)` followed by its crop.
    pub fn basis_matrix(&self) -> Vec<f32> {
        let (m, n) = (self.cp, self.n);
        let mut w = vec![0f32; n * m];
        for o in 0..n {
            for i in 0..m {
                let t = (o + self.start + self.pad) as i64 - (self.sigma * i) as i64;
                if t >= 0 && (t as usize) < self.taps.len() {
                    w[o * m + i] = self.taps[t as usize];
                }
            }
        }
        w
    }

    /// Control points from logits: `[3, N³]` → `[3, M³]` (align-corners trilinear resampling).
    pub fn control_points(&self, logits: &[f32]) -> Vec<f32> {
        let r = self.resample_matrix();
        separable(logits, self.n, self.cp, &r)
    }

    /// Dense velocity from control points: `[3, M³]` → `[3, N³]` (the reference's grouped
    /// `conv_transpose3d` with the B-spline kernel, stride σ, then the crop to `N`).
    pub fn velocity(&self, cp: &[f32]) -> Vec<f32> {
        let w = self.basis_matrix();
        separable(cp, self.cp, self.n, &w)
    }
}

/// `torch.linspace(−1, 1, m)[j]` in float32 (torch fills the first half from the start and the
/// second half from the end).
fn linspace_f32(m: usize, j: usize) -> f32 {
    if m == 1 {
        return -1.0;
    }
    let step = 2.0f32 / (m as f32 - 1.0);
    let half = m / 2;
    if j < half {
        -1.0 + step * j as f32
    } else {
        1.0 - step * (m - 1 - j) as f32
    }
}

/// The reference's `bspline_kernel_3d` along one axis: start with `σ` ones, convolve `order`
/// times with `σ` ones (full convolution) and divide by `σ` each time (the 3-D code divides
/// the product kernel by `σ³`).
pub fn kernel_1d(sigma: usize, order: usize) -> Vec<f32> {
    let ones = vec![1f64; sigma];
    let mut k = ones.clone();
    for _ in 0..order {
        let mut out = vec![0f64; k.len() + sigma - 1];
        for (i, a) in k.iter().enumerate() {
            for (j, b) in ones.iter().enumerate() {
                out[i + j] += a * b;
            }
        }
        k = out.into_iter().map(|v| v / sigma as f64).collect();
    }
    k.into_iter().map(|v| v as f32).collect()
}

/// Applies the `out × inp` matrix `m` along each spatial axis of a `[3, inp³]` field.
fn separable(x: &[f32], inp: usize, out: usize, m: &[f32]) -> Vec<f32> {
    assert_eq!(x.len(), 3 * inp * inp * inp, "field has the wrong size");
    assert_eq!(m.len(), out * inp);
    // Sparse rows: (start, weights) per output index.
    let rows: Vec<(usize, Vec<f32>)> = (0..out)
        .map(|o| {
            let row = &m[o * inp..(o + 1) * inp];
            let first = row.iter().position(|&v| v != 0.0).unwrap_or(0);
            let last = row.iter().rposition(|&v| v != 0.0).unwrap_or(0);
            (first, row[first..=last.max(first)].to_vec())
        })
        .collect();
    // Along W: [3, inp, inp, inp] → [3, inp, inp, out].
    let mut a = vec![0f32; 3 * inp * inp * out];
    a.par_chunks_mut(out)
        .zip(x.par_chunks(inp))
        .for_each(|(dst, src)| {
            for (o, (s, w)) in rows.iter().enumerate() {
                dst[o] = w.iter().zip(&src[*s..]).map(|(w, v)| w * v).sum();
            }
        });
    // Along H: [3, inp, inp, out] → [3, inp, out, out].
    let mut b = vec![0f32; 3 * inp * out * out];
    b.par_chunks_mut(out * out)
        .zip(a.par_chunks(inp * out))
        .for_each(|(dst, src)| {
            for (o, (s, w)) in rows.iter().enumerate() {
                let d = &mut dst[o * out..(o + 1) * out];
                for (k, wk) in w.iter().enumerate() {
                    let srow = &src[(s + k) * out..(s + k + 1) * out];
                    for (dv, sv) in d.iter_mut().zip(srow) {
                        *dv += wk * sv;
                    }
                }
            }
        });
    drop(a);
    // Along D: [3, inp, out, out] → [3, out, out, out].
    let plane = out * out;
    let mut c = vec![0f32; 3 * out * plane];
    c.par_chunks_mut(plane).enumerate().for_each(|(idx, dst)| {
        let (ch, o) = (idx / out, idx % out);
        let (s, w) = &rows[o];
        for (k, wk) in w.iter().enumerate() {
            let src = &b[(ch * inp + s + k) * plane..(ch * inp + s + k + 1) * plane];
            for (dv, sv) in dst.iter_mut().zip(src) {
                *dv += wk * sv;
            }
        }
    });
    c
}

/// Trilinear sample with zero padding (`grid_sample(…, align_corners=True,
/// padding_mode="zeros")`) of an interleaved field `f[(d·N + h)·N + w] = [c0, c1, c2]` at
/// continuous voxel index `(z, y, x)` = (D, H, W). Corner order and weights as in PyTorch's
/// CPU kernel.
#[inline]
fn tri0_interleaved(f: &[[f32; 3]], n: usize, z: f32, y: f32, x: f32) -> [f32; 3] {
    let x0 = x.floor();
    let y0 = y.floor();
    let z0 = z.floor();
    let (fx, fy, fz) = (x - x0, y - y0, z - z0);
    let (gx, gy, gz) = (1.0 - fx, 1.0 - fy, 1.0 - fz);
    let (xi, yi, zi) = (x0 as i64, y0 as i64, z0 as i64);
    let n_i = n as i64;
    let mut out = [0f32; 3];
    for (dz, wz) in [(0, gz), (1, fz)] {
        let zz = zi + dz;
        if !(0..n_i).contains(&zz) {
            continue;
        }
        for (dy, wy) in [(0, gy), (1, fy)] {
            let yy = yi + dy;
            if !(0..n_i).contains(&yy) {
                continue;
            }
            for (dx, wx) in [(0, gx), (1, fx)] {
                let xx = xi + dx;
                if !(0..n_i).contains(&xx) {
                    continue;
                }
                let w = wx * wy * wz;
                let v = &f[((zz * n_i + yy) * n_i + xx) as usize];
                out[0] += v[0] * w;
                out[1] += v[1] * w;
                out[2] += v[2] * w;
            }
        }
    }
    out
}

fn to_interleaved(field: &[f32], n3: usize) -> Vec<[f32; 3]> {
    (0..n3)
        .into_par_iter()
        .map(|i| [field[i], field[n3 + i], field[2 * n3 + i]])
        .collect()
}

fn from_interleaved(f: &[[f32; 3]]) -> Vec<f32> {
    let n3 = f.len();
    let mut out = vec![0f32; 3 * n3];
    let (a, rest) = out.split_at_mut(n3);
    let (b, c) = rest.split_at_mut(n3);
    a.par_iter_mut()
        .zip(b.par_iter_mut())
        .zip(c.par_iter_mut())
        .zip(f.par_iter())
        .for_each(|(((a, b), c), v)| {
            *a = v[0];
            *b = v[1];
            *c = v[2];
        });
    out
}

/// Scaling and squaring (`Diffeomorphic`): `u ← v / 2^steps`, then `steps` times
/// `u ← u + Tri0(u, id + u)`, in normalised units. Input and output `[3, N³]`.
pub fn scaling_and_squaring(velocity: &[f32], n: usize, steps: u32) -> Vec<f32> {
    let n3 = n * n * n;
    assert_eq!(velocity.len(), 3 * n3, "velocity has the wrong size");
    let scale = 1.0 / (1u64 << steps) as f32;
    let mut u: Vec<[f32; 3]> = to_interleaved(velocity, n3)
        .into_par_iter()
        .map(|v| [v[0] * scale, v[1] * scale, v[2] * scale])
        .collect();
    // The identity grid G of `compute_grid`: linspace(−1, 1, N) per axis.
    let g: Vec<f32> = (0..n).map(|i| linspace_f32(n, i)).collect();
    let half = (n as f32 - 1.0) / 2.0;
    let mut next = vec![[0f32; 3]; n3];
    for _ in 0..steps {
        next.par_chunks_mut(n).enumerate().for_each(|(row, dst)| {
            let (d, h) = (row / n, row % n);
            for (w, out) in dst.iter_mut().enumerate() {
                let cur = u[row * n + w];
                // Unnormalise as grid_sample does: ((g + 1)/2)·(N − 1).
                let x = ((g[w] + cur[0]) + 1.0) * half;
                let y = ((g[h] + cur[1]) + 1.0) * half;
                let z = ((g[d] + cur[2]) + 1.0) * half;
                let s = tri0_interleaved(&u, n, z, y, x);
                *out = [cur[0] + s[0], cur[1] + s[1], cur[2] + s[2]];
            }
        });
        std::mem::swap(&mut u, &mut next);
    }
    from_interleaved(&u)
}

/// Samples the final displacement at crop-voxel positions and returns the displacement in **voxels
/// per array axis** (`interpolate_rescale_field_torch`): `d[a] = (N − 1)/2 · Tri0(u_{2−a}, v)`.
///
/// `verts[i] = (v0, v1, v2)` are continuous voxel indices along array axes 0, 1, 2 (D, H, W);
/// positions are handled in f64 (the reference computes them in float32).
pub fn displacement_at(field: &[f32], n: usize, verts: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let n3 = n * n * n;
    assert_eq!(field.len(), 3 * n3, "field has the wrong size");
    let f = to_interleaved(field, n3);
    let half = (n as f64 - 1.0) / 2.0;
    verts
        .par_iter()
        .map(|v| {
            let s = tri0_f64(&f, n, v[0], v[1], v[2]);
            // Channel 2 moves axis 0 (D), channel 1 axis 1 (H), channel 0 axis 2 (W).
            [half * s[2], half * s[1], half * s[0]]
        })
        .collect()
}

/// [`tri0_interleaved`] with f64 positions and accumulation.
fn tri0_f64(f: &[[f32; 3]], n: usize, z: f64, y: f64, x: f64) -> [f64; 3] {
    let (x0, y0, z0) = (x.floor(), y.floor(), z.floor());
    let (fx, fy, fz) = (x - x0, y - y0, z - z0);
    let n_i = n as i64;
    let (xi, yi, zi) = (x0 as i64, y0 as i64, z0 as i64);
    let mut out = [0f64; 3];
    for (dz, wz) in [(0, 1.0 - fz), (1, fz)] {
        let zz = zi + dz;
        if !(0..n_i).contains(&zz) {
            continue;
        }
        for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
            let yy = yi + dy;
            if !(0..n_i).contains(&yy) {
                continue;
            }
            for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                let xx = xi + dx;
                if !(0..n_i).contains(&xx) {
                    continue;
                }
                let w = wx * wy * wz;
                let v = &f[((zz * n_i + yy) * n_i + xx) as usize];
                for c in 0..3 {
                    out[c] += v[c] as f64 * w;
                }
            }
        }
    }
    out
}

/// The whole geometric head: logits `[3, N³]` → (control points `[3, M³]`, final displacement
/// `[3, N³]`).
pub fn logits_to_field(logits: &[f32], grid: &BsplineGrid, steps: u32) -> (Vec<f32>, Vec<f32>) {
    let cp = grid.control_points(logits);
    let v = grid.velocity(&cp);
    let u = scaling_and_squaring(&v, grid.n, steps);
    (cp, u)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_matches_reference_taps() {
        let k = kernel_1d(3, 3);
        let want = [1., 4., 10., 16., 19., 16., 10., 4., 1.].map(|v: f32| v / 27.0);
        assert_eq!(k.len(), 9);
        for (a, b) in k.iter().zip(want) {
            assert!((a - b).abs() < 1e-7, "{k:?}");
        }
        assert_eq!(kernel_1d(12, 3).len(), 45);
        assert_eq!(kernel_1d(1, 3), vec![1.0]);
    }

    #[test]
    fn grid_geometry_matches_reference_table() {
        // (N, σ) → cp, pad, kept start, worked out from the reference's B-spline transform
        // (`_KernelTransformation._initialize`, `airlab_transforms.py`).
        for (n, s, cp, pad, start) in [
            (128, 3, 45, 4, 2),
            (64, 3, 24, 4, 3),
            (64, 12, 8, 22, 10),
            (128, 12, 13, 22, 8),
        ] {
            let g = BsplineGrid::new(n, s, 3);
            assert_eq!((g.cp, g.pad, g.start), (cp, pad, start), "N={n} σ={s}");
            let len = (g.cp - 1) * s + g.taps.len() - 2 * g.pad;
            assert!(g.start + n <= len, "N={n} σ={s}: crop past the end");
        }
    }

    #[test]
    fn basis_is_centred_on_3i_minus_2_at_128() {
        let g = BsplineGrid::reference(128);
        let w = g.basis_matrix();
        // Control point 1: centre tap (19/27) on voxel 1; control point 43 on voxel 127.
        assert!((w[g.cp + 1] - 19.0 / 27.0).abs() < 1e-7);
        assert!((w[127 * g.cp + 43] - 19.0 / 27.0).abs() < 1e-7);
        // Partition of unity: each row sums to 1.
        for o in 0..128 {
            let s: f32 = w[o * g.cp..(o + 1) * g.cp].iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "row {o}: {s}");
        }
        let g64 = BsplineGrid::reference(64);
        let w = g64.basis_matrix();
        assert!(
            (w[3 * g64.cp + 2] - 19.0 / 27.0).abs() < 1e-7,
            "64³: centre 3i − 3"
        );
    }

    #[test]
    fn control_points_sample_align_corners_positions() {
        let g = BsplineGrid::reference(128);
        let r = g.resample_matrix();
        // cp 44 samples voxel 127 exactly, cp 0 voxel 0, cp 22 voxel 63.5.
        assert!((r[44 * 128 + 127] - 1.0).abs() < 1e-6);
        assert!((r[0] - 1.0).abs() < 1e-6);
        assert!((r[22 * 128 + 63] - 0.5).abs() < 1e-5 && (r[22 * 128 + 64] - 0.5).abs() < 1e-5);
    }

    #[test]
    fn constant_control_points_give_constant_field() {
        let g = BsplineGrid::reference(64);
        let m3 = g.cp.pow(3);
        let mut cp = vec![0f32; 3 * m3];
        cp[..m3].fill(0.25);
        cp[2 * m3..].fill(-0.5);
        let v = g.velocity(&cp);
        let n3 = 64usize.pow(3);
        assert!(v[..n3].iter().all(|x| (x - 0.25).abs() < 1e-5));
        assert!(v[n3..2 * n3].iter().all(|x| x.abs() < 1e-7));
        assert!(v[2 * n3..].iter().all(|x| (x + 0.5).abs() < 1e-5));
    }

    #[test]
    fn zero_velocity_is_identity_and_translation_composes() {
        let n = 16;
        let n3 = n * n * n;
        let u = scaling_and_squaring(&vec![0.0; 3 * n3], n, 10);
        assert!(u.iter().all(|&x| x == 0.0));
        // A small constant velocity stays (nearly) constant away from the border.
        let mut v = vec![0f32; 3 * n3];
        v[..n3].fill(0.01);
        let u = scaling_and_squaring(&v, n, 10);
        let c = (8 * n + 8) * n + 8;
        assert!((u[c] - 0.01).abs() < 1e-6, "{}", u[c]);
    }

    #[test]
    fn displacement_maps_channels_to_axes() {
        let n = 8;
        let n3 = n * n * n;
        let mut f = vec![0f32; 3 * n3];
        f[..n3].fill(0.1); // channel 0 = W = axis 2
        f[2 * n3..].fill(-0.2); // channel 2 = D = axis 0
        let d = displacement_at(&f, n, &[[3.5, 2.25, 4.0]]);
        let half = 3.5;
        assert!((d[0][0] + 0.2 * half).abs() < 1e-6);
        assert!(d[0][1].abs() < 1e-9);
        assert!((d[0][2] - 0.1 * half).abs() < 1e-6);
        // Outside the grid by more than a voxel: zero.
        let d = displacement_at(&f, n, &[[-1.5, 0.0, 0.0]]);
        assert_eq!(d[0], [0.0; 3]);
    }

    #[test]
    fn tri0_counts_outside_corners_as_zero() {
        let n = 4;
        let f = vec![[1f32, 1.0, 1.0]; n * n * n];
        // Half a voxel past the last index along W: half the weight remains.
        let s = tri0_interleaved(&f, n, 1.0, 1.0, 3.5);
        assert!((s[0] - 0.5).abs() < 1e-7);
        let s = tri0_interleaved(&f, n, -0.25, 1.0, 1.0);
        assert!((s[1] - 0.75).abs() < 1e-7);
    }
}
