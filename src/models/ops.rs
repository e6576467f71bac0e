//! Fused kernels for the CPU inference hot paths, as candle custom ops (no backward: inference only;
//! the training kernels, with their backward, are in train_ops.rs).
//!
//! Profiling the DINOv2 backbone showed ~17 % of the time in libm's scalar `erff` (exact GELU),
//! so GELU gets a branch-free rational approximation of erf that the compiler vectorises. The
//! predictor's attention (16 heads × 8 dims over 72 tokens) is dominated by op overhead and
//! temporaries in candle's composition (three head-split copies, a [B,H,L,L] logits tensor, a
//! scalar-`expf` softmax, a transpose copy), so it gets one fused kernel reading the packed qkv.
//!
//! The crate is compiled for baseline x86-64 (SSE2), so the compiler vectorises these loops
//! 4 lanes wide; each kernel is also compiled with AVX-512 (and AVX2+FMA) enabled and picked at
//! run time. No fast-math: mul and add are not contracted into FMA, so every variant gives the
//! same bits.
//!
//! Every op falls back to candle's own ops on other devices and dtypes (the CUDA build).

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

/// erf(x) ≈ x·P(x²)/Q(x²) on x clamped to [−4, 4] (beyond that erf is ±1 in f32). The rational
/// form is the classic single-precision one (as in Eigen); max abs error ≈ 4e-7 (a few f32 ulps near ±1), checked in tests.
#[inline(always)]
pub fn erf_f32(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_600_1e-3;
    p = p * x2 + -1.609_603_3e-2;
    let mut q = -1.456_607_2e-5_f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_4e-3;
    q = q * x2 + -1.426_474e-2;
    x * p / q
}

#[inline(always)]
pub(crate) fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// Defines `$name(args)` that runs the `#[inline(always)]` body `$generic(args)` compiled with
/// AVX-512 or AVX2+FMA when the CPU has them (checked once per call; the check is cached by std).
macro_rules! simd_dispatch {
    ($name:ident => $generic:ident $(::<$t:tt>)? ( $($arg:ident : $ty:ty),* )) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                unsafe fn v4($($arg: $ty),*) { $generic $(::<$t>)? ($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) { $generic $(::<$t>)? ($($arg),*) }
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512vl")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512bw")
                {
                    // SAFETY: the CPU has every feature v4 is compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above, for v3.
                    return unsafe { v3($($arg),*) };
                }
            }
            $generic $(::<$t>)? ($($arg),*)
        }
    };
}
pub(crate) use simd_dispatch;

/// e^x, branch-free so it vectorises (libm's `expf` is a scalar call; it was 5 % of the encoder's
/// time inside candle's softmax). Cephes' single-precision scheme: x = n·ln2 + r with |r| ≤ ln2/2
/// (ln2 split in two for an exact reduction), a degree-6 polynomial for e^r, and 2^n put straight
/// into the exponent bits. Relative error ≤ 2e-7 on the clamped range (unit test); inputs below
/// −87.3 give ~1e-38 instead of a denormal or 0, which softmax cannot tell apart.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    // round-to-nearest of x·log2(e) with the 1.5·2²³ trick (plain adds, no rounding instruction)
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let y = p * r * r + r + 1.0;
    // n is in [-126, 128) here, so n + 127 is a valid biased exponent
    let bits = (t.to_bits() as i32 - SHIFT.to_bits() as i32 + 127) << 23;
    y * f32::from_bits(bits as u32)
}

/// The values of a contiguous f32 CPU input of the op `op` (every op here is f32, contiguous).
fn f32_contiguous<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("{op}: f32 only")
    };
    let Some((start, end)) = l.contiguous_offsets() else {
        candle_core::bail!("{op}: contiguous input only")
    };
    Ok(&data[start..end])
}

#[inline(always)]
fn gelu_slice_generic(o: &mut [f32], i: &[f32]) {
    for (o, &x) in o.iter_mut().zip(i) {
        *o = gelu_f32(x);
    }
}
simd_dispatch!(gelu_slice => gelu_slice_generic(o: &mut [f32], i: &[f32]));

/// One row block of `gelu(x + bias)`: `i` holds whole rows of `bias.len()` values.
#[inline(always)]
fn bias_gelu_rows_generic(o: &mut [f32], i: &[f32], bias: &[f32]) {
    for (o, i) in o
        .chunks_exact_mut(bias.len())
        .zip(i.chunks_exact(bias.len()))
    {
        for ((o, &x), &b) in o.iter_mut().zip(i).zip(bias) {
            *o = gelu_f32(x + b);
        }
    }
}
simd_dispatch!(bias_gelu_rows => bias_gelu_rows_generic(o: &mut [f32], i: &[f32], bias: &[f32]));

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "gelu-erf-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let data = f32_contiguous("gelu-erf-fast", s, l)?;
        let src = data;
        let mut out = output_buffer(src.len());
        out.par_chunks_mut(1 << 14)
            .zip(src.par_chunks(1 << 14))
            .for_each(|(o, i)| {
                gelu_slice(o, i);
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Exact-form GELU 0.5·x·(1 + erf(x/√2)). Inference only (no backward): f32 CPU tensors take the
/// fused kernel, anything else candle's `gelu_erf`.
pub fn gelu_erf_inference(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&GeluErf)
    } else {
        x.gelu_erf()
    }
}

/// `gelu(x + bias)` in one pass over x (the FFN's fc1 output, the largest activation of the
/// predictor: [B·L, 2048]); saves the bias-add temporary and one sweep over memory.
struct BiasGelu;

impl CustomOp2 for BiasGelu {
    fn name(&self) -> &'static str {
        "bias-gelu-erf-fast"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous("bias-gelu-erf-fast", s1, l1)?;
        let bias = f32_contiguous("bias-gelu-erf-fast", s2, l2)?;
        let m = bias.len();
        if m == 0 || x.len() % m != 0 {
            candle_core::bail!(
                "bias-gelu-erf-fast: bias of {m} does not divide {}",
                x.len()
            );
        }
        let rows = (1usize << 14).div_ceil(m).max(1) * m;
        let mut out = output_buffer(x.len());
        out.par_chunks_mut(rows)
            .zip(x.par_chunks(rows))
            .for_each(|(o, i)| bias_gelu_rows(o, i, bias));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `gelu_erf(x + bias)` over the last axis, inference only. F32 CPU takes the fused kernel, the
/// rest candle's ops.
pub fn bias_gelu_erf_inference(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && bias.dtype() == DType::F32 {
        x.contiguous()?
            .apply_op2_no_bwd(&bias.contiguous()?, &BiasGelu)
    } else {
        gelu_erf_inference(&x.broadcast_add(bias)?)
    }
}

/// Self-attention over a packed projection, softmax(q·kᵀ·scale)·v per head, straight from
/// `qkv` [B,L,3D] (row blocks q | k | v, heads contiguous hd-wide column chunks, as torch's
/// MultiheadAttention and DINOv2 pack them) to the merged heads [B,L,D] that the output
/// projection takes. Samples run in parallel; softmax uses `exp_f32`.
struct PackedAttention {
    heads: usize,
    scale: f32,
}

/// One head of one sample, written transposed: `ot[c·l + i]` = output feature c of query i.
/// Everything is laid out with the query index i innermost (qᵀ [hd][L], logitsᵀ [L_k][L_q],
/// oᵀ [hd][L]), so every loop, the softmax's max and sum included, is an element-wise sweep over
/// queries that the compiler vectorises; row-wise reductions over keys would be serial (float
/// sums are not reassociated) and a head width of 8 is too short a vector.
#[inline(always)]
fn attention_head_generic(
    qkv: &[f32],
    ot: &mut [f32],
    l: usize,
    heads: usize,
    h: usize,
    scale: f32,
) {
    let d = qkv.len() / l / 3;
    let hd = d / heads;
    let mut qt = vec![0f32; hd * l];
    let mut st = vec![0f32; l * l];
    let mut m = vec![f32::NEG_INFINITY; l];
    let mut sum = vec![0f32; l];
    let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
    for i in 0..l {
        for c in 0..hd {
            qt[c * l + i] = qkv[i * 3 * d + qo + c] * scale;
        }
    }
    // logitsᵀ[j][i] = Σ_c k[j][c] · q[i][c]
    for j in 0..l {
        let kj = &qkv[j * 3 * d + ko..j * 3 * d + ko + hd];
        let row = &mut st[j * l..(j + 1) * l];
        for (c, &k) in kj.iter().enumerate() {
            for (s, &q) in row.iter_mut().zip(&qt[c * l..(c + 1) * l]) {
                *s += k * q;
            }
        }
    }
    for row in st.chunks_exact(l) {
        for (m, &x) in m.iter_mut().zip(row) {
            *m = if x > *m { x } else { *m };
        }
    }
    for row in st.chunks_exact_mut(l) {
        for ((x, &m), s) in row.iter_mut().zip(&m).zip(sum.iter_mut()) {
            *x = exp_f32(*x - m);
            *s += *x;
        }
    }
    // oᵀ[c][i] = Σ_j v[j][c] · p[i][j]
    ot.fill(0.0);
    for (j, row) in st.chunks_exact(l).enumerate() {
        let vj = &qkv[j * 3 * d + vo..j * 3 * d + vo + hd];
        for (c, &v) in vj.iter().enumerate() {
            for (o, &p) in ot[c * l..(c + 1) * l].iter_mut().zip(row) {
                *o += v * p;
            }
        }
    }
    for c in 0..hd {
        for (o, &s) in ot[c * l..(c + 1) * l].iter_mut().zip(&sum) {
            *o /= s;
        }
    }
}
simd_dispatch!(attention_head => attention_head_generic(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32));

/// One head (see [`attention_head_generic`]), through `small_attention`'s AVX-512 kernel where
/// the CPU and the head width have one.
fn attention_one_head(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32) {
    if !super::small_attention::head(qkv, ot, l, heads, h, scale) {
        attention_head(qkv, ot, l, heads, h, scale)
    }
}

/// Writes one head's transposed output into the merged-heads rows of its sample.
fn scatter_head(ot: &[f32], out: &mut [f32], l: usize, heads: usize, h: usize) {
    let d = out.len() / l;
    let hd = d / heads;
    for i in 0..l {
        for c in 0..hd {
            out[i * d + h * hd + c] = ot[c * l + i];
        }
    }
}

impl CustomOp1 for PackedAttention {
    fn name(&self) -> &'static str {
        "packed-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, lay: &Layout) -> Result<(CpuStorage, Shape)> {
        let data = f32_contiguous("packed-attention", s, lay)?;
        let (b, l, d3) = lay.shape().dims3()?;
        let d = d3 / 3;
        if d3 % 3 != 0 || d % self.heads != 0 {
            candle_core::bail!("packed-attention: width {d3} is not 3 × heads × head_dim");
        }
        let src = data;
        let heads = self.heads;
        let hd = d / heads;
        let mut out = output_buffer(b * l * d);
        if b >= 2 * rayon::current_num_threads() {
            // enough samples to keep every thread busy: one task per sample
            out.par_chunks_mut(l * d)
                .zip(src.par_chunks(l * d3))
                .for_each(|(o, x)| {
                    let mut ot = vec![0f32; hd * l];
                    for h in 0..heads {
                        attention_one_head(x, &mut ot, l, heads, h, self.scale);
                        scatter_head(&ot, o, l, heads, h);
                    }
                });
        } else {
            // small batches (a batch-1 rollout): one task per (sample, head)
            let per_head: Vec<Vec<f32>> = (0..b * heads)
                .into_par_iter()
                .map(|t| {
                    let mut ot = vec![0f32; hd * l];
                    let x = &src[(t / heads) * l * d3..(t / heads + 1) * l * d3];
                    attention_one_head(x, &mut ot, l, heads, t % heads, self.scale);
                    ot
                })
                .collect();
            for (t, ot) in per_head.iter().enumerate() {
                let o = &mut out[(t / heads) * l * d..(t / heads + 1) * l * d];
                scatter_head(ot, o, l, heads, t % heads);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, l, d))))
    }
}

/// The same computation from candle's ops: the fallback for other devices and dtypes, and the
/// reference of the kernel's unit test.
pub fn packed_attention_reference(qkv: &Tensor, heads: usize, scale: f64) -> Result<Tensor> {
    let (b, l, d3) = qkv.dims3()?;
    let (d, hd) = (d3 / 3, d3 / 3 / heads);
    let qkv = qkv
        .reshape((b, l, 3, heads, hd))?
        .permute((2, 0, 3, 1, 4))?;
    let q = (qkv.get(0)?.contiguous()? * scale)?;
    let k = qkv.get(1)?.contiguous()?;
    let v = qkv.get(2)?.contiguous()?;
    let att = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
    att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d))
}

/// Self-attention from a packed `qkv` [B,L,3D] to merged heads [B,L,D], logits scaled by
/// `scale`. Inference only: F32 CPU runs the fused kernel, anything else
/// [`packed_attention_reference`].
pub fn packed_attention_inference(qkv: &Tensor, heads: usize, scale: f64) -> Result<Tensor> {
    if qkv.device().is_cpu() && qkv.dtype() == DType::F32 {
        qkv.contiguous()?.apply_op1_no_bwd(&PackedAttention {
            heads,
            scale: scale as f32,
        })
    } else {
        packed_attention_reference(qkv, heads, scale)
    }
}

// ------------------------------------------------------------------------------------------------
// DINOv2's attention pieces (head width 64: GEMM does the products, these do the glue)

/// Row softmax: max and sum with eight accumulators (vectorised reductions), `exp_f32`.
#[inline(always)]
fn softmax_rows_generic(o: &mut [f32], i: &[f32], n: usize) {
    for (o, x) in o.chunks_exact_mut(n).zip(i.chunks_exact(n)) {
        let n8 = n / 8 * 8;
        let mut m8 = [f32::NEG_INFINITY; 8];
        for c in x[..n8].chunks_exact(8) {
            for k in 0..8 {
                m8[k] = if c[k] > m8[k] { c[k] } else { m8[k] };
            }
        }
        let mut m = m8.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for &v in &x[n8..] {
            m = m.max(v);
        }
        let mut s8 = [0f32; 8];
        for (oc, xc) in o[..n8].chunks_exact_mut(8).zip(x[..n8].chunks_exact(8)) {
            for k in 0..8 {
                oc[k] = exp_f32(xc[k] - m);
                s8[k] += oc[k];
            }
        }
        let mut sum: f32 = s8.iter().sum();
        for (o, &v) in o[n8..].iter_mut().zip(&x[n8..]) {
            *o = exp_f32(v - m);
            sum += *o;
        }
        let inv = 1.0 / sum;
        for o in o.iter_mut() {
            *o *= inv;
        }
    }
}
simd_dispatch!(softmax_rows => softmax_rows_generic(o: &mut [f32], i: &[f32], n: usize));

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let data = f32_contiguous("softmax-fast", s, l)?;
        let n = *l.shape().dims().last().unwrap_or(&1);
        let src = data;
        let mut out = output_buffer(src.len());
        let rows = (1 << 14) / n.max(1) + 1;
        out.par_chunks_mut(rows * n)
            .zip(src.par_chunks(rows * n))
            .for_each(|(o, i)| softmax_rows(o, i, n));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Softmax over the last axis (inference only): f32 CPU through the vectorised kernel (candle's
/// `softmax_last_dim` calls scalar `expf`: 8 % of the encoder's time), else candle's op.
pub fn softmax_last_dim_inference(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

struct AddBiasResidual;

impl CustomOp3 for AddBiasResidual {
    fn name(&self) -> &'static str {
        "add-bias-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous("add-bias-residual", s1, l1)?;
        let y = f32_contiguous("add-bias-residual", s2, l2)?;
        let b = f32_contiguous("add-bias-residual", s3, l3)?;
        if x.len() != y.len()
            || x.len() % b.len() != 0
            || l1.shape().dims().last() != Some(&b.len())
        {
            candle_core::bail!(
                "add-bias-residual: shapes {:?} {:?} {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let n = b.len();
        let chunk = ((1 << 14) / n + 1) * n;
        let mut out = output_buffer(x.len());
        out.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk).zip(y.par_chunks(chunk)))
            .for_each(|(o, (x, y))| add_bias_residual_rows(o, x, y, b));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[inline(always)]
fn add_bias_residual_rows_generic(o: &mut [f32], x: &[f32], y: &[f32], b: &[f32]) {
    let n = b.len();
    for ((o, x), y) in o
        .chunks_exact_mut(n)
        .zip(x.chunks_exact(n))
        .zip(y.chunks_exact(n))
    {
        for (((o, &x), &y), &b) in o.iter_mut().zip(x).zip(y).zip(b) {
            *o = x + (y + b);
        }
    }
}
simd_dispatch!(add_bias_residual_rows => add_bias_residual_rows_generic(o: &mut [f32], x: &[f32], y: &[f32], b: &[f32]));

/// `x + (y + bias)` (a residual around an `nn.Linear` whose matmul gave `y`), one pass instead of
/// candle's two broadcast adds. Inference only; f32 CPU fused, else candle's ops.
pub fn add_bias_residual_inference(x: &Tensor, y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && y.dtype() == DType::F32 {
        x.contiguous()?
            .apply_op3_no_bwd(&y.contiguous()?, &bias.contiguous()?, &AddBiasResidual)
    } else {
        x + y.broadcast_add(bias)?
    }
}

struct SplitHeadsBias {
    heads: usize,
}

impl CustomOp2 for SplitHeadsBias {
    fn name(&self) -> &'static str {
        "split-heads-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_contiguous("split-heads-bias", s1, l1)?;
        let b = f32_contiguous("split-heads-bias", s2, l2)?;
        let (m, n, d3) = l1.shape().dims3()?;
        let h = self.heads;
        if d3 % (3 * h) != 0 || b.len() != d3 {
            candle_core::bail!("split-heads-bias: width {d3}, bias {}, {h} heads", b.len());
        }
        let hd = d3 / 3 / h;
        // out[s][i][head][t][c] = y[i][t][s·D + head·hd + c] + b[s·D + head·hd + c]
        let mut out = output_buffer(y.len());
        out.par_chunks_mut(n * hd).enumerate().for_each(|(blk, o)| {
            let head = blk % h;
            let i = (blk / h) % m;
            let s = blk / (h * m);
            let col = s * h * hd + head * hd;
            let bias = &b[col..col + hd];
            for (t, o) in o.chunks_exact_mut(hd).enumerate() {
                let src = &y[(i * n + t) * d3 + col..(i * n + t) * d3 + col + hd];
                for ((o, &v), &bb) in o.iter_mut().zip(src).zip(bias) {
                    *o = v + bb;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((3, m, h, n, hd))))
    }
}

/// q, k, v [B,H,L,hd] (contiguous) from a packed projection `y` [B,L,3D] *without* its bias and
/// the bias [3D]: the bias add and the three head-split copies in one pass. Inference only; f32
/// CPU fused, else candle's ops.
pub fn split_heads_bias_inference(y: &Tensor, bias: &Tensor, heads: usize) -> Result<[Tensor; 3]> {
    let (m, n, d3) = y.dims3()?;
    let t = if y.device().is_cpu() && y.dtype() == DType::F32 {
        y.contiguous()?
            .apply_op2_no_bwd(&bias.contiguous()?, &SplitHeadsBias { heads })?
    } else {
        y.broadcast_add(bias)?
            .reshape((m, n, 3, heads, d3 / 3 / heads))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?
    };
    Ok([t.get(0)?, t.get(1)?, t.get(2)?])
}

/// Self-attention for inference from a packed projection `y` [B, L, 3D] *without* its bias and
/// the bias [3D] to merged heads [B, L, D], logits unscaled (the caller folds the scale into q).
/// f32 CPU with AVX-512: `small_gemm::wide_head_attention` (both products on its tiles, no
/// head-split copies); elsewhere the bias-adding head split, candle's matmuls and the
/// vectorised softmax.
pub fn wide_head_attention_inference(y: &Tensor, bias: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, l, d3) = y.dims3()?;
    if y.device().is_cpu()
        && y.dtype() == DType::F32
        && bias.dtype() == DType::F32
        && use_small_gemm()
    {
        if !d3.is_multiple_of(3 * heads.max(1)) || bias.dims1()? != d3 {
            candle_core::bail!(
                "attention: projection {:?} and bias {:?} are not 3 × {heads} heads",
                y.shape(),
                bias.shape()
            );
        }
        let (y, bias) = (y.contiguous()?, bias.contiguous()?);
        let (yg, yl) = y.storage_and_layout();
        let (bg, bl) = bias.storage_and_layout();
        let (ys, bs) = (storage_f32(&yg, yl)?, storage_f32(&bg, bl)?);
        let mut out = output_buffer(b * l * d3 / 3);
        let softmax = |o: &mut [f32], i: &[f32], n: usize| softmax_rows(o, i, n);
        super::small_gemm::wide_head_attention(ys, bs, (b, l), heads, &softmax, &mut out);
        return Tensor::from_vec(out, (b, l, d3 / 3), y.device());
    }
    let [q, k, v] = split_heads_bias_inference(y, bias, heads)?;
    let att = softmax_last_dim_inference(&q.matmul(&k.t()?)?)?;
    att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d3 / 3))
}

/// An output buffer that the kernel overwrites completely before anything reads it: a zeroed
/// `vec!` costs a `memset` pass (7 % of an encode, with candle's own zero-filled matmul outputs).
pub(crate) fn output_buffer(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: f32 has no invalid bit patterns, and every caller writes all n elements before
    // the buffer is read or returned.
    #[allow(clippy::uninit_vec)]
    unsafe {
        v.set_len(n)
    };
    v
}

/// `out[M, N] = x[M, K] · w[N, K]ᵀ` through the `gemm` crate on rayon's pool (`out` is only
/// written, never read).
pub fn gemm_crate_wt(x: &[f32], w: &[f32], m: usize, n: usize, k: usize, out: &mut [f32]) {
    assert!(x.len() >= m * k && w.len() >= n * k && out.len() >= m * n);
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the pointers cover m·k, n·k and m·n f32 values with the strides given (asserted
    // above); the destination is not read (read_dst false), so its contents do not matter.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    };
}

/// `x·Wᵀ` for a contiguous x [R, K] and W [N, K] straight through `gemm` into a fresh buffer
/// (candle's matmul zero-fills its output first).
struct GemmWt;

impl CustomOp2 for GemmWt {
    fn name(&self) -> &'static str {
        "gemm-wt"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous("gemm-wt", s1, l1)?;
        let w = f32_contiguous("gemm-wt", s2, l2)?;
        let (m, k) = l1.shape().dims2()?;
        let (n, k2) = l2.shape().dims2()?;
        if k != k2 {
            candle_core::bail!(
                "gemm-wt: x {:?} and W {:?} do not chain",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = output_buffer(m * n);
        gemm_crate_wt(x, w, m, n, k, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// [`matmul_wt`] for inference: f32 CPU through `small_gemm` on AVX-512, else [`GemmWt`] (no zero
/// fill); off the CPU or off f32, candle's matmul.
pub fn matmul_wt_inference(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !(x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32) {
        return matmul_wt(x, w);
    }
    if use_small_gemm() {
        let no_bias = candle_nn::Linear::new(w.clone(), None);
        return packed_linear_inference(x, &no_bias, None, After::Nothing);
    }
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = x
        .contiguous()?
        .reshape((rows, k))?
        .apply_op2_no_bwd(&w.contiguous()?, &GemmWt)?;
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    y.reshape(out)
}

/// What [`packed_linear_inference`] does after the matmul and the bias.
#[derive(Clone, Copy)]
pub enum After<'a> {
    Nothing,
    /// erf GELU
    Gelu,
    /// `residual + ·` (same shape as the output)
    Residual(&'a Tensor),
}

/// Which matmul the f32 CPU inference paths use: the AVX-512 kernel of `small_gemm` where the CPU
/// has it, unless `LJEPA_GEMM=crate` asks for the `gemm` crate (to measure the two against each
/// other).
fn use_small_gemm() -> bool {
    static USE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *USE.get_or_init(|| {
        super::small_gemm::available() && std::env::var("LJEPA_GEMM").map_or(true, |v| v != "crate")
    })
}

/// The contiguous f32 values behind a CPU tensor's storage guard.
fn storage_f32<'a>(storage: &'a candle_core::Storage, layout: &Layout) -> Result<&'a [f32]> {
    let candle_core::Storage::Cpu(cpu) = storage else {
        candle_core::bail!("small_gemm: not a CPU tensor")
    };
    f32_contiguous("small_gemm", cpu, layout)
}

/// The packed copy of one `nn.Linear` weight for `small_gemm`, made by the first inference
/// forward that uses it and kept for the next ones (a model struct holds one per Linear;
/// clones share it). Only for weights that cannot change: a weight that is a `Var` (a model
/// being fine-tuned, whose live weights are also evaluated) is packed during every call
/// instead, and the copy is tied to the weight tensor's id, so a struct given another weight
/// never reads a stale one.
#[derive(Clone, Default)]
pub struct WeightPack(
    std::sync::Arc<
        std::sync::OnceLock<Option<(candle_core::TensorId, super::small_gemm::PackedWeight)>>,
    >,
);

impl std::fmt::Debug for WeightPack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let state = match self.0.get() {
            None => "not packed",
            Some(None) => "not packable",
            Some(Some(_)) => "packed",
        };
        write!(f, "WeightPack({state})")
    }
}

impl WeightPack {
    /// The packed copy of `w` [N, K], made now if this is the first call; None where the
    /// kernel does not run or `w` may change.
    fn get(&self, w: &Tensor) -> Option<&super::small_gemm::PackedWeight> {
        if w.is_variable() || !w.device().is_cpu() || w.dtype() != DType::F32 || !use_small_gemm() {
            return None;
        }
        let entry = self.0.get_or_init(|| {
            let (n, k) = w.dims2().ok()?;
            let values = w.contiguous().ok()?;
            let (g, l) = values.storage_and_layout();
            let ws = storage_f32(&g, l).ok()?;
            Some((w.id(), super::small_gemm::PackedWeight::new(ws, n, k)))
        });
        match entry {
            Some((id, packed)) if *id == w.id() => Some(packed),
            _ => None,
        }
    }
}

/// `after(lin(x))` for inference, with `lin` an `nn.Linear` [out, in] and x [.., in]: on
/// AVX-512 CPUs one pass of `small_gemm` with the bias and `after` applied to each finished tile,
/// reading the weight from `pack` (packed on first use, see [`WeightPack`]) where given;
/// elsewhere (or with `LJEPA_GEMM=crate`) `gemm` into an unfilled buffer and fused element-wise
/// kernels after it; off the CPU or off f32, candle's ops.
pub fn packed_linear_inference(
    x: &Tensor,
    lin: &candle_nn::Linear,
    pack: Option<&WeightPack>,
    after: After,
) -> Result<Tensor> {
    let w = lin.weight();
    let cpu_f32 = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32;
    if !(cpu_f32 && use_small_gemm()) {
        let y = matmul_wt_inference(x, w)?; // gemm crate or candle: no recursion back here
        return match (after, lin.bias()) {
            (After::Nothing, None) => Ok(y),
            (After::Nothing, Some(b)) => y.broadcast_add(b),
            (After::Gelu, Some(b)) => bias_gelu_erf_inference(&y, b),
            (After::Gelu, None) => gelu_erf_inference(&y),
            (After::Residual(r), Some(b)) => add_bias_residual_inference(r, &y, b),
            (After::Residual(r), None) => r + y,
        };
    }
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let m: usize = dims[..dims.len() - 1].iter().product();
    let (n, k2) = w.dims2()?;
    if k != k2 {
        candle_core::bail!(
            "linear: input {:?} does not chain with weight {:?}",
            x.shape(),
            w.shape()
        );
    }
    let mut shape = dims;
    *shape.last_mut().unwrap() = n;
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    // a missing bias is a zero one (only matmul_wt_inference has none; its epilogue is None)
    let bias = match lin.bias() {
        Some(b) => b.contiguous()?,
        None => Tensor::zeros(n, DType::F32, x.device())?,
    };
    let no_bias = lin.bias().is_none() && matches!(after, After::Nothing);
    let residual = match after {
        After::Residual(r) => {
            if r.dims() != shape.as_slice() {
                candle_core::bail!(
                    "linear: residual {:?} is not the output shape {shape:?}",
                    r.shape()
                );
            }
            Some(r.contiguous()?)
        }
        _ => None,
    };
    let (xg, xl) = x.storage_and_layout();
    let (wg, wl) = w.storage_and_layout();
    let (bg, bl) = bias.storage_and_layout();
    let (xs, ws, bs) = (
        storage_f32(&xg, xl)?,
        storage_f32(&wg, wl)?,
        storage_f32(&bg, bl)?,
    );
    let rg = residual.as_ref().map(|r| r.storage_and_layout());
    let epilogue = match (&rg, after) {
        (Some((g, l)), _) => super::small_gemm::Epilogue::BiasResidual {
            bias: bs,
            residual: storage_f32(g, l)?,
        },
        (None, _) if no_bias => super::small_gemm::Epilogue::None,
        (None, After::Gelu) => super::small_gemm::Epilogue::BiasGelu(bs),
        (None, _) => super::small_gemm::Epilogue::Bias(bs),
    };
    let mut out = output_buffer(m * n);
    let weights = match pack.and_then(|p| p.get(lin.weight())) {
        Some(packed) => super::small_gemm::Weights::Packed(packed),
        None => super::small_gemm::Weights::Rows(ws),
    };
    super::small_gemm::gemm_wt(xs, weights, m, n, k, epilogue, &mut out);
    Tensor::from_vec(out, shape, x.device())
}

/// `x + out_proj(MHA(in_proj(x)))` over x [B, L, D] for inference, softmax logits scaled by
/// `scale`. Where both weights pack and D is a multiple of 64, one fused pass of
/// `small_gemm::residual_attention` (q, k, v, the heads and the out-projection per sample and
/// head group, no [B, L, 3D] tensor); elsewhere the in-projection, the fused attention op and
/// the out-projection with the residual, one op each.
pub fn residual_attention_inference(
    x: &Tensor,
    in_proj: &candle_nn::Linear,
    out_proj: &candle_nn::Linear,
    heads: usize,
    scale: f64,
    packs: [&WeightPack; 2],
) -> Result<Tensor> {
    let (b, l, d) = x.dims3()?;
    let x = x.contiguous()?;
    let usable = x.device().is_cpu()
        && x.dtype() == DType::F32
        && in_proj.bias().is_some()
        && out_proj.bias().is_some();
    let packed = if usable {
        packs[0]
            .get(in_proj.weight())
            .zip(packs[1].get(out_proj.weight()))
    } else {
        None
    };
    if let Some((pq, po)) = packed {
        if pq.dims() != (3 * d, d) || po.dims() != (d, d) {
            candle_core::bail!(
                "attention: input {:?} does not chain with in_proj {:?} and out_proj {:?}",
                x.shape(),
                in_proj.weight().shape(),
                out_proj.weight().shape()
            );
        }
        let biases = [
            in_proj.bias().expect("checked above").contiguous()?,
            out_proj.bias().expect("checked above").contiguous()?,
        ];
        let (qg, ql) = biases[0].storage_and_layout();
        let (og, ol) = biases[1].storage_and_layout();
        let (xg, xl) = x.storage_and_layout();
        let (bq, bo, xs) = (
            storage_f32(&qg, ql)?,
            storage_f32(&og, ol)?,
            storage_f32(&xg, xl)?,
        );
        let mut out = output_buffer(b * l * d);
        let attend = |qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, s: f32| {
            attention_one_head(qkv, ot, l, heads, h, s)
        };
        let (s, dims) = (scale as f32, (b, l));
        if super::small_gemm::residual_attention(
            xs, dims, pq, bq, heads, s, &attend, po, bo, &mut out,
        ) {
            return Tensor::from_vec(out, (b, l, d), x.device());
        }
    }
    let qkv = packed_linear_inference(&x, in_proj, Some(packs[0]), After::Nothing)?;
    let o = packed_attention_inference(&qkv, heads, scale)?;
    packed_linear_inference(&o, out_proj, Some(packs[1]), After::Residual(&x))
}

/// `x + fc2(gelu(fc1(norm(x))))`, the MLP half of a pre-norm block, for inference. Where both
/// weights pack (f32 CPU with AVX-512, weights that are not `Var`s) one fused pass of
/// `small_gemm::residual_mlp`, whose hidden activations never leave L2 and whose result is
/// bit-equal to the three ops it replaces (its LayerNorm is its own, not candle's); elsewhere
/// LayerNorm, fc1 with the GELU, and fc2 with the residual, one op each.
pub fn residual_mlp_inference(
    x: &Tensor,
    norm: &super::layers::LayerNorm,
    fc1: &candle_nn::Linear,
    fc2: &candle_nn::Linear,
    packs: [&WeightPack; 2],
) -> Result<Tensor> {
    let fused = x.device().is_cpu()
        && x.dtype() == DType::F32
        && norm.weight.dtype() == DType::F32
        && fc1.bias().is_some()
        && fc2.bias().is_some();
    let packed = if fused {
        packs[0].get(fc1.weight()).zip(packs[1].get(fc2.weight()))
    } else {
        None
    };
    let Some((p1, p2)) = packed else {
        let h = candle_nn::Module::forward(norm, x)?;
        let h = packed_linear_inference(&h, fc1, Some(packs[0]), After::Gelu)?;
        return packed_linear_inference(&h, fc2, Some(packs[1]), After::Residual(x));
    };
    let d = *x.dims().last().unwrap_or(&0);
    if p1.dims().1 != d || p2.dims() != (d, p1.dims().0) {
        candle_core::bail!(
            "mlp: input {:?} does not chain with fc1 {:?} and fc2 {:?}",
            x.shape(),
            fc1.weight().shape(),
            fc2.weight().shape()
        );
    }
    let m = x.elem_count() / d.max(1);
    let x = x.contiguous()?;
    let tensors = [
        norm.weight.contiguous()?,
        norm.bias.contiguous()?,
        fc1.bias().expect("checked above").contiguous()?,
        fc2.bias().expect("checked above").contiguous()?,
    ];
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let values = guards
        .iter()
        .map(|(g, l)| storage_f32(g, l))
        .collect::<Result<Vec<_>>>()?;
    let (xg, xl) = x.storage_and_layout();
    let xs = storage_f32(&xg, xl)?;
    let rn = super::small_gemm::RowNorm {
        weight: values[0],
        bias: values[1],
        eps: norm.eps as f32,
    };
    let mut out = output_buffer(m * d);
    super::small_gemm::residual_mlp(xs, m, rn, p1, values[2], p2, values[3], &mut out);
    Tensor::from_vec(out, x.shape(), x.device())
}

/// `x·Wᵀ` for x [.., in] and W [out, in] (an nn.Linear without its bias), as one 2-D matmul.
pub fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = x.contiguous()?.reshape((rows, k))?.matmul(&w.t()?)?;
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    y.reshape(out)
}

/// Makes glibc's malloc keep freed memory instead of handing it back to the kernel. candle
/// allocates a fresh Vec for every op output; above glibc's mmap threshold each one is a new
/// mapping whose pages fault in and get zeroed by the kernel (page faults, `clear_page`, cgroup
/// accounting: ~18 % of a batch-300 predictor forward in `perf`). With mmap off and trimming off,
/// freed blocks are reused from the heap. Measured: 4.2 → 3.1-3.3 CPU-s per batch-300 forward.
/// Costs resident memory (the heap keeps its high-water mark), so binaries opt in; a no-op off
/// glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_MAX: i32 = -4;
        // SAFETY: mallopt only changes allocator parameters; called before heavy allocation.
        unsafe {
            mallopt(M_MMAP_MAX, 0);
            mallopt(M_TRIM_THRESHOLD, i32::MAX);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Module;

    /// libm's double-precision erf is the reference (exact to about 1 ulp).
    #[test]
    fn erf_approximation_is_within_5e7_of_libm() {
        let mut worst = 0f64;
        for i in -100_000..=100_000 {
            let x = i as f64 * 6e-5; // [-6, 6]
            let e = (erf_f32(x as f32) as f64 - libm_erf(x)).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max abs error {worst:e}");
    }

    fn libm_erf(x: f64) -> f64 {
        extern "C" {
            fn erf(x: f64) -> f64;
        }
        unsafe { erf(x) }
    }

    #[test]
    fn fused_gelu_matches_candle() {
        let x = Tensor::arange(-3000f32, 3000f32, &candle_core::Device::Cpu)
            .unwrap()
            .affine(2e-3, 0.0)
            .unwrap();
        let a = gelu_erf_inference(&x).unwrap();
        let b = x.gelu_erf().unwrap();
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "{d}");
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn exp_approximation_is_within_2e7_relative_of_libm() {
        let mut worst = 0f64;
        for i in -1_000_000..=1_000_000 {
            let x = i as f64 * 8.7e-5; // [-87, 87]
            let e = exp_f32(x as f32) as f64;
            let r = (x as f32 as f64).exp();
            worst = worst.max(((e - r) / r).abs());
        }
        assert!(worst < 2e-7, "max rel error {worst:e}");
        assert!(exp_f32(-1e30) >= 0.0 && exp_f32(-1e30) < 1e-37);
        assert!(exp_f32(1e30).is_finite());
    }

    #[test]
    fn fused_bias_gelu_matches_candle() {
        let dev = candle_core::Device::Cpu;
        let x = crate::util::seeded_normal(3, &[5, 7, 96], &dev).unwrap();
        let bias = crate::util::seeded_normal(4, &[96], &dev).unwrap();
        let a = bias_gelu_erf_inference(&x, &bias).unwrap();
        let b = x.broadcast_add(&bias).unwrap().gelu_erf().unwrap();
        assert_eq!(a.dims(), b.dims());
        assert!(max_abs(&a, &b) < 2e-6);
    }

    /// Head widths of the predictor (8), DINOv2-S (64) and an odd one; batch 1 and several.
    #[test]
    fn fused_attention_matches_candle_composition() {
        let dev = candle_core::Device::Cpu;
        for (b, l, heads, hd) in [
            (3, 72, 16, 8),
            (1, 197, 6, 64),
            (2, 5, 3, 5),
            (2, 33, 2, 16),
            (1, 7, 4, 8),
        ] {
            let qkv = crate::util::seeded_normal(5, &[b, l, 3 * heads * hd], &dev).unwrap();
            let scale = 1.0 / (hd as f64).sqrt();
            let a = packed_attention_inference(&qkv, heads, scale).unwrap();
            let r = packed_attention_reference(&qkv, heads, scale).unwrap();
            assert_eq!(a.dims(), [b, l, heads * hd]);
            let d = max_abs(&a, &r);
            assert!(d < 2e-5, "b {b} l {l} heads {heads} hd {hd}: {d}");
        }
    }

    #[test]
    fn fused_softmax_matches_candle() {
        let dev = candle_core::Device::Cpu;
        for shape in [vec![2, 6, 197, 197], vec![3, 5], vec![4, 1]] {
            let x = (crate::util::seeded_normal(8, &shape, &dev).unwrap() * 4.0).unwrap();
            let a = softmax_last_dim_inference(&x).unwrap();
            let b = candle_nn::ops::softmax_last_dim(&x).unwrap();
            assert!(max_abs(&a, &b) < 1e-6, "{shape:?}");
        }
    }

    #[test]
    fn fused_bias_residual_matches_candle() {
        let dev = candle_core::Device::Cpu;
        let x = crate::util::seeded_normal(9, &[3, 7, 40], &dev).unwrap();
        let y = crate::util::seeded_normal(10, &[3, 7, 40], &dev).unwrap();
        let b = crate::util::seeded_normal(11, &[40], &dev).unwrap();
        let a = add_bias_residual_inference(&x, &y, &b).unwrap();
        let r = (&x + y.broadcast_add(&b).unwrap()).unwrap();
        assert_eq!(max_abs(&a, &r), 0.0);
    }

    #[test]
    fn fused_head_split_matches_candle() {
        let dev = candle_core::Device::Cpu;
        let (m, n, h, hd) = (2, 9, 3, 4);
        let y = crate::util::seeded_normal(12, &[m, n, 3 * h * hd], &dev).unwrap();
        let b = crate::util::seeded_normal(13, &[3 * h * hd], &dev).unwrap();
        let got = split_heads_bias_inference(&y, &b, h).unwrap();
        let r = y
            .broadcast_add(&b)
            .unwrap()
            .reshape((m, n, 3, h, hd))
            .unwrap()
            .permute((2, 0, 3, 1, 4))
            .unwrap();
        for (i, g) in got.iter().enumerate() {
            assert!(g.is_contiguous());
            assert_eq!(max_abs(g, &r.get(i).unwrap().contiguous().unwrap()), 0.0);
        }
    }

    #[test]
    fn matmul_wt_is_a_bias_free_linear() {
        let dev = candle_core::Device::Cpu;
        let x = crate::util::seeded_normal(6, &[2, 3, 16], &dev).unwrap();
        let w = crate::util::seeded_normal(7, &[24, 16], &dev).unwrap();
        let a = matmul_wt(&x, &w).unwrap();
        let c = matmul_wt_inference(&x, &w).unwrap();
        let b = candle_nn::Linear::new(w, None).forward(&x).unwrap();
        assert!(max_abs(&a, &b) < 1e-6);
        assert_eq!(c.dims(), b.dims());
        assert!(max_abs(&c, &b) < 1e-6);
    }

    #[test]
    fn packed_weights_are_kept_only_for_weights_that_cannot_change() {
        let dev = candle_core::Device::Cpu;
        let x = crate::util::seeded_normal(8, &[2, 9, 40], &dev).unwrap();
        let w = crate::util::seeded_normal(9, &[70, 40], &dev).unwrap();
        let w2 = crate::util::seeded_normal(10, &[70, 40], &dev).unwrap();
        let b = crate::util::seeded_normal(11, &[70], &dev).unwrap();
        let reference = |w: &Tensor| {
            candle_nn::Linear::new(w.clone(), Some(b.clone()))
                .forward(&x)
                .unwrap()
        };
        let run = |lin: &candle_nn::Linear, pack: &WeightPack| {
            packed_linear_inference(&x, lin, Some(pack), After::Nothing).unwrap()
        };
        // a plain tensor: packed on the first call, the copy used on the next
        let pack = WeightPack::default();
        let lin = candle_nn::Linear::new(w.clone(), Some(b.clone()));
        assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
        assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
        let packed = format!("{pack:?}");
        if use_small_gemm() {
            assert_eq!(packed, "WeightPack(packed)");
        }
        // the same pack given another weight does not serve the old copy
        let other = candle_nn::Linear::new(w2.clone(), Some(b.clone()));
        assert!(max_abs(&run(&other, &pack), &reference(&w2)) < 1e-5);
        // a Var (a model being fine-tuned) is never cached: an update shows at once
        let var = candle_core::Var::from_tensor(&w).unwrap();
        let pack = WeightPack::default();
        let lin = candle_nn::Linear::new(var.as_tensor().clone(), Some(b.clone()));
        assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
        var.set(&w2).unwrap();
        assert!(max_abs(&run(&lin, &pack), &reference(&w2)) < 1e-5);
        assert_eq!(format!("{pack:?}"), "WeightPack(not packed)");
    }

    /// The fused attention half of the predictor's block against the unfused ops (the
    /// in-projection, the attention op, the out-projection with the residual) and candle's own
    /// ops: bit-equal from 8 samples up (every head in one task), within f32 rounding below
    /// (the out-projection sums its two head groups apart), and the same on 1 and 3 threads.
    #[test]
    fn fused_attention_block_matches_the_unfused_ops() {
        let dev = candle_core::Device::Cpu;
        let (l, d, heads) = (72, 128, 16);
        let scale = 1.0 / ((d / heads) as f64).sqrt();
        let lin = |seed: u64, n: usize| {
            let w = (crate::util::seeded_normal(seed, &[n, d], &dev).unwrap() * 0.1).unwrap();
            let b = crate::util::seeded_normal(seed + 1, &[n], &dev).unwrap();
            candle_nn::Linear::new(w, Some(b))
        };
        let (inp, outp) = (lin(20, 3 * d), lin(22, d));
        let packs = [WeightPack::default(), WeightPack::default()];
        for b in [1, 3, 8] {
            let x = crate::util::seeded_normal(30 + b as u64, &[b, l, d], &dev).unwrap();
            let qkv = packed_linear_inference(&x, &inp, None, After::Nothing).unwrap();
            let o = packed_attention_inference(&qkv, heads, scale).unwrap();
            let unfused = packed_linear_inference(&o, &outp, None, After::Residual(&x)).unwrap();
            let o = packed_attention_reference(&inp.forward(&x).unwrap(), heads, scale).unwrap();
            let candle = (&x + outp.forward(&o).unwrap()).unwrap();
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let [p0, p1] = &packs;
                pool.install(|| {
                    residual_attention_inference(&x, &inp, &outp, heads, scale, [p0, p1]).unwrap()
                })
            };
            let fused = run(1);
            assert!(
                max_abs(&fused, &candle) < 2e-5,
                "b {b}: {}",
                max_abs(&fused, &candle)
            );
            if b >= 8 && use_small_gemm() {
                assert_eq!(max_abs(&fused, &unfused), 0.0, "b {b}");
            } else {
                assert!(max_abs(&fused, &unfused) < 1e-5, "b {b}");
            }
            assert_eq!(max_abs(&fused, &run(3)), 0.0, "b {b}: thread count");
        }
    }

    /// The fused MLP half against candle's LayerNorm, Linear and erf GELU.
    #[test]
    fn fused_mlp_block_matches_candle() {
        let dev = candle_core::Device::Cpu;
        let (d, hidden) = (64, 520);
        let x = crate::util::seeded_normal(40, &[3, 50, d], &dev).unwrap();
        let norm = super::super::layers::LayerNorm {
            weight: crate::util::seeded_normal(41, &[d], &dev).unwrap(),
            bias: crate::util::seeded_normal(42, &[d], &dev).unwrap(),
            eps: 1e-5,
        };
        let lin = |seed: u64, n: usize, k: usize| {
            let w = (crate::util::seeded_normal(seed, &[n, k], &dev).unwrap() * 0.1).unwrap();
            let b = crate::util::seeded_normal(seed + 1, &[n], &dev).unwrap();
            candle_nn::Linear::new(w, Some(b))
        };
        let (fc1, fc2) = (lin(43, hidden, d), lin(45, d, hidden));
        let packs = [WeightPack::default(), WeightPack::default()];
        let fused = residual_mlp_inference(&x, &norm, &fc1, &fc2, [&packs[0], &packs[1]]).unwrap();
        let h = fc1
            .forward(&norm.forward(&x).unwrap())
            .unwrap()
            .gelu_erf()
            .unwrap();
        let want = (&x + fc2.forward(&h).unwrap()).unwrap();
        assert!(max_abs(&fused, &want) < 2e-5, "{}", max_abs(&fused, &want));
    }

    /// The wide-head attention (DINOv2's head width 64, and 80 for a partial panel of v)
    /// against candle's ops, with sequence lengths off the 64-key panels.
    #[test]
    fn wide_head_attention_matches_candle() {
        let dev = candle_core::Device::Cpu;
        for &(b, l, heads, hd) in &[(2, 70, 3, 64), (1, 257, 6, 64), (3, 9, 2, 80)] {
            let d = heads * hd;
            let y = crate::util::seeded_normal(50 + l as u64, &[b, l, 3 * d], &dev).unwrap();
            let bias = crate::util::seeded_normal(51, &[3 * d], &dev).unwrap();
            let got = wide_head_attention_inference(&y, &bias, heads).unwrap();
            let t = y
                .broadcast_add(&bias)
                .unwrap()
                .reshape((b, l, 3, heads, hd))
                .unwrap()
                .permute((2, 0, 3, 1, 4))
                .unwrap()
                .contiguous()
                .unwrap();
            let (q, k, v) = (t.get(0).unwrap(), t.get(1).unwrap(), t.get(2).unwrap());
            let att =
                candle_nn::ops::softmax_last_dim(&q.matmul(&k.t().unwrap()).unwrap()).unwrap();
            let want = att
                .matmul(&v)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .reshape((b, l, d))
                .unwrap();
            assert!(
                max_abs(&got, &want) < 2e-5,
                "{b}×{l}×{heads}×{hd}: {}",
                max_abs(&got, &want)
            );
        }
    }
}
