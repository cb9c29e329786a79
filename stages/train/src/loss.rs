//! The training loss (paper §IV-C, eqs. 3–9): mean symmetric Chamfer distance over components
//! plus ARAP on the LV and on thin parts and ASqrt on thin parts, `λ = [5, 1, 10]`.
//!
//! # How gradients are formed
//! - Chamfer: nearest neighbours are found on the host (k-d trees, `kiddo`) and are constants
//!   of the step; the squared distances to them are tensor ops, so gradients flow to the
//!   predicted points exactly as through PyTorch's `min` in the reference.
//! - ARAP `‖S − I‖²_F = ‖F − R‖²_F` with `F = RS` the polar decomposition. `R` is computed on
//!   the host (3×3 SVD, `nalgebra`) and enters as a constant: because `R` minimises
//!   `‖F − Q‖` over rotations, `∂/∂F ‖F − R(F)‖² = 2(F − R)` (the `∂R` term vanishes), which is
//!   the exact ARAP gradient. Unlike differentiating an SVD this stays finite at `F = I` and
//!   for repeated singular values, so no special start-up initialisation is needed.
//! - ASqrt `(√(dᵀFᵀFd) − 1)²`, `d` the template thickness direction of the parent hex.

use burn::tensor::{Device, Int, Tensor, TensorData};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Matrix3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{Samples, TetSet, Tris, TruthSurface};

/// Loss weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    /// `[λ0, λ1, λ2]`: ARAP on LV (bulk) tets, ARAP on thin tets, ASqrt on thin tets
    /// (paper eq. 9: [5, 1, 10]).
    pub lambda: [f64; 3],
    /// Weight of the Chamfer term (1 in the paper).
    pub chamfer: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            lambda: [5.0, 1.0, 10.0],
            chamfer: 1.0,
        }
    }
}

/// Loss values of one step (unweighted means, for logs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossTerms {
    pub total: f64,
    /// Mean symmetric Chamfer (squared distances, mm²), averaged over components.
    pub chamfer: f64,
    pub arap_bulk: f64,
    pub arap_thin: f64,
    pub asqrt: f64,
}

fn float2(v: Vec<f32>, rows: usize, cols: usize, dev: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [rows, cols]), dev)
}

fn int1(v: Vec<i64>, dev: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), dev)
}

fn col(v: impl Iterator<Item = f64>, dev: &Device) -> Tensor<2> {
    let v: Vec<f32> = v.map(|x| x as f32).collect();
    let n = v.len();
    float2(v, n, 1, dev)
}

fn host2(t: Tensor<2>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor")
}

/// Per-device constants of the loss: the predicted-surface samples and the tets.
pub struct LossConsts {
    /// Concatenated samples of all components: vertex indices and barycentric weights.
    idx: [Tensor<1, Int>; 3],
    bary: [Tensor<2>; 3],
    /// Sample range per component in the concatenation.
    pub ranges: Vec<std::ops::Range<usize>>,
    /// Sample range per component of the whole-boundary samples (label-map truth,
    /// [`TruthSurface::Boundary`]); empty when the constants were made without them.
    pub boundary_ranges: Vec<std::ops::Range<usize>>,
    tet: [Tensor<1, Int>; 4],
    /// `Dm⁻¹[k][j]` as `[T, 1]` columns, index `k·3 + j`.
    minv: Vec<Tensor<2>>,
    dir: [Tensor<2>; 3],
    w_arap: Tensor<1>,
    w_asqrt: Tensor<1>,
    n_bulk: usize,
    n_thin: usize,
    thin: Vec<bool>,
    weights: LossWeights,
}

impl LossConsts {
    /// `samples[c]` = (triangle, barycentric) on `surfaces[c]`.
    pub fn new(
        surfaces: &[Vec<[u32; 3]>],
        samples: &[Vec<(u32, [f32; 3])>],
        tets: &TetSet,
        weights: &LossWeights,
        dev: &Device,
    ) -> LossConsts {
        Self::with_boundary(surfaces, samples, None, tets, weights, dev)
    }

    /// [`LossConsts::new`] plus, when given, samples on every component's whole boundary
    /// (`boundary.0[c]`, `boundary.1[c]`) for [`LossConsts::loss_on`] with
    /// [`TruthSurface::Boundary`]. A boundary sample set identical to the Chamfer one (bulk
    /// parts) reuses its points.
    pub fn with_boundary(
        surfaces: &[Vec<[u32; 3]>],
        samples: &[Vec<(u32, [f32; 3])>],
        boundary: Option<(&[Tris], &[Samples])>,
        tets: &TetSet,
        weights: &LossWeights,
        dev: &Device,
    ) -> LossConsts {
        let mut idx = [Vec::new(), Vec::new(), Vec::new()];
        let mut bary = [Vec::new(), Vec::new(), Vec::new()];
        let mut push = |tris: &[[u32; 3]], s: &[(u32, [f32; 3])]| {
            let start = idx[0].len();
            for &(t, b) in s {
                let tri = tris[t as usize];
                for k in 0..3 {
                    idx[k].push(tri[k] as i64);
                    bary[k].push(b[k] as f64);
                }
            }
            start..idx[0].len()
        };
        let ranges: Vec<_> = surfaces
            .iter()
            .zip(samples)
            .map(|(tris, s)| push(tris, s))
            .collect();
        let boundary_ranges = match boundary {
            None => Vec::new(),
            Some((bs, bsm)) => bs
                .iter()
                .zip(bsm)
                .enumerate()
                .map(|(c, (tris, s))| {
                    if *tris == surfaces[c] && *s == samples[c] {
                        ranges[c].clone()
                    } else {
                        push(tris, s)
                    }
                })
                .collect(),
        };
        let n_bulk = tets.thin.iter().filter(|t| !**t).count();
        let n_thin = tets.thin.len() - n_bulk;
        let l = weights.lambda;
        let w_arap: Vec<f32> = tets
            .thin
            .iter()
            .map(|&th| if th { l[1] / n_thin.max(1) as f64 } else { l[0] / n_bulk.max(1) as f64 } as f32)
            .collect();
        let w_asqrt: Vec<f32> = tets
            .thin
            .iter()
            .zip(&tets.dir)
            .map(|(&th, d)| {
                if th && d.is_some() {
                    (l[2] / n_thin.max(1) as f64) as f32
                } else {
                    0.0
                }
            })
            .collect();
        let t = tets.tets.len();
        let [i0, i1, i2] = idx;
        let [b0, b1, b2] = bary;
        LossConsts {
            idx: [int1(i0, dev), int1(i1, dev), int1(i2, dev)],
            bary: [
                col(b0.into_iter(), dev),
                col(b1.into_iter(), dev),
                col(b2.into_iter(), dev),
            ],
            ranges,
            boundary_ranges,
            tet: [0, 1, 2, 3].map(|k| int1(tets.tets.iter().map(|x| x[k] as i64).collect(), dev)),
            minv: (0..9)
                .map(|kj| col(tets.dm_inv.iter().map(|m| m[kj]), dev))
                .collect(),
            dir: [0, 1, 2].map(|j| col(tets.dir.iter().map(|d| d.map_or(0.0, |d| d[j])), dev)),
            w_arap: Tensor::from_data(TensorData::new(w_arap, [t]), dev),
            w_asqrt: Tensor::from_data(TensorData::new(w_asqrt, [t]), dev),
            n_bulk,
            n_thin,
            thin: tets.thin.clone(),
            weights: weights.clone(),
        }
    }

    /// Predicted surface samples `[P, 3]` from vertex positions `v` (`[Nv, 3]`).
    pub fn surface_points(&self, v: &Tensor<2>) -> Tensor<2> {
        let mut p: Option<Tensor<2>> = None;
        for k in 0..3 {
            let t = v.clone().select(0, self.idx[k].clone()) * self.bary[k].clone();
            p = Some(match p {
                None => t,
                Some(a) => a + t,
            });
        }
        p.expect("three corners")
    }

    /// Deformation gradients of all tets as three `[T, 3]` columns.
    pub fn deformation_gradients(&self, v: &Tensor<2>) -> [Tensor<2>; 3] {
        let x0 = v.clone().select(0, self.tet[0].clone());
        let e: Vec<Tensor<2>> = (1..4)
            .map(|k| v.clone().select(0, self.tet[k].clone()) - x0.clone())
            .collect();
        [0, 1, 2].map(|j| {
            e[0].clone() * self.minv[j].clone()
                + e[1].clone() * self.minv[3 + j].clone()
                + e[2].clone() * self.minv[6 + j].clone()
        })
    }

    /// Per-tet ARAP `‖F − R‖²_F` and ASqrt `(‖F d‖ − 1)²` (zero where the tet has no
    /// thickness direction), each `[T]`.
    pub fn energies(&self, v: &Tensor<2>) -> (Tensor<1>, Tensor<1>) {
        let dev = v.device();
        let f = self.deformation_gradients(v);
        let fh: Vec<Vec<f32>> = f.iter().map(|c| host2(c.clone())).collect();
        let t = fh[0].len() / 3;
        let rot: Vec<[f32; 9]> = (0..t)
            .into_par_iter()
            .map(|i| {
                // Column j of F is fh[j][3i..3i+3]; Matrix3::new takes rows.
                let m = Matrix3::from_fn(|r, c| fh[c][3 * i + r] as f64);
                let r = nearest_rotation(&m);
                let mut out = [0f32; 9];
                for j in 0..3 {
                    for rr in 0..3 {
                        out[j * 3 + rr] = r[(rr, j)] as f32;
                    }
                }
                out
            })
            .collect();
        let mut arap_t: Option<Tensor<1>> = None;
        for j in 0..3 {
            let rj: Vec<f32> = rot
                .iter()
                .flat_map(|r| [r[j * 3], r[j * 3 + 1], r[j * 3 + 2]])
                .collect();
            let e = (f[j].clone() - float2(rj, t, 3, &dev))
                .powi_scalar(2)
                .sum_dim(1)
                .reshape([t]);
            arap_t = Some(match arap_t {
                None => e,
                Some(a) => a + e,
            });
        }
        let arap_t = arap_t.expect("three columns");
        let fd = f[0].clone() * self.dir[0].clone()
            + f[1].clone() * self.dir[1].clone()
            + f[2].clone() * self.dir[2].clone();
        let norm = fd
            .powi_scalar(2)
            .sum_dim(1)
            .reshape([t])
            .add_scalar(1e-12)
            .sqrt();
        let asq_t = norm.sub_scalar(1.0).powi_scalar(2);

        (arap_t, asq_t)
    }

    /// Weighted mesh energy of eq. 9 (without the Chamfer term).
    pub fn mesh_energy(&self, v: &Tensor<2>) -> Tensor<1> {
        let (a, s) = self.energies(v);
        (a * self.w_arap.clone()).sum() + (s * self.w_asqrt.clone()).sum()
    }

    /// The loss for predicted vertices `v` (`[Nv, 3]`, crop mm) against `truth[c]` (crop mm)
    /// on the Chamfer surfaces (truth meshes).
    pub fn loss(&self, v: Tensor<2>, truth: &[Vec<[f32; 3]>]) -> (Tensor<1>, LossTerms) {
        self.loss_on(v, truth, TruthSurface::Chamfer)
    }

    /// The loss against truth lying on surfaces of kind `surface`: each component's truth
    /// points are compared with the predicted samples of the same kind of surface. Panics for
    /// [`TruthSurface::Boundary`] on constants made without boundary samples (a programming
    /// error: [`crate::eval::Prepared::loss_consts`] adds them when a sample needs them).
    pub fn loss_on(
        &self,
        v: Tensor<2>,
        truth: &[Vec<[f32; 3]>],
        surface: TruthSurface,
    ) -> (Tensor<1>, LossTerms) {
        let ranges = match surface {
            TruthSurface::Chamfer => &self.ranges,
            TruthSurface::Boundary => {
                assert_eq!(
                    self.boundary_ranges.len(),
                    self.ranges.len(),
                    "loss constants made without boundary samples"
                );
                &self.boundary_ranges
            }
        };
        let dev = v.device();
        let p = self.surface_points(&v);
        let ph = host2(p.clone());
        let pts: Vec<[f32; 3]> = ph.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();

        // Chamfer: nearest neighbours on the host, distances as tensor ops.
        let ncomp = ranges.len().max(1) as f64;
        let mut tgt = vec![0f32; pts.len() * 3];
        let mut w_pt = vec![0f32; pts.len()];
        let mut back_idx: Vec<i64> = Vec::new();
        let mut back_pts: Vec<f32> = Vec::new();
        let mut back_w: Vec<f32> = Vec::new();
        for (c, r) in ranges.iter().enumerate() {
            let t = &truth[c];
            if r.is_empty() || t.is_empty() {
                continue;
            }
            let tree_t: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(t);
            let nn: Vec<u64> = pts[r.clone()]
                .par_iter()
                .map(|q| tree_t.nearest_one::<SquaredEuclidean>(q).item)
                .collect();
            for (i, j) in r.clone().zip(nn) {
                tgt[i * 3..i * 3 + 3].copy_from_slice(&t[j as usize]);
                w_pt[i] = (1.0 / (ncomp * r.len() as f64)) as f32;
            }
            let tree_p: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&pts[r.clone()]);
            let nn: Vec<u64> = t
                .par_iter()
                .map(|q| tree_p.nearest_one::<SquaredEuclidean>(q).item)
                .collect();
            let wb = (1.0 / (ncomp * t.len() as f64)) as f32;
            for (q, j) in t.iter().zip(nn) {
                back_idx.push((r.start + j as usize) as i64);
                back_pts.extend_from_slice(q);
                back_w.push(wb);
            }
        }
        let np = pts.len();
        let d1 = (p.clone() - float2(tgt, np, 3, &dev))
            .powi_scalar(2)
            .sum_dim(1)
            .reshape([np]);
        let c1 = (d1 * Tensor::<1>::from_data(TensorData::new(w_pt, [np]), &dev)).sum();
        let nb = back_w.len();
        let d2 = (p.select(0, int1(back_idx, &dev)) - float2(back_pts, nb, 3, &dev))
            .powi_scalar(2)
            .sum_dim(1)
            .reshape([nb]);
        let c2 = (d2 * Tensor::<1>::from_data(TensorData::new(back_w, [nb]), &dev)).sum();
        let chamfer = c1 + c2;

        let (arap_t, asq_t) = self.energies(&v);
        let arap = (arap_t.clone() * self.w_arap.clone()).sum();
        let asqrt = (asq_t.clone() * self.w_asqrt.clone()).sum();
        let total = chamfer.clone().mul_scalar(self.weights.chamfer) + arap + asqrt;

        // Unweighted means for the log.
        let ah = arap_t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32");
        let sh = asq_t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32");
        let mut terms = LossTerms::default();
        for i in 0..ah.len() {
            if self.thin[i] {
                terms.arap_thin += ah[i] as f64;
                terms.asqrt += sh[i] as f64;
            } else {
                terms.arap_bulk += ah[i] as f64;
            }
        }
        terms.arap_bulk /= self.n_bulk.max(1) as f64;
        terms.arap_thin /= self.n_thin.max(1) as f64;
        terms.asqrt /= self.n_thin.max(1) as f64;
        terms.chamfer = scalar(&chamfer);
        terms.total = scalar(&total);
        (total, terms)
    }
}

fn scalar(t: &Tensor<1>) -> f64 {
    t.clone()
        .into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .expect("scalar")[0]
}

/// The rotation of the polar decomposition `F = R S` (`R = U Vᵀ`); for `det F < 0` the
/// reflection is moved into the smallest singular value (the reference's `L` correction), so
/// `R` stays a proper rotation.
pub fn nearest_rotation(f: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = f.svd(true, true);
    let (Some(mut u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Matrix3::identity();
    };
    if (u * v_t).determinant() < 0.0 {
        // nalgebra sorts singular values in decreasing order: flip the last column of U.
        let last = u.column(2) * -1.0;
        u.set_column(2, &last);
    }
    u * v_t
}
