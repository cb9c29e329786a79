//! Direct 3×3×3 convolution (padding 1, stride 1 or 2, no bias) on the host for flex
//! inference, the U-Net's hot spot, and its input and weight gradients for training
//! ([`crate::train_ops`]).
//!
//! Why: burn-flex lowers conv3d to im2col + gemm; profiling the heart net at 64³ put ~36 % of
//! the time in im2col packing and the rest in an AVX2 gemm micro-kernel with K = 27·C_in rows
//! packed per call. Here the input is copied once into a zero-padded channels-last
//! (`[D+2][H+2][W+2][C_in]`) buffer; each output voxel then reads its 27 neighbours as 27
//! contiguous `C_in` runs at fixed offsets, and accumulates `C_out` (in blocks of ≤ 64) in
//! registers. No im2col buffer, one pass over the output, runtime-selected AVX-512 / AVX2+FMA
//! code (the workspace builds for baseline x86-64).
//!
//! # Shapes
//! Input `[C_in, D, H, W]` (batch 1, C order), weight `[C_out, C_in, 3, 3, 3]` (PyTorch/burn
//! layout), output `[C_out, D', H', W']` with `D' = (D − 1)/stride + 1`.

use std::mem::MaybeUninit;

use rayon::prelude::*;

/// 3×3×3 convolution, zero padding 1, no bias.
pub(crate) fn conv3x3(
    input: &[f32],
    cin: usize,
    dims: [usize; 3],
    weight: &[f32],
    cout: usize,
    stride: usize,
) -> (Vec<f32>, [usize; 3]) {
    let [d, h, w] = dims;
    assert_eq!(input.len(), cin * d * h * w, "conv input size");
    let xp = pad_channels_last(input, cin, dims);
    conv3x3_padded(&xp, cin, dims, weight, cout, stride)
}

/// [`conv3x3`] of an input already padded by [`pad_sources`] (`cin` channels, unpadded
/// `dims`).
pub(crate) fn conv3x3_padded(
    xp: &[f32],
    cin: usize,
    dims: [usize; 3],
    weight: &[f32],
    cout: usize,
    stride: usize,
) -> (Vec<f32>, [usize; 3]) {
    let [d, h, w] = dims;
    assert_eq!(
        xp.len(),
        cin * (d + 2) * (h + 2) * (w + 2),
        "padded conv input size"
    );
    assert_eq!(weight.len(), cout * cin * 27, "conv weight size");
    let (hp, wp) = (h + 2, w + 2);
    let [od, oh, ow] = [out_len(d, stride), out_len(h, stride), out_len(w, stride)];

    let cb = block_size(cout);
    let nblk = cout.div_ceil(cb);
    // Weights regrouped as [block][k][ci][cb] (zero-filled past cout).
    let mut wb = vec![0f32; nblk * 27 * cin * cb];
    for co in 0..cout {
        let (blk, j) = (co / cb, co % cb);
        for ci in 0..cin {
            for k in 0..27 {
                wb[((blk * 27 + k) * cin + ci) * cb + j] = weight[(co * cin + ci) * 27 + k];
            }
        }
    }
    let offsets = tap_offsets(hp, wp, cin);

    // One rayon task per (z, y) output row: the kernel fills a channels-last row buffer (in
    // cache), which is then written channels-first into `out`. (A whole channels-last output
    // transposed afterwards cost a fifth of the 128³ forward: each channel's pass read the
    // whole buffer with a stride of `cout` floats.) Every element of `out` is written by
    // exactly one task, so it is not zeroed first (the memset was ~1 % of a 128³ forward).
    let n_out = od * oh * ow;
    let mut out = uninit_vec(cout * n_out);
    let out_ptr = SharedOut(out.as_mut_ptr().cast::<f32>());
    let kernel = select_kernel(cb);
    (0..od * oh).into_par_iter().for_each_init(
        || vec![0f32; ow * cout],
        |rowbuf, row| {
            let (z, y) = (row / oh, row % oh);
            let row_base = ((stride * z) * hp + stride * y) * wp * cin;
            let args = RowArgs {
                xp,
                wb: &wb,
                offsets: &offsets,
                cin,
                cout,
                cb,
                nblk,
                row_base,
                step: stride * cin,
                ow,
            };
            kernel(&args, rowbuf);
            for co in 0..cout {
                let dst = out_ptr.at(co * n_out + row * ow);
                for x in 0..ow {
                    // SAFETY: row `row` of channel `co` is `out[co·n_out + row·ow ..][..ow]`,
                    // inside `out` and written by this task only (tasks are distinct rows);
                    // `out` outlives the parallel loop and is not otherwise accessed during it.
                    unsafe { dst.add(x).write(rowbuf[x * cout + co]) };
                }
            }
        },
    );
    // SAFETY: the loop above wrote all `od·oh` rows of all `cout` channels.
    (unsafe { assume_init(out) }, [od, oh, ow])
}

/// A vector of `n` uninitialised floats, to be filled completely before [`assume_init`].
fn uninit_vec(n: usize) -> Vec<MaybeUninit<f32>> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: `MaybeUninit` needs no initialisation, and the capacity is `n`.
    unsafe { v.set_len(n) };
    v
}

/// # Safety
/// Every element of `v` must have been written.
unsafe fn assume_init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: `MaybeUninit<f32>` has the layout of `f32`; the caller guarantees every element
    // is initialised; pointer, length and capacity come from the same allocation.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast::<f32>(), v.len(), v.capacity()) }
}

/// The output buffer shared by the row tasks of [`conv3x3`], which write disjoint rows.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

// SAFETY: only used for disjoint writes from rayon tasks while the buffer is alive (conv3x3).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// Pointer `k` floats into the buffer (the method keeps closures capturing the whole
    /// `Sync` wrapper rather than its raw-pointer field).
    fn at(self, k: usize) -> *mut f32 {
        // SAFETY: callers pass offsets inside the buffer.
        unsafe { self.0.add(k) }
    }
}

/// Zero-padded (1 voxel each side) channels-last copy `[D+2][H+2][W+2][C]` of a channels-first
/// `[C][D][H][W]` volume.
pub(crate) fn pad_channels_last(input: &[f32], c: usize, dims: [usize; 3]) -> Vec<f32> {
    pad_sources(
        &[Src {
            data: input,
            c,
            op: Op::Id,
            up: false,
        }],
        dims,
    )
    .0
}

/// An element-wise map applied to a source while it is padded ([`pad_sources`]).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Op<'a> {
    /// The values as they are.
    Id,
    /// LeakyReLU (as [`crate::host_norm::lrelu`]).
    Lrelu,
    /// `LReLU((x − μ)·s)` with per-channel `(μ, s)` (as [`crate::host_norm::norm_lrelu`]).
    NormLrelu(&'a [(f32, f32)]),
}

/// One channels-first `[c][D][H][W]` input of [`pad_sources`]: `up` reads it nearest-×2
/// upsampled (then its dims are half the padded volume's).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Src<'a> {
    pub data: &'a [f32],
    pub c: usize,
    pub op: Op<'a>,
    pub up: bool,
}

/// Zero-padded channels-last copy `[D+2][H+2][W+2][C]` of the channel concatenation of
/// `srcs` (each mapped by its [`Op`], upsampled if asked), `dims = [D, H, W]`; returns the
/// buffer and `C`. Fusing the normalisation, the ×2 upsampling and the skip concatenation of
/// the U-Net into this copy saves one full pass (or an 8× larger tensor) per fused op.
pub(crate) fn pad_sources(srcs: &[Src<'_>], dims: [usize; 3]) -> (Vec<f32>, usize) {
    let [d, h, w] = dims;
    let c: usize = srcs.iter().map(|s| s.c).sum();
    for s in srcs {
        if s.up {
            assert!(
                d % 2 == 0 && h % 2 == 0 && w % 2 == 0,
                "upsampled source: odd dims {dims:?}"
            );
            assert_eq!(s.data.len() * 8, s.c * d * h * w, "upsampled source size");
        } else {
            assert_eq!(s.data.len(), s.c * d * h * w, "source size");
        }
        if let Op::NormLrelu(st) = s.op {
            assert_eq!(st.len(), s.c, "one (mean, scale) per channel");
        }
    }
    let slope = crate::host_norm::LRELU_SLOPE as f32;
    let (hp, wp) = (h + 2, w + 2);
    let plane = hp * wp * c;
    let mut xp = uninit_vec((d + 2) * plane);
    let zero = |s: &mut [MaybeUninit<f32>]| s.fill(MaybeUninit::new(0.0));
    xp.par_chunks_mut(plane).enumerate().for_each(|(zp, dst)| {
        if zp == 0 || zp == d + 1 {
            zero(dst);
            return;
        }
        let z = zp - 1;
        zero(&mut dst[..wp * c]);
        zero(&mut dst[(h + 1) * wp * c..]);
        // Contiguous writes, one sequential read stream per channel.
        for y in 0..h {
            let row = &mut dst[(y + 1) * wp * c..(y + 2) * wp * c];
            zero(&mut row[..c]);
            zero(&mut row[(w + 1) * c..]);
            let out = &mut row[c..(w + 1) * c];
            let mut c0 = 0;
            for s in srcs {
                let (sdims, zz, yy) = if s.up {
                    ([d / 2, h / 2, w / 2], z / 2, y / 2)
                } else {
                    (dims, z, y)
                };
                let sw = sdims[2];
                for ch in 0..s.c {
                    let src = &s.data[((ch * sdims[0] + zz) * sdims[1] + yy) * sw..][..sw];
                    let col = &mut out[c0 + ch..];
                    match s.op {
                        Op::Id => copy_col(col, c, src, s.up, |v| v),
                        Op::Lrelu => {
                            copy_col(col, c, src, s.up, |v| if v < 0.0 { v * slope } else { v })
                        }
                        Op::NormLrelu(st) => {
                            let (m, sc) = st[ch];
                            copy_col(col, c, src, s.up, |v| {
                                let y = (v - m) * sc;
                                if y >= 0.0 { y } else { y * slope }
                            })
                        }
                    }
                }
                c0 += s.c;
            }
        }
    });
    // SAFETY: every plane, row border, voxel border and interior channel was written above.
    (unsafe { assume_init(xp) }, c)
}

/// Writes `f(src)` (each value twice when `up`) into every `c`-th element of `col`.
#[inline(always)]
fn copy_col(col: &mut [MaybeUninit<f32>], c: usize, src: &[f32], up: bool, f: impl Fn(f32) -> f32) {
    if up {
        for (o, &v) in col.chunks_mut(2 * c).zip(src) {
            let y = f(v);
            o[0].write(y);
            o[c].write(y);
        }
    } else {
        for (o, &v) in col.iter_mut().step_by(c).zip(src) {
            o.write(f(v));
        }
    }
}

/// Offsets of the 27 taps in a padded channels-last buffer, `k = kd·9 + kh·3 + kw`.
fn tap_offsets(hp: usize, wp: usize, c: usize) -> [usize; 27] {
    let mut offsets = [0usize; 27];
    for kd in 0..3 {
        for kh in 0..3 {
            for kw in 0..3 {
                offsets[kd * 9 + kh * 3 + kw] = ((kd * hp + kh) * wp + kw) * c;
            }
        }
    }
    offsets
}

fn block_size(cout: usize) -> usize {
    match cout {
        c if c >= 64 => 64,
        c if c > 16 => 32,
        c if c > 8 => 16,
        _ => 8,
    }
}

struct RowArgs<'a> {
    xp: &'a [f32],
    wb: &'a [f32],
    offsets: &'a [usize; 27],
    cin: usize,
    cout: usize,
    cb: usize,
    nblk: usize,
    row_base: usize,
    step: usize,
    ow: usize,
}

type RowKernel = fn(&RowArgs<'_>, &mut [f32]);

/// One output row: `ow` voxels × `cout` channels, channels-last.
#[inline(always)]
fn row_generic<const CB: usize, const FMA: bool>(a: &RowArgs<'_>, dst: &mut [f32]) {
    debug_assert_eq!(a.cb, CB);
    for x in 0..a.ow {
        let base = a.row_base + x * a.step;
        for blk in 0..a.nblk {
            let mut acc = [0f32; CB];
            let wblk = &a.wb[blk * 27 * a.cin * CB..(blk + 1) * 27 * a.cin * CB];
            for (k, off) in a.offsets.iter().enumerate() {
                let xin = &a.xp[base + off..base + off + a.cin];
                let wk = &wblk[k * a.cin * CB..(k + 1) * a.cin * CB];
                for (ci, &v) in xin.iter().enumerate() {
                    let wrow: &[f32; CB] = wk[ci * CB..ci * CB + CB].try_into().expect("block");
                    for j in 0..CB {
                        acc[j] = if FMA {
                            v.mul_add(wrow[j], acc[j])
                        } else {
                            acc[j] + v * wrow[j]
                        };
                    }
                }
            }
            let c0 = blk * CB;
            let n = CB.min(a.cout - c0);
            dst[x * a.cout + c0..x * a.cout + c0 + n].copy_from_slice(&acc[..n]);
        }
    }
}

/// Explicit-SIMD row kernels: `XB` output voxels × `$lanes·NV` channels of accumulators in
/// registers; each weight vector is loaded once per `XB` voxels. `$name` is generated for
/// AVX-512 (16 lanes) and AVX2+FMA (8 lanes).
macro_rules! row_simd {
    ($name:ident, $feat:literal, $lanes:literal,
     $zero:ident, $load:ident, $store:ident, $set1:ident, $fmadd:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feat)]
        unsafe fn $name<const NV: usize, const XB: usize>(a: &RowArgs<'_>, dst: &mut [f32]) {
            use std::arch::x86_64::*;
            let cb = NV * $lanes;
            debug_assert_eq!(a.cb, cb);
            // SAFETY: every pointer below stays inside `a.xp` / `a.wb` (the padded input covers
            // each voxel's 27 neighbours; clamped voxel indices repeat the last valid one), and
            // the function's features are enabled, which `select_kernel` only picks when
            // detected.
            unsafe {
                let xp = a.xp.as_ptr();
                let mut x = 0;
                while x < a.ow {
                    let nx = (a.ow - x).min(XB);
                    for blk in 0..a.nblk {
                        let wblk = a.wb.as_ptr().add(blk * 27 * a.cin * cb);
                        let mut acc = [[$zero(); NV]; XB];
                        for (k, &off) in a.offsets.iter().enumerate() {
                            let wk = wblk.add(k * a.cin * cb);
                            let mut bases = [xp; XB];
                            for (i, b) in bases.iter_mut().enumerate() {
                                *b = xp.add(a.row_base + (x + i.min(nx - 1)) * a.step + off);
                            }
                            for ci in 0..a.cin {
                                let wrow = wk.add(ci * cb);
                                let mut wv = [$zero(); NV];
                                for (v, w) in wv.iter_mut().enumerate() {
                                    *w = $load(wrow.add($lanes * v));
                                }
                                for i in 0..XB {
                                    let bv = $set1(*bases[i].add(ci));
                                    for v in 0..NV {
                                        acc[i][v] = $fmadd(bv, wv[v], acc[i][v]);
                                    }
                                }
                            }
                        }
                        let c0 = blk * cb;
                        let n = cb.min(a.cout - c0);
                        for (i, acc_i) in acc.iter().enumerate().take(nx) {
                            let mut tmp = [0f32; 64];
                            for v in 0..NV {
                                $store(tmp.as_mut_ptr().add($lanes * v), acc_i[v]);
                            }
                            let o = (x + i) * a.cout + c0;
                            dst[o..o + n].copy_from_slice(&tmp[..n]);
                        }
                    }
                    x += XB;
                }
            }
        }
    };
}

row_simd!(
    row_avx512_blocked,
    "avx512f",
    16,
    _mm512_setzero_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_set1_ps,
    _mm512_fmadd_ps
);
row_simd!(
    row_avx2_blocked,
    "avx2,fma",
    8,
    _mm256_setzero_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_set1_ps,
    _mm256_fmadd_ps
);

macro_rules! kernels {
    ($($cb:literal => $avx512:ident, $avx2:ident, $plain:ident;)*) => {
        $(
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx2,fma")]
            unsafe fn $avx512(a: &RowArgs<'_>, dst: &mut [f32]) {
                row_generic::<$cb, true>(a, dst)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn $avx2(a: &RowArgs<'_>, dst: &mut [f32]) {
                row_generic::<$cb, true>(a, dst)
            }
            fn $plain(a: &RowArgs<'_>, dst: &mut [f32]) {
                row_generic::<$cb, false>(a, dst)
            }
        )*

        fn select_kernel(cb: usize) -> RowKernel {
            #[cfg(target_arch = "x86_64")]
            {
                let avx512 = std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("fma");
                let avx2 = std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma");
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F was detected just above. Voxels per block: 14 / 10 / 6
                    // (14–24 accumulators of the 32 zmm registers) ran the 128³ forward ~5 %
                    // faster than 8 / 6 / 4 (interleaved runs on the 2-core machine, 2026-12-13).
                    match cb {
                        16 => return |a, d| unsafe { row_avx512_blocked::<1, 14>(a, d) },
                        32 => return |a, d| unsafe { row_avx512_blocked::<2, 10>(a, d) },
                        64 => return |a, d| unsafe { row_avx512_blocked::<4, 6>(a, d) },
                        _ => {}
                    }
                }
                if avx2 && cb == 8 {
                    // SAFETY: AVX2 and FMA were detected above. 8 voxels × 1 ymm: the
                    // auto-vectorised 8-channel kernel took 30 % of a 64³ base-8 training step
                    // (many 8-channel convolutions at full resolution), this one ~8 %.
                    return |a, d| unsafe { row_avx2_blocked::<1, 8>(a, d) };
                }
                match cb {
                    $(
                        // SAFETY: the CPU features the functions enable were detected above.
                        $cb if avx512 => return |a, d| unsafe { $avx512(a, d) },
                        $cb if avx2 => return |a, d| unsafe { $avx2(a, d) },
                    )*
                    _ => {}
                }
            }
            match cb {
                $($cb => $plain,)*
                _ => unreachable!("block size {cb}"),
            }
        }
    };
}

kernels! {
    8 => row8_avx512, row8_avx2, row8_plain;
    16 => row16_avx512, row16_avx2, row16_plain;
    32 => row32_avx512, row32_avx2, row32_plain;
    64 => row64_avx512, row64_avx2, row64_plain;
}

/// Output size of [`conv3x3`] along one axis.
fn out_len(n: usize, stride: usize) -> usize {
    (n - 1) / stride + 1
}

/// Input gradient of [`conv3x3`]: `dy` `[C_out, D', H', W']` → `dx` `[C_in, D, H, W]`.
///
/// The adjoint of a zero-padded 3³ correlation is the correlation of `dy` with the spatially
/// flipped, in/out-swapped kernel. For stride 2, `dy` is first spread onto the even voxels of
/// the input grid (zero-stuffing), after which the same stride-1 formula holds
/// (`dx[i] = Σ_k dy_up[i + 1 − k] · w[k]`). Zero-stuffing spends 8× the multiply-adds of a
/// scatter, but only the three stride-2 layers take this path and it reuses the fast kernel.
pub(crate) fn conv3x3_input_grad(
    dy: &[f32],
    cout: usize,
    dims: [usize; 3],
    weight: &[f32],
    cin: usize,
    stride: usize,
) -> Vec<f32> {
    let [d, h, w] = dims;
    let [od, oh, ow] = [out_len(d, stride), out_len(h, stride), out_len(w, stride)];
    assert_eq!(dy.len(), cout * od * oh * ow, "conv output-gradient size");
    assert_eq!(weight.len(), cout * cin * 27, "conv weight size");
    let mut wt = vec![0f32; cin * cout * 27];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..27 {
                wt[(ci * cout + co) * 27 + (26 - k)] = weight[(co * cin + ci) * 27 + k];
            }
        }
    }
    if stride == 1 {
        return conv3x3(dy, cout, dims, &wt, cin, 1).0;
    }
    let mut up = vec![0f32; cout * d * h * w];
    up.par_chunks_mut(h * w).enumerate().for_each(|(cz, dst)| {
        let (c, z) = (cz / d, cz % d);
        if z % stride != 0 {
            return;
        }
        let src = &dy[(c * od + z / stride) * oh * ow..][..oh * ow];
        for y in 0..oh {
            for x in 0..ow {
                dst[stride * y * w + stride * x] = src[y * ow + x];
            }
        }
    });
    conv3x3(&up, cout, dims, &wt, cin, 1).0
}

/// Weight gradient of [`conv3x3`]: `dw[co][ci][k] = Σ_p x_pad[s·p + k][ci] · dy[co][p]` for
/// input `[C_in, D, H, W]` and output gradient `dy` `[C_out, D', H', W']`; returns
/// `[C_out, C_in, 3, 3, 3]`.
///
/// Why hand-written: burn's default `conv3d_weight_backward` runs a convolution whose *kernel*
/// is the whole output volume (im2col over 64³), seconds per layer on two cores. Here the input
/// is padded channels-last and `dy` made channels-last (zero-filled to a multiple of the
/// channel block); every output row accumulates a `C_in-block × C_out-block` tile in registers
/// per tap, flushed into a per-task `[block][k][ci][cb]` accumulator; tasks are contiguous row
/// ranges and their accumulators are summed at the end.
pub(crate) fn conv3x3_weight_grad(
    input: &[f32],
    cin: usize,
    dims: [usize; 3],
    dy: &[f32],
    cout: usize,
    stride: usize,
) -> Vec<f32> {
    weight_grad_with(
        select_dw_kernel(block_size(cout)),
        input,
        cin,
        dims,
        dy,
        cout,
        stride,
    )
}

/// [`conv3x3_weight_grad`] with a given row kernel and its channel block.
fn weight_grad_with(
    (kernel, cb): (DwKernel, usize),
    input: &[f32],
    cin: usize,
    dims: [usize; 3],
    dy: &[f32],
    cout: usize,
    stride: usize,
) -> Vec<f32> {
    let [d, h, w] = dims;
    let [od, oh, ow] = [out_len(d, stride), out_len(h, stride), out_len(w, stride)];
    assert_eq!(input.len(), cin * d * h * w, "conv input size");
    assert_eq!(dy.len(), cout * od * oh * ow, "conv output-gradient size");
    let (hp, wp) = (h + 2, w + 2);
    let xp = pad_channels_last(input, cin, dims);
    let offsets = tap_offsets(hp, wp, cin);
    let nblk = cout.div_ceil(cb);
    let coutp = nblk * cb;

    // dy channels-last, [P][coutp], zero past cout.
    let n_out = od * oh * ow;
    let mut dyc = vec![0f32; n_out * coutp];
    dyc.par_chunks_mut(ow * coutp)
        .enumerate()
        .for_each(|(row, dst)| {
            for co in 0..cout {
                let src = &dy[co * n_out + row * ow..][..ow];
                for (x, &v) in src.iter().enumerate() {
                    dst[x * coutp + co] = v;
                }
            }
        });

    let rows = od * oh;
    let tasks = (rayon::current_num_threads() * 4).clamp(1, rows);
    let len = nblk * 27 * cin * cb;
    let acc = (0..tasks)
        .into_par_iter()
        .map(|t| {
            let mut acc = vec![0f32; len];
            for row in rows * t / tasks..rows * (t + 1) / tasks {
                let (z, y) = (row / oh, row % oh);
                let args = DwArgs {
                    xp: &xp,
                    dyc: &dyc,
                    offsets: &offsets,
                    cin,
                    coutp,
                    nblk,
                    row_base: ((stride * z) * hp + stride * y) * wp * cin,
                    dy_base: row * ow * coutp,
                    step: stride * cin,
                    ow,
                };
                kernel(&args, &mut acc);
            }
            acc
        })
        .reduce_with(|mut a, b| {
            a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
            a
        })
        .unwrap_or_else(|| vec![0f32; len]);

    let mut dw = vec![0f32; cout * cin * 27];
    for co in 0..cout {
        let (blk, j) = (co / cb, co % cb);
        for ci in 0..cin {
            for k in 0..27 {
                dw[(co * cin + ci) * 27 + k] = acc[((blk * 27 + k) * cin + ci) * cb + j];
            }
        }
    }
    dw
}

struct DwArgs<'a> {
    xp: &'a [f32],
    dyc: &'a [f32],
    offsets: &'a [usize; 27],
    cin: usize,
    coutp: usize,
    nblk: usize,
    row_base: usize,
    dy_base: usize,
    step: usize,
    ow: usize,
}

type DwKernel = fn(&DwArgs<'_>, &mut [f32]);

/// Portable fallback (no AVX2/AVX-512) of the row kernel: for every tap and `CIB` input channels, a
/// `CIB × CB` tile of sums over the row's voxels, added into `acc` (`[block][k][ci][CB]`).
fn dw_row_generic<const CB: usize, const CIB: usize>(a: &DwArgs<'_>, acc: &mut [f32]) {
    let cin = a.cin;
    let main = cin - cin % CIB;
    let fma = |x: f32, y: f32, z: f32| z + x * y;
    for blk in 0..a.nblk {
        let dy0 = a.dy_base + blk * CB;
        for (k, &off) in a.offsets.iter().enumerate() {
            let accb = &mut acc[(blk * 27 + k) * cin * CB..][..cin * CB];
            let mut ci0 = 0;
            while ci0 < main {
                let mut tile = [[0f32; CB]; CIB];
                for x in 0..a.ow {
                    let dv: &[f32; CB] = a.dyc[dy0 + x * a.coutp..][..CB].try_into().expect("cb");
                    let xb = a.row_base + x * a.step + off + ci0;
                    let xv: &[f32; CIB] = a.xp[xb..xb + CIB].try_into().expect("cib");
                    for i in 0..CIB {
                        for j in 0..CB {
                            tile[i][j] = fma(xv[i], dv[j], tile[i][j]);
                        }
                    }
                }
                for (i, t) in tile.iter().enumerate() {
                    let dst = &mut accb[(ci0 + i) * CB..][..CB];
                    for j in 0..CB {
                        dst[j] += t[j];
                    }
                }
                ci0 += CIB;
            }
            for ci in main..cin {
                let mut t = [0f32; CB];
                for x in 0..a.ow {
                    let dv: &[f32; CB] = a.dyc[dy0 + x * a.coutp..][..CB].try_into().expect("cb");
                    let v = a.xp[a.row_base + x * a.step + off + ci];
                    for j in 0..CB {
                        t[j] = fma(v, dv[j], t[j]);
                    }
                }
                let dst = &mut accb[ci * CB..][..CB];
                for j in 0..CB {
                    dst[j] += t[j];
                }
            }
        }
    }
}

/// Explicit-SIMD weight-gradient row kernels (`$lanes`-wide vectors, `NV` of them per
/// channel block): LLVM vectorised [`dw_row_generic`] across the tile with gathers (39 % of a
/// 64³ base-8 training step profile for the 16-channel kernel alone; all of these ~8 %).
/// `CIB × NV` accumulators stay in registers over the row's voxels; `dy` vectors are loaded
/// once per voxel and reused for the `CIB` broadcast input values.
macro_rules! dw_simd {
    ($row:ident, $tiles:ident, $feat:literal, $lanes:literal,
     $zero:ident, $load:ident, $store:ident, $set1:ident, $fmadd:ident, $add:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feat)]
        unsafe fn $tiles<const NV: usize, const CIB: usize>(
            a: &DwArgs<'_>,
            acc: &mut [f32],
            blk: usize,
            k: usize,
            ci_lo: usize,
            ci_hi: usize,
        ) {
            use std::arch::x86_64::*;
            let cb = NV * $lanes;
            let cin = a.cin;
            debug_assert!(a.row_base + (a.ow - 1) * a.step + a.offsets[k] + cin <= a.xp.len());
            debug_assert!(a.dy_base + (a.ow - 1) * a.coutp + (blk + 1) * cb <= a.dyc.len());
            debug_assert!(((blk * 27 + k) * cin + ci_hi) * cb <= acc.len());
            // SAFETY: the asserts above bound every pointer: x reads stay inside the padded
            // row neighbourhood, dy reads inside the row's channels-last block, acc inside the
            // (blk, k) slab; the caller checked the CPU features.
            unsafe {
                let accb = acc.as_mut_ptr().add((blk * 27 + k) * cin * cb);
                let x0 = a.xp.as_ptr().add(a.row_base + a.offsets[k]);
                let d0 = a.dyc.as_ptr().add(a.dy_base + blk * cb);
                let mut ci0 = ci_lo;
                while ci0 + CIB <= ci_hi {
                    let mut t = [[$zero(); NV]; CIB];
                    let mut xptr = x0.add(ci0);
                    let mut dptr = d0;
                    for _ in 0..a.ow {
                        let mut dv = [$zero(); NV];
                        for (v, d) in dv.iter_mut().enumerate() {
                            *d = $load(dptr.add(v * $lanes));
                        }
                        for (i, ti) in t.iter_mut().enumerate() {
                            let b = $set1(*xptr.add(i));
                            for v in 0..NV {
                                ti[v] = $fmadd(b, dv[v], ti[v]);
                            }
                        }
                        xptr = xptr.add(a.step);
                        dptr = dptr.add(a.coutp);
                    }
                    for (i, ti) in t.iter().enumerate() {
                        let dst = accb.add((ci0 + i) * cb);
                        for v in 0..NV {
                            let p = dst.add(v * $lanes);
                            $store(p, $add($load(p), ti[v]));
                        }
                    }
                    ci0 += CIB;
                }
            }
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feat)]
        unsafe fn $row<const NV: usize, const CIB: usize>(a: &DwArgs<'_>, acc: &mut [f32]) {
            let main = a.cin - a.cin % CIB;
            for blk in 0..a.nblk {
                for k in 0..27 {
                    // SAFETY: same features as this function.
                    unsafe {
                        $tiles::<NV, CIB>(a, acc, blk, k, 0, main);
                        $tiles::<NV, 1>(a, acc, blk, k, main, a.cin);
                    }
                }
            }
        }
    };
}

dw_simd!(
    dw_row_avx512,
    dw_tiles_avx512,
    "avx512f",
    16,
    _mm512_setzero_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps
);
dw_simd!(
    dw_row_avx2,
    dw_tiles_avx2,
    "avx2,fma",
    8,
    _mm256_setzero_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps
);

/// The weight-gradient kernel for channel block `cb`, and the block it actually uses (AVX-512
/// works on 16-lane vectors, so blocks of 8 are widened to 16; `dy` is zero-filled there).
fn select_dw_kernel(cb: usize) -> (DwKernel, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let fma = std::arch::is_x86_feature_detected!("fma");
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was detected just above. Tile heights keep CIB·NV + NV ≤ 32 zmm.
            return match cb {
                8 | 16 => (|a, d| unsafe { dw_row_avx512::<1, 8>(a, d) }, 16),
                32 => (|a, d| unsafe { dw_row_avx512::<2, 8>(a, d) }, 32),
                _ => (|a, d| unsafe { dw_row_avx512::<4, 4>(a, d) }, 64),
            };
        }
        if std::arch::is_x86_feature_detected!("avx2") && fma {
            // SAFETY: AVX2 and FMA were detected just above. CIB·NV + NV ≤ 16 ymm.
            return match cb {
                8 => (|a, d| unsafe { dw_row_avx2::<1, 8>(a, d) }, 8),
                16 => (|a, d| unsafe { dw_row_avx2::<2, 4>(a, d) }, 16),
                32 => (|a, d| unsafe { dw_row_avx2::<4, 2>(a, d) }, 32),
                _ => (|a, d| unsafe { dw_row_avx2::<8, 1>(a, d) }, 64),
            };
        }
    }
    let k: DwKernel = match cb {
        8 => dw_row_generic::<8, 4>,
        16 => dw_row_generic::<16, 4>,
        32 => dw_row_generic::<32, 2>,
        _ => dw_row_generic::<64, 1>,
    };
    (k, cb)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Naive reference convolution.
    fn naive(
        input: &[f32],
        cin: usize,
        dims: [usize; 3],
        weight: &[f32],
        cout: usize,
        s: usize,
    ) -> Vec<f32> {
        let [d, h, w] = dims;
        let (od, oh, ow) = ((d - 1) / s + 1, (h - 1) / s + 1, (w - 1) / s + 1);
        let mut out = vec![0f32; cout * od * oh * ow];
        for co in 0..cout {
            for z in 0..od {
                for y in 0..oh {
                    for x in 0..ow {
                        let mut acc = 0f64;
                        for ci in 0..cin {
                            for kd in 0..3 {
                                for kh in 0..3 {
                                    for kw in 0..3 {
                                        let (iz, iy, ix) = (
                                            (s * z + kd) as i64 - 1,
                                            (s * y + kh) as i64 - 1,
                                            (s * x + kw) as i64 - 1,
                                        );
                                        if iz < 0
                                            || iy < 0
                                            || ix < 0
                                            || iz >= d as i64
                                            || iy >= h as i64
                                            || ix >= w as i64
                                        {
                                            continue;
                                        }
                                        let v = input[((ci * d + iz as usize) * h + iy as usize)
                                            * w
                                            + ix as usize];
                                        let wt =
                                            weight[(co * cin + ci) * 27 + kd * 9 + kh * 3 + kw];
                                        acc += v as f64 * wt as f64;
                                    }
                                }
                            }
                        }
                        out[((co * od + z) * oh + y) * ow + x] = acc as f32;
                    }
                }
            }
        }
        out
    }

    /// Naive weight gradient `dw[co][ci][k] = Σ_p x[s·p + k − 1][ci] · dy[co][p]` (f64).
    fn naive_dw(
        input: &[f32],
        cin: usize,
        dims: [usize; 3],
        dy: &[f32],
        cout: usize,
        s: usize,
    ) -> Vec<f32> {
        let [d, h, w] = dims;
        let (od, oh, ow) = ((d - 1) / s + 1, (h - 1) / s + 1, (w - 1) / s + 1);
        let mut dw = vec![0f64; cout * cin * 27];
        for co in 0..cout {
            for ci in 0..cin {
                for k in 0..27 {
                    let (kd, kh, kw) = (k / 9, (k / 3) % 3, k % 3);
                    let mut acc = 0f64;
                    for z in 0..od {
                        for y in 0..oh {
                            for x in 0..ow {
                                let (iz, iy, ix) = (
                                    (s * z + kd) as i64 - 1,
                                    (s * y + kh) as i64 - 1,
                                    (s * x + kw) as i64 - 1,
                                );
                                if iz < 0
                                    || iy < 0
                                    || ix < 0
                                    || iz >= d as i64
                                    || iy >= h as i64
                                    || ix >= w as i64
                                {
                                    continue;
                                }
                                let v = input
                                    [((ci * d + iz as usize) * h + iy as usize) * w + ix as usize];
                                acc += v as f64 * dy[((co * od + z) * oh + y) * ow + x] as f64;
                            }
                        }
                    }
                    dw[(co * cin + ci) * 27 + k] = acc;
                }
            }
        }
        dw.into_iter().map(|v| v as f32).collect()
    }

    /// Naive input gradient: the adjoint of [`naive`], scattered (f64).
    fn naive_dx(
        dy: &[f32],
        cout: usize,
        dims: [usize; 3],
        weight: &[f32],
        cin: usize,
        s: usize,
    ) -> Vec<f32> {
        let [d, h, w] = dims;
        let (od, oh, ow) = ((d - 1) / s + 1, (h - 1) / s + 1, (w - 1) / s + 1);
        let mut dx = vec![0f64; cin * d * h * w];
        for co in 0..cout {
            for z in 0..od {
                for y in 0..oh {
                    for x in 0..ow {
                        let g = dy[((co * od + z) * oh + y) * ow + x] as f64;
                        for ci in 0..cin {
                            for k in 0..27 {
                                let (kd, kh, kw) = (k / 9, (k / 3) % 3, k % 3);
                                let (iz, iy, ix) = (
                                    (s * z + kd) as i64 - 1,
                                    (s * y + kh) as i64 - 1,
                                    (s * x + kw) as i64 - 1,
                                );
                                if iz < 0
                                    || iy < 0
                                    || ix < 0
                                    || iz >= d as i64
                                    || iy >= h as i64
                                    || ix >= w as i64
                                {
                                    continue;
                                }
                                dx[((ci * d + iz as usize) * h + iy as usize) * w + ix as usize] +=
                                    g * weight[(co * cin + ci) * 27 + k] as f64;
                            }
                        }
                    }
                }
            }
        }
        dx.into_iter().map(|v| v as f32).collect()
    }

    /// Every weight-gradient kernel this CPU can run, with each channel block it supports.
    fn dw_kernels() -> Vec<(&'static str, (DwKernel, usize))> {
        let mut v: Vec<(&'static str, (DwKernel, usize))> = vec![
            ("generic8", (dw_row_generic::<8, 4>, 8)),
            ("generic16", (dw_row_generic::<16, 4>, 16)),
            ("generic32", (dw_row_generic::<32, 2>, 32)),
            ("generic64", (dw_row_generic::<64, 1>, 64)),
        ];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: features detected just above.
                v.push(("avx2_8", (|a, d| unsafe { dw_row_avx2::<1, 8>(a, d) }, 8)));
                v.push(("avx2_16", (|a, d| unsafe { dw_row_avx2::<2, 4>(a, d) }, 16)));
                v.push(("avx2_32", (|a, d| unsafe { dw_row_avx2::<4, 2>(a, d) }, 32)));
                v.push(("avx2_64", (|a, d| unsafe { dw_row_avx2::<8, 1>(a, d) }, 64)));
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: feature detected just above.
                v.push((
                    "avx512_16",
                    (|a, d| unsafe { dw_row_avx512::<1, 8>(a, d) }, 16),
                ));
                v.push((
                    "avx512_32",
                    (|a, d| unsafe { dw_row_avx512::<2, 8>(a, d) }, 32),
                ));
                v.push((
                    "avx512_64",
                    (|a, d| unsafe { dw_row_avx512::<4, 4>(a, d) }, 64),
                ));
            }
        }
        v
    }

    fn max_rel(a: &[f32], b: &[f32]) -> f32 {
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
            / scale
    }

    #[test]
    fn weight_gradient_matches_naive_for_every_kernel() {
        for (cin, cout, dims, s) in [
            (1, 8, [5, 6, 7], 1),
            (9, 12, [6, 5, 5], 2),
            (5, 40, [4, 5, 6], 1),
            (3, 70, [5, 4, 3], 2),
        ] {
            let n: usize = dims.iter().product();
            let od: usize = dims.iter().map(|&v| (v - 1) / s + 1).product();
            let input: Vec<f32> = (0..cin * n).map(|i| ((i as f32) * 0.37).sin()).collect();
            let dy: Vec<f32> = (0..cout * od).map(|i| ((i as f32) * 0.23).cos()).collect();
            let want = naive_dw(&input, cin, dims, &dy, cout, s);
            for (name, k) in dw_kernels() {
                let got = weight_grad_with(k, &input, cin, dims, &dy, cout, s);
                let d = max_rel(&got, &want);
                assert!(d < 1e-5, "{name}: cin {cin} cout {cout} stride {s}: {d}");
            }
            let d = max_rel(&conv3x3_weight_grad(&input, cin, dims, &dy, cout, s), &want);
            assert!(
                d < 1e-5,
                "selected kernel: cin {cin} cout {cout} stride {s}: {d}"
            );
        }
    }

    #[test]
    fn input_gradient_matches_naive() {
        for (cin, cout, dims, s) in [
            (2, 8, [5, 6, 7], 1),
            (9, 12, [6, 5, 5], 2),
            (4, 3, [7, 7, 4], 2),
        ] {
            let od: usize = dims.iter().map(|&v| (v - 1) / s + 1).product();
            let dy: Vec<f32> = (0..cout * od).map(|i| ((i as f32) * 0.23).cos()).collect();
            let weight: Vec<f32> = (0..cout * cin * 27)
                .map(|i| ((i as f32) * 0.11).sin() * 0.2)
                .collect();
            let got = conv3x3_input_grad(&dy, cout, dims, &weight, cin, s);
            let want = naive_dx(&dy, cout, dims, &weight, cin, s);
            let d = max_rel(&got, &want);
            assert!(d < 1e-5, "cin {cin} cout {cout} stride {s}: {d}");
        }
    }

    #[test]
    fn matches_naive_convolution() {
        for (cin, cout, dims, s) in [
            (1, 8, [6, 5, 7], 1),
            (3, 20, [6, 6, 6], 2),
            (5, 70, [4, 6, 5], 1),
            (16, 16, [5, 4, 6], 2),
        ] {
            let n: usize = dims.iter().product();
            let input: Vec<f32> = (0..cin * n).map(|i| ((i as f32) * 0.37).sin()).collect();
            let weight: Vec<f32> = (0..cout * cin * 27)
                .map(|i| ((i as f32) * 0.11).cos() * 0.2)
                .collect();
            let (got, _) = conv3x3(&input, cin, dims, &weight, cout, s);
            let want = naive(&input, cin, dims, &weight, cout, s);
            let d = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-4, "cin {cin} cout {cout} stride {s}: {d}");
        }
    }
}
