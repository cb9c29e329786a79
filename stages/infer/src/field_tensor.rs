//! Differentiable twin of [`crate::field`] on burn tensors, for training through the geometric
//! head (issue 7): control points, B-spline velocity, scaling and squaring, and the vertex warp,
//! all with the same conventions (see [`crate::field`] for shapes, units and channels).
//!
//! burn 0.22 has no 3-D `grid_sample`, so [`grid_sample_3d`] is written from `floor`, `select`
//! and arithmetic: gradients flow to the sampled field (through `select`'s scatter-add) and to
//! the sample positions (through the trilinear weights; the integer corners are constants, as
//! in PyTorch). The separable resampling and B-spline steps are matrix products.

use burn::tensor::{Device, Tensor, TensorData};

use crate::field::BsplineGrid;

fn matrix(data: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(data, [rows, cols]), device)
}

/// Applies `m` (`out × in`) along each spatial axis of `[C, in, in, in]` → `[C, out, out, out]`.
fn separable(x: Tensor<4>, m: Tensor<2>) -> Tensor<4> {
    let [out, inp] = m.dims();
    let mt = m.transpose();
    let mut t = x;
    for _ in 0..3 {
        // Contract the last axis, then rotate it to the front of the spatial axes.
        let [c, a, b, l] = t.dims();
        debug_assert_eq!(l, inp);
        let y = t
            .reshape([c * a * b, inp])
            .matmul(mt.clone())
            .reshape([c, a, b, out]);
        t = y.permute([0, 3, 1, 2]);
    }
    t
}

/// Control points from logits: `[1, 3, N, N, N]` → `[1, 3, M, M, M]`.
pub fn control_points(logits: Tensor<5>, grid: &BsplineGrid) -> Tensor<5> {
    let [b, c, ..] = logits.dims();
    let device = logits.device();
    let r = matrix(grid.resample_matrix(), grid.cp, grid.n, &device);
    let x = logits.reshape([b * c, grid.n, grid.n, grid.n]);
    separable(x, r).reshape([b, c, grid.cp, grid.cp, grid.cp])
}

/// Dense velocity from control points: `[1, 3, M, M, M]` → `[1, 3, N, N, N]`.
pub fn velocity(cp: Tensor<5>, grid: &BsplineGrid) -> Tensor<5> {
    let [b, c, ..] = cp.dims();
    let device = cp.device();
    let w = matrix(grid.basis_matrix(), grid.n, grid.cp, &device);
    let x = cp.reshape([b * c, grid.cp, grid.cp, grid.cp]);
    separable(x, w).reshape([b, c, grid.n, grid.n, grid.n])
}

/// Trilinear sampling with zero padding of `f` (`[C, D, H, W]`) at continuous voxel indices
/// `pos` (`[P, 3]`, columns (d, h, w)) → `[C, P]`. Corners outside the grid count as 0 with
/// unchanged weights (`grid_sample(…, align_corners=True, padding_mode="zeros")`).
pub fn grid_sample_3d(f: Tensor<4>, pos: Tensor<2>) -> Tensor<2> {
    let [c, d, h, w] = f.dims();
    let [p, _] = pos.dims();
    let flat = f.reshape([c, d * h * w]);
    let z = pos.clone().narrow(1, 0, 1).reshape([p]);
    let y = pos.clone().narrow(1, 1, 1).reshape([p]);
    let x = pos.narrow(1, 2, 1).reshape([p]);
    let (z0, y0, x0) = (
        z.clone().floor().detach(),
        y.clone().floor().detach(),
        x.clone().floor().detach(),
    );
    let (fz, fy, fx) = (z - z0.clone(), y - y0.clone(), x - x0.clone());
    let mut out: Option<Tensor<2>> = None;
    for dz in [0.0, 1.0] {
        let zz = z0.clone().add_scalar(dz);
        let wz = if dz == 0.0 {
            fz.clone().neg().add_scalar(1.0)
        } else {
            fz.clone()
        };
        for dy in [0.0, 1.0] {
            let yy = y0.clone().add_scalar(dy);
            let wy = if dy == 0.0 {
                fy.clone().neg().add_scalar(1.0)
            } else {
                fy.clone()
            };
            for dx in [0.0, 1.0] {
                let xx = x0.clone().add_scalar(dx);
                let wx = if dx == 0.0 {
                    fx.clone().neg().add_scalar(1.0)
                } else {
                    fx.clone()
                };
                let inside = zz
                    .clone()
                    .greater_equal_elem(0.0)
                    .bool_and(zz.clone().lower_equal_elem((d - 1) as f64))
                    .bool_and(yy.clone().greater_equal_elem(0.0))
                    .bool_and(yy.clone().lower_equal_elem((h - 1) as f64))
                    .bool_and(xx.clone().greater_equal_elem(0.0))
                    .bool_and(xx.clone().lower_equal_elem((w - 1) as f64));
                let weight =
                    (wz.clone() * wy.clone() * wx).mask_fill(inside.clone().bool_not(), 0.0);
                let idx = (zz
                    .clone()
                    .clamp(0.0, (d - 1) as f64)
                    .mul_scalar((h * w) as f64)
                    + yy.clone().clamp(0.0, (h - 1) as f64).mul_scalar(w as f64)
                    + xx.clamp(0.0, (w - 1) as f64))
                .int();
                let v = flat.clone().select(1, idx) * weight.unsqueeze_dim::<2>(0);
                out = Some(match out {
                    None => v,
                    Some(o) => o + v,
                });
            }
        }
    }
    out.expect("eight corners")
}

/// Scaling and squaring on `[1, 3, N, N, N]` (normalised units, channel 0 = W).
pub fn scaling_and_squaring(velocity: Tensor<5>, steps: u32) -> Tensor<5> {
    let [b, c, d, h, w] = velocity.dims();
    assert!(
        b == 1 && c == 3 && d == h && h == w,
        "expects [1, 3, N, N, N]"
    );
    let n = d;
    let device = velocity.device();
    let half = (n as f64 - 1.0) / 2.0;
    let ids = identity_positions(n, &device); // [N³, 3] as (d, h, w) voxel indices
    let mut u = velocity
        .reshape([3, n, n, n])
        .div_scalar((1u64 << steps) as f64);
    for _ in 0..steps {
        // Sample position of voxel x: x + (N − 1)/2 · (u2, u1, u0).
        let flat = u.clone().reshape([3, n * n * n]);
        let shift = Tensor::cat(
            vec![
                flat.clone().narrow(0, 2, 1),
                flat.clone().narrow(0, 1, 1),
                flat.clone().narrow(0, 0, 1),
            ],
            0,
        )
        .transpose()
        .mul_scalar(half);
        let s = grid_sample_3d(u.clone(), ids.clone() + shift);
        u = (flat + s).reshape([3, n, n, n]);
    }
    u.reshape([1, 3, n, n, n])
}

fn identity_positions(n: usize, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(3 * n * n * n);
    for d in 0..n {
        for h in 0..n {
            for w in 0..n {
                v.extend([d as f32, h as f32, w as f32]);
            }
        }
    }
    matrix(v, n * n * n, 3, device)
}

/// Displacement in voxels per array axis at vertices `verts` (`[P, 3]`, crop voxel indices
/// (axis 0, 1, 2)) of the final field `u` (`[1, 3, N, N, N]`) → `[P, 3]`.
pub fn displacement_at(u: Tensor<5>, verts: Tensor<2>) -> Tensor<2> {
    let [_, _, n, ..] = u.dims();
    let half = (n as f64 - 1.0) / 2.0;
    let s = grid_sample_3d(u.reshape([3, n, n, n]), verts); // [3, P] in channel order (W, H, D)
    Tensor::cat(
        vec![
            s.clone().narrow(0, 2, 1),
            s.clone().narrow(0, 1, 1),
            s.narrow(0, 0, 1),
        ],
        0,
    )
    .transpose()
    .mul_scalar(half)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend;
    use crate::field;

    fn t5(v: Vec<f32>, s: [usize; 5], dev: &Device) -> Tensor<5> {
        Tensor::from_data(TensorData::new(v, s), dev)
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    fn smooth(n: usize, scale: f32) -> Vec<f32> {
        let mut v = Vec::with_capacity(3 * n * n * n);
        for c in 0..3 {
            for d in 0..n {
                for h in 0..n {
                    for w in 0..n {
                        let t = (c as f32 + 1.0) * 0.3 + d as f32 * 0.21 - h as f32 * 0.17
                            + w as f32 * 0.11;
                        v.push(scale * t.sin());
                    }
                }
            }
        }
        v
    }

    #[test]
    fn tensor_path_matches_plain_rust_path() {
        let dev = backend::device();
        let n = 16;
        let g = BsplineGrid::reference(n);
        let logits = smooth(n, 0.05);
        let (cp_r, u_r) = field::logits_to_field(&logits, &g, 10);
        let lt = t5(logits, [1, 3, n, n, n], &dev);
        let cp = control_points(lt, &g);
        let cp_v: Vec<f32> = cp.clone().into_data().try_to_vec::<f32>().expect("f32");
        assert!(max_diff(&cp_v, &cp_r) < 1e-6);
        let u = scaling_and_squaring(velocity(cp, &g), 10);
        let u_v: Vec<f32> = u.clone().into_data().try_to_vec::<f32>().expect("f32");
        assert!(max_diff(&u_v, &u_r) < 1e-5, "{}", max_diff(&u_v, &u_r));
        let verts = [[3.3, 7.9, 1.2], [0.0, 15.0, 8.5], [14.7, 2.2, 15.6]];
        let d_r = field::displacement_at(&u_r, n, &verts);
        let vt = Tensor::<2>::from_data(
            TensorData::new(
                verts
                    .iter()
                    .flatten()
                    .map(|&x| x as f32)
                    .collect::<Vec<_>>(),
                [3, 3],
            ),
            &dev,
        );
        let d: Vec<f32> = displacement_at(u, vt)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        for (i, dr) in d_r.iter().enumerate() {
            for a in 0..3 {
                assert!(
                    (d[i * 3 + a] as f64 - dr[a]).abs() < 1e-4,
                    "vertex {i} axis {a}"
                );
            }
        }
    }

    #[test]
    fn gradients_flow_through_the_sampler() {
        // d/dθ of Σ (S(f, p))² against a central finite difference, for the field values and
        // for the sample positions.
        let dev = backend::device().autodiff();
        let n = 6;
        let fv: Vec<f32> = (0..3 * n * n * n)
            .map(|i| ((i as f32) * 0.7).sin())
            .collect();
        let pv: Vec<f32> = vec![1.3, 2.6, 3.1, 4.2, 0.4, 2.9];
        let loss = |fv: &[f32], pv: &[f32], dev: &Device| {
            let f = Tensor::<4>::from_data(TensorData::new(fv.to_vec(), [3, n, n, n]), dev);
            let p = Tensor::<2>::from_data(TensorData::new(pv.to_vec(), [2, 3]), dev);
            grid_sample_3d(f, p).powi_scalar(2).sum()
        };
        let f =
            Tensor::<4>::from_data(TensorData::new(fv.clone(), [3, n, n, n]), &dev).require_grad();
        let p = Tensor::<2>::from_data(TensorData::new(pv.clone(), [2, 3]), &dev).require_grad();
        let l = grid_sample_3d(f.clone(), p.clone()).powi_scalar(2).sum();
        let grads = l.backward();
        let gp: Vec<f32> = p
            .grad(&grads)
            .expect("grad p")
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let gf: Vec<f32> = f
            .grad(&grads)
            .expect("grad f")
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let plain = backend::device();
        let eps = 1e-3f32;
        for k in 0..pv.len() {
            let (mut a, mut b) = (pv.clone(), pv.clone());
            a[k] += eps;
            b[k] -= eps;
            let fd = (loss(&fv, &a, &plain).into_scalar::<f32>()
                - loss(&fv, &b, &plain).into_scalar::<f32>())
                / (2.0 * eps);
            assert!(
                (fd - gp[k]).abs() < 2e-2 * (1.0 + fd.abs()),
                "pos {k}: fd {fd} vs {}",
                gp[k]
            );
        }
        // Field gradient at one corner of the first sample (1.3, 2.6, 3.1) → corner (1, 2, 3).
        #[allow(clippy::identity_op)] // the corner (1, 2, 3) spelled out
        let k = ((1 * n + 2) * n) + 3;
        let (mut a, mut b) = (fv.clone(), fv.clone());
        a[k] += eps;
        b[k] -= eps;
        let fd = (loss(&a, &pv, &plain).into_scalar::<f32>()
            - loss(&b, &pv, &plain).into_scalar::<f32>())
            / (2.0 * eps);
        assert!(
            (fd - gf[k]).abs() < 1e-2 * (1.0 + fd.abs()),
            "field: fd {fd} vs {}",
            gf[k]
        );
    }
}
