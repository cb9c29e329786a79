//! Random B-spline deformation augmentation (the DeepCarve reference implementation's training
//! augmenter, `bspline_deform_sigma`/`_order`/`_chance` of its config): the same B-spline +
//! scaling-and-squaring transform as the net's head, with control-point spacing 12 and
//! order 3; with probability 0.9 the control points are i.i.d. uniform in
//! `±(N / cp) / 2 · 0.1` normalised units, else zero. The image is resampled at `x + u(x)`
//! (trilinear, zero padding) and the truth points are moved by the inverse transform
//! (integration of the negated velocity), so image and labels stay consistent.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tavr_infer::field::{self, BsplineGrid};

/// Augmentation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentParams {
    /// Control-point spacing in voxels (12 in the reference config).
    pub sigma: usize,
    /// B-spline order (3).
    pub order: usize,
    /// Probability of a non-zero deformation (0.9).
    pub chance: f64,
    /// Scaling of the reference's maximal control-point shift (1.0 = reference).
    pub strength: f64,
}

impl Default for AugmentParams {
    fn default() -> Self {
        AugmentParams {
            sigma: 12,
            order: 3,
            chance: 0.9,
            strength: 1.0,
        }
    }
}

/// A drawn deformation: forward and inverse displacement fields (`[3, N³]`, normalised units,
/// channel 0 = W), or `None` for the identity.
pub struct Deformation {
    n: usize,
    forward: Vec<f32>,
    inverse: Vec<f32>,
}

/// Draws a deformation for an `n³` grid.
pub fn draw(n: usize, p: &AugmentParams, rng: &mut ChaCha8Rng) -> Option<Deformation> {
    if p.chance <= 0.0 || rng.random::<f64>() >= p.chance {
        return None;
    }
    let grid = BsplineGrid::new(n, p.sigma, p.order);
    let max = (n as f64 / grid.cp as f64) / 2.0 * 0.1 * p.strength;
    let m3 = grid.cp * grid.cp * grid.cp;
    let cp: Vec<f32> = (0..3 * m3)
        .map(|_| ((rng.random::<f64>() * 2.0 - 1.0) * max) as f32)
        .collect();
    let v = grid.velocity(&cp);
    let neg: Vec<f32> = v.iter().map(|x| -x).collect();
    Some(Deformation {
        n,
        forward: field::scaling_and_squaring(&v, n, field::SCALING_STEPS),
        inverse: field::scaling_and_squaring(&neg, n, field::SCALING_STEPS),
    })
}

impl Deformation {
    /// The image resampled at `x + u(x)` (C order `n³`, trilinear, zeros outside).
    pub fn warp_image(&self, img: &[f32]) -> Vec<f32> {
        let n = self.n;
        let pos: Vec<[f64; 3]> = (0..n * n * n)
            .map(|i| [(i / (n * n)) as f64, ((i / n) % n) as f64, (i % n) as f64])
            .collect();
        let d = field::displacement_at(&self.forward, n, &pos);
        pos.iter()
            .zip(&d)
            .map(|(p, d)| trilinear(img, n, [p[0] + d[0], p[1] + d[1], p[2] + d[2]]))
            .collect()
    }

    /// Points in crop mm (spacing `s`) moved by the inverse transform.
    pub fn warp_points(&self, pts: &[[f32; 3]], s: f64) -> Vec<[f32; 3]> {
        let v: Vec<[f64; 3]> = pts.iter().map(|p| p.map(|c| c as f64 / s)).collect();
        let d = field::displacement_at(&self.inverse, self.n, &v);
        v.iter()
            .zip(&d)
            .map(|(p, d)| [0, 1, 2].map(|a| ((p[a] + d[a]) * s) as f32))
            .collect()
    }
}

/// Trilinear sample of a C-order `n³` volume at continuous index `p`, zero outside.
pub fn trilinear(img: &[f32], n: usize, p: [f64; 3]) -> f32 {
    let f = p.map(|c| c.floor());
    let t = [p[0] - f[0], p[1] - f[1], p[2] - f[2]];
    let mut acc = 0.0f64;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let (z, y, x) = (f[0] as i64 + dz, f[1] as i64 + dy, f[2] as i64 + dx);
                if z < 0 || y < 0 || x < 0 || z >= n as i64 || y >= n as i64 || x >= n as i64 {
                    continue;
                }
                let w = (if dz == 1 { t[0] } else { 1.0 - t[0] })
                    * (if dy == 1 { t[1] } else { 1.0 - t[1] })
                    * (if dx == 1 { t[2] } else { 1.0 - t[2] });
                acc += w * img[(z as usize * n + y as usize) * n + x as usize] as f64;
            }
        }
    }
    acc as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn inverse_undoes_forward_on_points() {
        // x ↦ x + u(x) samples the image, so an image feature at voxel y appears at the x with
        // x + u(x) = y; the inverse field maps y to that x.
        let n = 32;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let p = AugmentParams {
            chance: 1.0,
            ..AugmentParams::default()
        };
        let d = draw(n, &p, &mut rng).expect("drawn");
        let y = [[14.2f32, 16.7, 12.9], [10.0, 20.0, 15.5]];
        let x = d.warp_points(&y, 1.0);
        let xs: Vec<[f64; 3]> = x.iter().map(|p| p.map(|c| c as f64)).collect();
        let fwd = field::displacement_at(&d.forward, n, &xs);
        for i in 0..2 {
            for a in 0..3 {
                let back = xs[i][a] + fwd[i][a];
                assert!(
                    (back - y[i][a] as f64).abs() < 0.05,
                    "{back} vs {}",
                    y[i][a]
                );
            }
        }
        // It is a real deformation, not the identity.
        let moved = (0..2)
            .map(|i| {
                (0..3)
                    .map(|a| (x[i][a] - y[i][a]).abs())
                    .fold(0f32, f32::max)
            })
            .fold(0f32, f32::max);
        assert!(moved > 0.05, "max shift {moved}");
    }
}
