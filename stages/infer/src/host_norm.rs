//! Host kernels of `LReLU(InstanceNorm(x))` and `LReLU(x)`, forward and backward, on
//! channels-first f32 buffers (`[N·C][spatial]`); used by flex inference ([`crate::net`]) and
//! the differentiable flex ops of [`crate::train_ops`].
//!
//! Statistics are accumulated in f64: burn-flex's f32 reductions sum 16³…128³ values with
//! visibly larger rounding than PyTorch (the 64³ golden logits drifted by 9e−5 with them).

use rayon::prelude::*;

/// LeakyReLU negative slope of the reference (`nn.LeakyReLU()` default).
pub const LRELU_SLOPE: f64 = 0.01;
/// InstanceNorm3d epsilon.
pub const IN_EPS: f64 = 1e-5;

/// `(Σx, Σx²)` in f64 over eight independent lanes (a single running sum is one dependent
/// add per value, latency-bound; eight lanes vectorise and pipeline).
fn moments(v: &[f32]) -> (f64, f64) {
    let (mut a, mut b) = ([0f64; 8], [0f64; 8]);
    let mut it = v.chunks_exact(8);
    for c in &mut it {
        for k in 0..8 {
            let x = c[k] as f64;
            a[k] += x;
            b[k] += x * x;
        }
    }
    let (mut s1, mut s2) = (a.iter().sum::<f64>(), b.iter().sum::<f64>());
    for &x in it.remainder() {
        s1 += x as f64;
        s2 += x as f64 * x as f64;
    }
    (s1, s2)
}

/// In place `v ← LReLU((v − μ)/√(σ² + ε))` per channel of `spatial` values (biased
/// variance); returns `1/√(σ² + ε)` per channel. Statistics and application run in one task
/// per channel, so the channel is still in cache when it is rewritten (training's path).
pub(crate) fn norm_lrelu(v: &mut [f32], spatial: usize) -> Vec<f32> {
    v.par_chunks_mut(spatial)
        .map(|ch| {
            let st = channel_stats(ch);
            apply_channel(ch, st);
            st.1
        })
        .collect()
}

/// Per channel of `spatial` values, `(μ, 1/√(σ² + ε))` as f32, as [`norm_lrelu`] applies them:
/// for the fused padding copy of the host forward.
pub(crate) fn norm_stats(v: &[f32], spatial: usize) -> Vec<(f32, f32)> {
    assert_eq!(
        v.len() % spatial,
        0,
        "norm: {} values in channels of {spatial}",
        v.len()
    );
    v.par_chunks(spatial).map(channel_stats).collect()
}

/// `(μ, 1/√(σ² + ε))` of one channel (biased variance, f64 accumulation).
fn channel_stats(ch: &[f32]) -> (f32, f32) {
    let n = ch.len() as f64;
    // One pass for Σx and Σx² (f64): var = Σx²/n − μ². In f64 the cancellation costs
    // ~1e-16·(μ²/σ²) relative, far below f32 rounding for activations (|μ|/σ ≲ 1e3); the
    // second pass of the two-pass form was ~3 % of a 128³ forward.
    let (s1, s2) = moments(ch);
    let mean = s1 / n;
    let var = (s2 / n - mean * mean).max(0.0);
    (mean as f32, (1.0 / (var + IN_EPS).sqrt()) as f32)
}

/// In place `x ← LReLU((x − μ)·s)` on one channel.
fn apply_channel(ch: &mut [f32], (m, s): (f32, f32)) {
    let slope = LRELU_SLOPE as f32;
    for a in ch.iter_mut() {
        let y = (*a - m) * s;
        *a = if y >= 0.0 { y } else { y * slope };
    }
}

/// In place `a ← a + b`.
pub(crate) fn add_assign(a: &mut [f32], b: &[f32]) {
    assert_eq!(a.len(), b.len(), "add sizes");
    a.par_chunks_mut(1 << 16)
        .zip(b.par_chunks(1 << 16))
        .for_each(|(a, b)| {
            for (x, &y) in a.iter_mut().zip(b) {
                *x += y;
            }
        });
}

/// In place `g ← ∂L/∂x` of [`norm_lrelu`] from `g = ∂L/∂y`, its output `y` and `inv`:
/// with `ĝ = g·LReLU'(x̂)` and `x̂` recovered from `y` (LeakyReLU keeps the sign),
/// `∂L/∂x = inv·(ĝ − mean(ĝ) − x̂·mean(ĝ·x̂))` (the InstanceNorm backward, exact with ε).
pub(crate) fn norm_lrelu_backward(g: &mut [f32], y: &[f32], inv: &[f32]) {
    assert_eq!(g.len(), y.len(), "norm backward sizes");
    let spatial = g.len() / inv.len();
    let slope = LRELU_SLOPE as f32;
    g.par_chunks_mut(spatial)
        .zip(y.par_chunks(spatial))
        .zip(inv.par_iter())
        .for_each(|((g, y), &s)| {
            let n = spatial as f64;
            let (mut s1, mut s2) = (0f64, 0f64);
            for (gc, yc) in g.chunks_mut(4096).zip(y.chunks(4096)) {
                let (mut a1, mut a2) = (0f32, 0f32);
                for (gi, &yi) in gc.iter_mut().zip(yc) {
                    let (gh, xh) = if yi >= 0.0 {
                        (*gi, yi)
                    } else {
                        (*gi * slope, yi / slope)
                    };
                    *gi = gh;
                    a1 += gh;
                    a2 += gh * xh;
                }
                s1 += a1 as f64;
                s2 += a2 as f64;
            }
            let (m1, m2) = ((s1 / n) as f32, (s2 / n) as f32);
            for (gi, &yi) in g.iter_mut().zip(y) {
                let xh = if yi >= 0.0 { yi } else { yi / slope };
                *gi = s * (*gi - m1 - xh * m2);
            }
        });
}

/// In place LeakyReLU.
pub(crate) fn lrelu(v: &mut [f32]) {
    let slope = LRELU_SLOPE as f32;
    v.par_chunks_mut(1 << 16).for_each(|c| {
        for a in c {
            if *a < 0.0 {
                *a *= slope;
            }
        }
    });
}

/// In place `g ← g·LReLU'(x)` from the output `y` (same sign as `x`).
pub(crate) fn lrelu_backward(g: &mut [f32], y: &[f32]) {
    assert_eq!(g.len(), y.len(), "lrelu backward sizes");
    let slope = LRELU_SLOPE as f32;
    g.par_chunks_mut(1 << 16)
        .zip(y.par_chunks(1 << 16))
        .for_each(|(g, y)| {
            for (gi, &yi) in g.iter_mut().zip(y) {
                if yi < 0.0 {
                    *gi *= slope;
                }
            }
        });
}
