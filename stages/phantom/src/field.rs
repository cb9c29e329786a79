//! A random smooth diffeomorphism: `D(x) = x + Σₖ aₖ·exp(−|x − cₖ|² / 2σₖ²)`.
//!
//! The gradient of one Gaussian bump has norm at most `|aₖ|·e^{−1/2}/σₖ`, so when the sum of
//! these bounds is below 1 the map is a diffeomorphism (Banach: `x − u(y)` is a contraction in
//! `y`), and its inverse is the limit of `yₙ₊₁ = x − u(yₙ)`. We keep the bound at 0.45.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// One Gaussian bump.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Bump {
    pub centre: [f64; 3],
    pub amplitude: [f64; 3],
    pub sigma: f64,
}

/// Sum of Gaussian displacement bumps in the template frame (mm).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RbfField {
    pub bumps: Vec<Bump>,
}

/// Upper bound of the field's Lipschitz constant we allow.
pub const LIPSCHITZ_BOUND: f64 = 0.45;

impl RbfField {
    /// The identity.
    pub fn identity() -> RbfField {
        RbfField { bumps: Vec::new() }
    }

    /// Samples 6 bumps within ±45 mm of the origin, σ 18–35 mm, amplitudes scaled so the total
    /// Lipschitz bound is [`LIPSCHITZ_BOUND`] (at most about 3 mm per bump).
    pub fn sample(rng: &mut ChaCha8Rng) -> RbfField {
        let n = 6;
        let mut bumps: Vec<Bump> = (0..n)
            .map(|_| {
                let centre = [0, 1, 2].map(|_| rng.random_range(-45.0..45.0));
                let sigma = rng.random_range(18.0..35.0);
                let dir = [0, 1, 2].map(|_| rng.random_range(-1.0..1.0));
                Bump {
                    centre,
                    amplitude: dir,
                    sigma,
                }
            })
            .collect();
        let bound: f64 = bumps
            .iter()
            .map(|b| norm(b.amplitude) * (-0.5f64).exp() / b.sigma)
            .sum();
        let s = LIPSCHITZ_BOUND / bound.max(1e-12);
        for b in &mut bumps {
            b.amplitude = b.amplitude.map(|a| a * s);
        }
        RbfField { bumps }
    }

    /// Displacement at `x`.
    pub fn displacement(&self, x: [f64; 3]) -> [f64; 3] {
        let mut u = [0.0; 3];
        for b in &self.bumps {
            let d2 = (0..3).map(|i| (x[i] - b.centre[i]).powi(2)).sum::<f64>();
            let w = (-d2 / (2.0 * b.sigma * b.sigma)).exp();
            for (ui, ai) in u.iter_mut().zip(&b.amplitude) {
                *ui += w * ai;
            }
        }
        u
    }

    /// `D(x)`.
    pub fn apply(&self, x: [f64; 3]) -> [f64; 3] {
        let u = self.displacement(x);
        [x[0] + u[0], x[1] + u[1], x[2] + u[2]]
    }

    /// `D⁻¹(x)` by fixed-point iteration (to 1e-6 mm).
    pub fn invert(&self, x: [f64; 3]) -> [f64; 3] {
        let mut y = x;
        for _ in 0..60 {
            let u = self.displacement(y);
            let ny = [x[0] - u[0], x[1] - u[1], x[2] - u[2]];
            let step = (0..3).map(|i| (ny[i] - y[i]).abs()).fold(0.0, f64::max);
            y = ny;
            if step < 1e-6 {
                break;
            }
        }
        y
    }
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// `D⁻¹` tabulated on a regular grid and interpolated trilinearly: the field is smooth
/// (σ ≥ 18 mm), so a 3 mm grid is accurate to ≈ 0.01 mm and saves the iteration per voxel.
pub struct InverseGrid {
    origin: [f64; 3],
    step: f64,
    n: [usize; 3],
    /// Inverse displacement `D⁻¹(x) − x`, x fastest.
    data: Vec<[f64; 3]>,
}

impl InverseGrid {
    /// Tabulates the inverse over the cube `[lo, hi]`.
    pub fn new(field: &RbfField, lo: [f64; 3], hi: [f64; 3], step: f64) -> InverseGrid {
        use rayon::prelude::*;
        let n = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / step).ceil() as usize + 2);
        let data = (0..n[0] * n[1] * n[2])
            .into_par_iter()
            .map(|idx| {
                let i = idx % n[0];
                let j = (idx / n[0]) % n[1];
                let k = idx / (n[0] * n[1]);
                let x = [
                    lo[0] + i as f64 * step,
                    lo[1] + j as f64 * step,
                    lo[2] + k as f64 * step,
                ];
                let y = field.invert(x);
                [y[0] - x[0], y[1] - x[1], y[2] - x[2]]
            })
            .collect();
        InverseGrid {
            origin: lo,
            step,
            n,
            data,
        }
    }

    /// Interpolated `D⁻¹(x)`; outside the grid the field is treated as the identity.
    pub fn invert(&self, x: [f64; 3]) -> [f64; 3] {
        let mut base = [0usize; 3];
        let mut f = [0.0; 3];
        for a in 0..3 {
            let t = (x[a] - self.origin[a]) / self.step;
            if !(t >= 0.0 && t < (self.n[a] - 1) as f64) {
                return x;
            }
            base[a] = t.floor() as usize;
            f[a] = t - base[a] as f64;
        }
        let mut d = [0.0; 3];
        for c in 0..8 {
            let (di, dj, dk) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
            let w = (if di == 1 { f[0] } else { 1.0 - f[0] })
                * (if dj == 1 { f[1] } else { 1.0 - f[1] })
                * (if dk == 1 { f[2] } else { 1.0 - f[2] });
            let idx = (base[0] + di) + self.n[0] * ((base[1] + dj) + self.n[1] * (base[2] + dk));
            for (da, sa) in d.iter_mut().zip(&self.data[idx]) {
                *da += w * sa;
            }
        }
        [x[0] + d[0], x[1] + d[1], x[2] + d[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn inverse_undoes_field() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let f = RbfField::sample(&mut rng);
        let grid = InverseGrid::new(&f, [-60.0; 3], [60.0; 3], 3.0);
        for p in [[0.0, 0.0, 0.0], [10.0, -20.0, 30.0], [-40.0, 5.0, 12.0]] {
            let q = f.invert(f.apply(p));
            assert!((0..3).all(|a| (q[a] - p[a]).abs() < 1e-5), "{p:?} {q:?}");
            let g = grid.invert(f.apply(p));
            assert!((0..3).all(|a| (g[a] - p[a]).abs() < 0.05), "{p:?} {g:?}");
        }
    }
}
