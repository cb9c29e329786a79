//! The DeepCarve U-Net (`dcvm/models/unet3d_mtm_only_displacements.py` of the reference
//! implementation, github.com/danpak94/Deep-Cardiac-Volumetric-Mesh) in burn.
//!
//! Five levels, base width `b` (16 in the reference), every convolution without bias and zero
//! padded, InstanceNorm without affine parameters (eps 1e−5, biased variance), LeakyReLU 0.01,
//! the `norm_lrelu_conv_c2..c5` blocks applied twice with shared weights, nearest ×2
//! upsampling, and the deep-supervision sum `logits = out_pred + Up2(Up2(ds2) + ds3)`.
//!
//! Field names are the reference's state-dict names with the `nn.Sequential` index dropped
//! (`lrelu_conv_c1.1.weight` → `lrelu_conv_c1.weight`), so a checkpoint maps onto this struct
//! by one key remapping (see [`crate::model`]). Parameter count: 7,124,560 at `b = 16`.
//!
//! # Shapes
//! Input `[1, 1, N, N, N]` (`N` divisible by 16; 64 and 128 are tested), output logits
//! `[1, n_out, N, N, N]`; axes `[batch, channel, D, H, W]`.

use burn::module::Module;
use burn::nn::Initializer;
use burn::nn::PaddingConfig3d;
use burn::nn::conv::{Conv3d, Conv3dConfig};
use burn::tensor::activation::leaky_relu;
use burn::tensor::{DType, Device, Distribution, Tensor, TensorData};
use serde::{Deserialize, Serialize};

// Defined beside the host kernels that use them (host_norm imports nothing from this module).
pub use crate::host_norm::{IN_EPS, LRELU_SLOPE};

/// Architecture hyper-parameters (`config.json` of the reference experiment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// `seg_net_n_channels_in` (1).
    #[serde(default = "one")]
    pub n_in: usize,
    /// Output channels: 3 for the heart net (one per spatial axis), 1 for ca2.
    #[serde(default = "three")]
    pub n_out: usize,
    /// `seg_net_base_n_filter` (16).
    #[serde(default = "sixteen")]
    pub base: usize,
    /// `seg_net_dropout_rate` (0.4); only used in training.
    #[serde(default = "dropout")]
    pub dropout: f64,
}

fn one() -> usize {
    1
}
fn three() -> usize {
    3
}
fn sixteen() -> usize {
    16
}
fn dropout() -> f64 {
    0.4
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            n_in: 1,
            n_out: 3,
            base: 16,
            dropout: 0.4,
        }
    }
}

impl NetConfig {
    /// The reference heart net with a different base width.
    pub fn heart(base: usize) -> NetConfig {
        NetConfig {
            base,
            ..NetConfig::default()
        }
    }

    /// Number of parameters `init` creates (all convolution weights; no biases, no norm
    /// parameters).
    pub fn param_count(&self) -> usize {
        let b = self.base;
        let k3: [(usize, usize); 19] = [
            (self.n_in, b),
            (b, b),
            (b, b),
            (b, 2 * b),
            (2 * b, 2 * b),
            (2 * b, 4 * b),
            (4 * b, 4 * b),
            (4 * b, 8 * b),
            (8 * b, 8 * b),
            (8 * b, 16 * b),
            (16 * b, 16 * b),
            (16 * b, 8 * b),
            (16 * b, 16 * b),
            (8 * b, 4 * b),
            (8 * b, 8 * b),
            (4 * b, 2 * b),
            (4 * b, 4 * b),
            (2 * b, b),
            (2 * b, 2 * b),
        ];
        let k1: [(usize, usize); 7] = [
            (8 * b, 8 * b),
            (16 * b, 8 * b),
            (8 * b, 4 * b),
            (4 * b, 2 * b),
            (2 * b, self.n_out),
            (8 * b, self.n_out),
            (4 * b, self.n_out),
        ];
        27 * k3.iter().map(|(i, o)| i * o).sum::<usize>()
            + k1.iter().map(|(i, o)| i * o).sum::<usize>()
    }

    /// Builds the net with the reference initialisation on `device`: PyTorch's default
    /// (Kaiming-uniform, a = √5, i.e. U(±1/√fan_in)) everywhere, then `conv3d_l4 = 0`,
    /// `ds2_1x1_conv3d = 0`, `ds3_1x1_conv3d ~ U(−1e−3, 1e−3)`, so the initial displacement is ≈ 0
    /// (as the reference's `Net.__init__`). Seed the device (`device.seed(s)`) first for
    /// reproducible weights.
    pub fn init(&self, device: &Device) -> HeartNet {
        let b = self.base;
        let c3 = |i: usize, o: usize| conv(i, o, 3, 1, None, device);
        let down = |i: usize, o: usize| conv(i, o, 3, 2, None, device);
        let c1 = |i: usize, o: usize| conv(i, o, 1, 1, None, device);
        HeartNet {
            conv3d_c1_1: c3(self.n_in, b),
            conv3d_c1_2: c3(b, b),
            lrelu_conv_c1: c3(b, b),
            conv3d_c2: down(b, 2 * b),
            norm_lrelu_conv_c2: c3(2 * b, 2 * b),
            conv3d_c3: down(2 * b, 4 * b),
            norm_lrelu_conv_c3: c3(4 * b, 4 * b),
            conv3d_c4: down(4 * b, 8 * b),
            norm_lrelu_conv_c4: c3(8 * b, 8 * b),
            conv3d_c5: down(8 * b, 16 * b),
            norm_lrelu_conv_c5: c3(16 * b, 16 * b),
            norm_lrelu_upscale_conv_norm_lrelu_l0: c3(16 * b, 8 * b),
            conv3d_l0: c1(8 * b, 8 * b),
            conv_norm_lrelu_l1: c3(16 * b, 16 * b),
            conv3d_l1: c1(16 * b, 8 * b),
            norm_lrelu_upscale_conv_norm_lrelu_l1: c3(8 * b, 4 * b),
            conv_norm_lrelu_l2: c3(8 * b, 8 * b),
            conv3d_l2: c1(8 * b, 4 * b),
            norm_lrelu_upscale_conv_norm_lrelu_l2: c3(4 * b, 2 * b),
            conv_norm_lrelu_l3: c3(4 * b, 4 * b),
            conv3d_l3: c1(4 * b, 2 * b),
            norm_lrelu_upscale_conv_norm_lrelu_l3: c3(2 * b, b),
            conv_norm_lrelu_l4: c3(2 * b, 2 * b),
            conv3d_l4: conv(2 * b, self.n_out, 1, 1, Some(Initializer::Zeros), device),
            ds2_1x1_conv3d: conv(8 * b, self.n_out, 1, 1, Some(Initializer::Zeros), device),
            ds3_1x1_conv3d: conv(
                4 * b,
                self.n_out,
                1,
                1,
                Some(Initializer::Uniform {
                    min: -1e-3,
                    max: 1e-3,
                }),
                device,
            ),
            dropout: self.dropout,
        }
    }
}

fn conv(
    i: usize,
    o: usize,
    k: usize,
    stride: usize,
    init: Option<Initializer>,
    device: &Device,
) -> Conv3d {
    let p = k / 2;
    let mut c = Conv3dConfig::new([i, o], [k; 3])
        .with_stride([stride; 3])
        .with_padding(PaddingConfig3d::Explicit(p, p, p))
        .with_bias(false);
    if let Some(init) = init {
        c = c.with_initializer(init);
    }
    c.init(device)
}

/// The heart net. Field names follow the reference state dict (module docs).
#[derive(Module, Debug)]
pub struct HeartNet {
    pub conv3d_c1_1: Conv3d,
    pub conv3d_c1_2: Conv3d,
    pub lrelu_conv_c1: Conv3d,
    pub conv3d_c2: Conv3d,
    pub norm_lrelu_conv_c2: Conv3d,
    pub conv3d_c3: Conv3d,
    pub norm_lrelu_conv_c3: Conv3d,
    pub conv3d_c4: Conv3d,
    pub norm_lrelu_conv_c4: Conv3d,
    pub conv3d_c5: Conv3d,
    pub norm_lrelu_conv_c5: Conv3d,
    pub norm_lrelu_upscale_conv_norm_lrelu_l0: Conv3d,
    pub conv3d_l0: Conv3d,
    pub conv_norm_lrelu_l1: Conv3d,
    pub conv3d_l1: Conv3d,
    pub norm_lrelu_upscale_conv_norm_lrelu_l1: Conv3d,
    pub conv_norm_lrelu_l2: Conv3d,
    pub conv3d_l2: Conv3d,
    pub norm_lrelu_upscale_conv_norm_lrelu_l2: Conv3d,
    pub conv_norm_lrelu_l3: Conv3d,
    pub conv3d_l3: Conv3d,
    pub norm_lrelu_upscale_conv_norm_lrelu_l3: Conv3d,
    pub conv_norm_lrelu_l4: Conv3d,
    pub conv3d_l4: Conv3d,
    pub ds2_1x1_conv3d: Conv3d,
    pub ds3_1x1_conv3d: Conv3d,
    /// Dropout3d probability (training only).
    pub dropout: f64,
}

/// LeakyReLU with the reference slope.
fn lrelu(x: Tensor<5>) -> Tensor<5> {
    leaky_relu(x, LRELU_SLOPE)
}

/// InstanceNorm3d without affine parameters: per sample and channel over D·H·W, biased
/// variance, eps 1e−5 (identical in training and evaluation).
pub fn instance_norm(x: Tensor<5>) -> Tensor<5> {
    let [n, c, d, h, w] = x.dims();
    let flat = x.reshape([n, c, d * h * w]);
    let (var, mean) = flat.clone().var_mean_bias(2);
    let y = (flat - mean) / var.add_scalar(IN_EPS).sqrt();
    y.reshape([n, c, d, h, w])
}

/// `LReLU(IN(x))`, the only way the reference uses InstanceNorm.
///
/// With `host` set (flex inference, no autodiff) this runs as one fused pass on the host
/// buffer with f64 statistics ([`crate::host_norm`]): burn-flex's f32 reductions sum 16³…128³
/// values with visibly larger rounding than PyTorch, and the fused pass replaces about eight
/// tensor passes. On autodiff flex it is the differentiable host op of [`crate::train_ops`].
/// Otherwise it is made of burn ops (differentiable, any backend).
pub fn norm_lrelu(x: Tensor<5>, host: bool) -> Tensor<5> {
    norm_lrelu_with(x, if host { Kernels::Host } else { Kernels::Train })
}

/// Whether `x` takes the host ops under `kernels` (flex, f32), and whether with autodiff.
fn host_ops(x: &Tensor<5>, kernels: Kernels) -> Option<bool> {
    if kernels == Kernels::Burn || x.dtype() != DType::F32 {
        return None;
    }
    let device = x.device();
    if !crate::train_ops::is_flex(&device) {
        return None;
    }
    match (device.is_autodiff(), kernels) {
        (true, _) => Some(true),
        (false, Kernels::Host) => Some(false),
        _ => None,
    }
}

fn norm_lrelu_with(x: Tensor<5>, kernels: Kernels) -> Tensor<5> {
    match host_ops(&x, kernels) {
        None => lrelu(instance_norm(x)),
        Some(true) => crate::train_ops::norm_lrelu(x),
        Some(false) => {
            let dims = x.dims();
            let device = x.device();
            let mut data = x.into_data();
            let Ok(v) = data.as_mut_slice::<f32>() else {
                return lrelu(instance_norm(Tensor::from_data(data, &device)));
            };
            crate::host_norm::norm_lrelu(v, dims[2] * dims[3] * dims[4]);
            Tensor::from_data(data, &device)
        }
    }
}

/// LeakyReLU; the differentiable host op on autodiff flex (burn's `leaky_relu` backward is a
/// `mask_where` over a comparison), burn's op otherwise.
fn lrelu_with(x: Tensor<5>, kernels: Kernels) -> Tensor<5> {
    match host_ops(&x, kernels) {
        Some(true) => crate::train_ops::lrelu(x),
        _ => lrelu(x),
    }
}

/// Which kernels the forward pass runs ([`HeartNet::forward_kernels`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// burn ops only: any backend, differentiable; the reference the others are tested
    /// against.
    Burn,
    /// On autodiff flex, the differentiable host 3×3×3 convolution of [`crate::train_ops`];
    /// burn ops everywhere else (what training uses).
    Train,
    /// On plain flex, the non-differentiable host convolution of [`crate::cpu_conv`] and the
    /// fused norm of [`norm_lrelu`] (inference); on autodiff flex as [`Kernels::Train`]; burn
    /// ops on other backends.
    Host,
}

/// `conv.forward(x)`; with `host` set and a 3×3×3 kernel, through the direct host
/// convolution of [`crate::cpu_conv`] (flex inference only, not differentiable). On an autodiff
/// flex device the 3×3×3 convolutions run the differentiable host op of [`crate::train_ops`].
pub fn conv_forward(conv: &Conv3d, x: Tensor<5>, host: bool) -> Tensor<5> {
    conv_with(conv, x, if host { Kernels::Host } else { Kernels::Train })
}

fn conv_with(conv: &Conv3d, x: Tensor<5>, kernels: Kernels) -> Tensor<5> {
    let k3 = conv.kernel_size == [3, 3, 3] && conv.groups == 1 && conv.bias.is_none();
    let s = conv.stride;
    let host = host_ops(&x, kernels);
    let k1 = conv.kernel_size == [1, 1, 1] && conv.groups == 1 && conv.bias.is_none();
    if k1 && s == [1, 1, 1] && host == Some(true) {
        return conv1x1(conv, x);
    }
    if !k3 || s[0] != s[1] || s[1] != s[2] || host.is_none() {
        return conv.forward(x);
    }
    if host == Some(true) {
        return crate::train_ops::conv3x3(x, conv.weight.val(), s[0]);
    }
    let device = x.device();
    let [n, cin, d, h, w] = x.dims();
    let wdata = conv.weight.val().into_data();
    let xdata = x.into_data();
    let (Ok(xs), Ok(ws), 1) = (xdata.as_slice::<f32>(), wdata.as_slice::<f32>(), n) else {
        return conv.forward(Tensor::from_data(xdata, &device));
    };
    let cout = conv.weight.dims()[0];
    let (out, [od, oh, ow]) = crate::cpu_conv::conv3x3(xs, cin, [d, h, w], ws, cout, s[0]);
    Tensor::from_data(TensorData::new(out, [1, cout, od, oh, ow]), &device)
}

/// A bias-free 1×1×1 convolution as a batched matmul `W [C_out, C_in] · x [C_in, D·H·W]`:
/// the same values, but burn-flex's conv3d weight backward for it convolves with a kernel the
/// size of the whole volume (im2col), ~7 % of a 64³ training step; matmul's backward is two
/// gemms.
fn conv1x1(conv: &Conv3d, x: Tensor<5>) -> Tensor<5> {
    let [n, cin, d, h, w] = x.dims();
    let cout = conv.weight.dims()[0];
    let wm = conv
        .weight
        .val()
        .reshape([1, cout, cin])
        .expand([n, cout, cin]);
    wm.matmul(x.reshape([n, cin, d * h * w]))
        .reshape([n, cout, d, h, w])
}

/// Nearest-neighbour ×2 upsampling: every voxel becomes a 2×2×2 block. Written with reshape
/// and expand (burn has no 3-D interpolate), folding axes so no tensor exceeds 5 dims.
pub fn upsample2(x: Tensor<5>) -> Tensor<5> {
    let [n, c, d, h, w] = x.dims();
    // Double H and W: [N·C·D, H, 1, W, 1] → [N·C·D, H, 2, W, 2].
    let t = x
        .reshape([n * c * d, h, 1, w, 1])
        .expand([n * c * d, h, 2, w, 2])
        .reshape([n * c, d, 1, 4 * h * w]);
    // Double D: [N·C, D, 1, 4HW] → [N·C, D, 2, 4HW].
    t.expand([n * c, d, 2, 4 * h * w])
        .reshape([n, c, 2 * d, 2 * h, 2 * w])
}

impl HeartNet {
    /// Inference forward pass (dropout off): input `[1, 1, N, N, N]` → logits
    /// `[1, n_out, N, N, N]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        self.forward_with(x, false, false)
    }

    /// Forward pass; `training` turns on Dropout3d (whole channels, p = `self.dropout`);
    /// `host` fuses InstanceNorm + LeakyReLU on the host buffer and runs the 3×3×3
    /// convolutions on the host (flex inference; see [`norm_lrelu`], [`conv_forward`]). On an
    /// autodiff flex device the 3×3×3 convolutions always take the differentiable host op
    /// ([`Kernels::Train`]).
    pub fn forward_with(&self, x: Tensor<5>, training: bool, host: bool) -> Tensor<5> {
        self.forward_kernels(
            x,
            training,
            if host { Kernels::Host } else { Kernels::Train },
        )
    }

    /// Forward pass with an explicit kernel choice ([`Kernels::Burn`] is the all-burn
    /// reference).
    pub fn forward_kernels(&self, x: Tensor<5>, training: bool, kernels: Kernels) -> Tensor<5> {
        let drop = |t: Tensor<5>| {
            if training && self.dropout > 0.0 {
                channel_dropout(t, self.dropout)
            } else {
                t
            }
        };
        let nl = |t: Tensor<5>| norm_lrelu_with(t, kernels);
        let lrelu = |t: Tensor<5>| lrelu_with(t, kernels);
        let cv = |conv: &Conv3d, t: Tensor<5>| conv_with(conv, t, kernels);
        let nlc = |conv: &Conv3d, t: Tensor<5>| cv(conv, nl(t));
        let cnl = |conv: &Conv3d, t: Tensor<5>| nl(cv(conv, t));
        let nluc = |conv: &Conv3d, t: Tensor<5>| nl(cv(conv, upsample2(nl(t))));

        // Level 1: the skip is taken before the normalisation.
        let r1 = cv(&self.conv3d_c1_1, x);
        let t = cv(&self.conv3d_c1_2, lrelu(r1.clone()));
        let t = drop(t);
        let t = cv(&self.lrelu_conv_c1, lrelu(t));
        let t = t + r1;
        let context_1 = lrelu(t.clone());
        let t = nl(t);

        // Levels 2–4: the same block twice (shared weights), residual, norm.
        let level = |down: &Conv3d, block: &Conv3d, t: Tensor<5>| {
            let r = cv(down, t);
            let t = nlc(block, r.clone());
            let t = drop(t);
            let t = nlc(block, t);
            nl(t + r)
        };
        let context_2 = level(&self.conv3d_c2, &self.norm_lrelu_conv_c2, t);
        let context_3 = level(&self.conv3d_c3, &self.norm_lrelu_conv_c3, context_2.clone());
        let context_4 = level(&self.conv3d_c4, &self.norm_lrelu_conv_c4, context_3.clone());

        // Level 5: no norm after the residual sum.
        let r = cv(&self.conv3d_c5, context_4.clone());
        let t = nlc(&self.norm_lrelu_conv_c5, r.clone());
        let t = drop(t);
        let t = nlc(&self.norm_lrelu_conv_c5, t) + r;
        let t = nluc(&self.norm_lrelu_upscale_conv_norm_lrelu_l0, t);
        let t = nl(cv(&self.conv3d_l0, t));

        // Decoder: decoder features first, skip second.
        let t = Tensor::cat(vec![t, context_4], 1);
        let t = cnl(&self.conv_norm_lrelu_l1, t);
        let t = cv(&self.conv3d_l1, t);
        let t = nluc(&self.norm_lrelu_upscale_conv_norm_lrelu_l1, t);

        let t = Tensor::cat(vec![t, context_3], 1);
        let ds2 = cnl(&self.conv_norm_lrelu_l2, t);
        let t = cv(&self.conv3d_l2, ds2.clone());
        let t = nluc(&self.norm_lrelu_upscale_conv_norm_lrelu_l2, t);

        let t = Tensor::cat(vec![t, context_2], 1);
        let ds3 = cnl(&self.conv_norm_lrelu_l3, t);
        let t = cv(&self.conv3d_l3, ds3.clone());
        let t = nluc(&self.norm_lrelu_upscale_conv_norm_lrelu_l3, t);

        let t = Tensor::cat(vec![t, context_1], 1);
        let t = cnl(&self.conv_norm_lrelu_l4, t);
        let out_pred = cv(&self.conv3d_l4, t);

        // Deep supervision.
        let a = upsample2(cv(&self.ds2_1x1_conv3d, ds2));
        let a = a + cv(&self.ds3_1x1_conv3d, ds3);
        out_pred + upsample2(a)
    }
}

/// Dropout3d: zeroes whole channels with probability `p` and scales the rest by `1/(1 − p)`.
pub fn channel_dropout(x: Tensor<5>, p: f64) -> Tensor<5> {
    let [n, c, ..] = x.dims();
    let device = x.device();
    let keep = Tensor::<5>::random([n, c, 1, 1, 1], Distribution::Bernoulli(1.0 - p), &device);
    x * keep.mul_scalar(1.0 / (1.0 - p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend;
    use burn::tensor::TensorData;

    #[test]
    fn param_count_formula_matches_reference() {
        assert_eq!(NetConfig::heart(16).param_count(), 7_124_560);
        let ca2 = NetConfig {
            n_out: 1,
            ..NetConfig::default()
        };
        assert_eq!(ca2.param_count(), 7_124_112);
    }

    #[test]
    fn built_net_has_reference_param_count() {
        let device = backend::device();
        let net = NetConfig::heart(16).init(&device);
        assert_eq!(net.num_params(), 7_124_560);
        let net = NetConfig::heart(4).init(&device);
        assert_eq!(net.num_params(), NetConfig::heart(4).param_count());
    }

    #[test]
    fn upsample_copies_into_blocks() {
        let device = backend::device();
        let x = Tensor::<5>::from_data(
            TensorData::new(
                (0..16).map(|v| v as f32).collect::<Vec<_>>(),
                [1, 2, 2, 2, 2],
            ),
            &device,
        );
        let y: Vec<f32> = upsample2(x).into_data().try_to_vec::<f32>().expect("f32");
        // y[c][d][h][w] = x[c][d/2][h/2][w/2].
        for c in 0..2 {
            for d in 0..4 {
                for h in 0..4 {
                    for w in 0..4 {
                        let got = y[((c * 4 + d) * 4 + h) * 4 + w];
                        let want = (((c * 2 + d / 2) * 2 + h / 2) * 2 + w / 2) as f32;
                        assert_eq!(got, want);
                    }
                }
            }
        }
    }

    #[test]
    fn instance_norm_standardises_each_channel() {
        let device = backend::device();
        let data: Vec<f32> = (0..2 * 27)
            .map(|v| (v as f32 * 0.37).sin() * 5.0 + 2.0)
            .collect();
        let x = Tensor::<5>::from_data(TensorData::new(data, [1, 2, 3, 3, 3]), &device);
        let y: Vec<f32> = instance_norm(x)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        for ch in y.chunks(27) {
            let m: f32 = ch.iter().sum::<f32>() / 27.0;
            let v: f32 = ch.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / 27.0;
            assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3, "mean {m} var {v}");
        }
    }

    #[test]
    fn host_norm_matches_burn_ops() {
        let device = backend::device();
        let data: Vec<f32> = (0..3 * 512)
            .map(|v| (v as f32 * 0.11).sin() * 3.0 + 1.0)
            .collect();
        let x = Tensor::<5>::from_data(TensorData::new(data, [1, 3, 8, 8, 8]), &device);
        let a: Vec<f32> = norm_lrelu(x.clone(), true)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let b: Vec<f32> = norm_lrelu(x, false)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn fresh_net_gives_near_zero_logits() {
        let device = backend::device();
        device.seed(3);
        let net = NetConfig::heart(4).init(&device);
        let x = Tensor::<5>::random([1, 1, 16, 16, 16], Distribution::Default, &device);
        let y = net.forward(x);
        assert_eq!(y.dims(), [1, 3, 16, 16, 16]);
        let m: f32 = y.abs().max().into_scalar();
        // Only ds3 (U(±1e−3), 4b inputs of unit scale) contributes.
        assert!(m < 0.05, "max |logit| = {m}");
    }
}
