//! Inference ops without a backward: element-wise (GELU, bias + GELU, softmax, bias +
//! residual), the bias-adding head split, and attention (packed, packed with a key-padding mask,
//! wide-head). Each runs its kernel
//! from `ljepa_kernels` on f32 CPU tensors and candle's own ops elsewhere.

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use ljepa_kernels::alloc::output_buffer;
use ljepa_kernels::{attention, gemm, rows};

use super::fixed_shape;
use super::precision::{bf16_rounded, Precision};
use super::{cpu_values, kernels_run_on, storage_values, use_small_gemm};

/// Exact-form GELU (`math::gelu_f32`), f32 CPU.
struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "gelu-erf-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = cpu_values::<f32>(self.name(), s, l)?;
        let mut out = output_buffer(src.len());
        rows::gelu(src, &mut out);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Exact-form GELU 0.5·x·(1 + erf(x/√2)). Inference only (no backward): f32 CPU tensors take the
/// fused kernel, anything else candle's `gelu_erf`.
pub fn gelu_erf_inference(x: &Tensor) -> Result<Tensor> {
    if kernels_run_on(x.device()) && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&GeluErf)
    } else {
        x.gelu_erf()
    }
}

/// `gelu(x + bias)` in one pass over x (`rows::bias_gelu`).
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
        let x = cpu_values::<f32>(self.name(), s1, l1)?;
        let bias = cpu_values::<f32>(self.name(), s2, l2)?;
        let m = bias.len();
        if m == 0 || x.len() % m != 0 {
            bail!(
                "bias-gelu-erf-fast: bias of {m} does not divide {}",
                x.len()
            );
        }
        let mut out = output_buffer(x.len());
        rows::bias_gelu(x, bias, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `gelu_erf(x + bias)` over the last axis, inference only. F32 CPU takes the fused kernel, the
/// rest candle's ops.
pub fn bias_gelu_erf_inference(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if kernels_run_on(x.device()) && x.dtype() == DType::F32 && bias.dtype() == DType::F32 {
        x.contiguous()?
            .apply_op2_no_bwd(&bias.contiguous()?, &BiasGelu)
    } else {
        gelu_erf_inference(&x.broadcast_add(bias)?)
    }
}

/// Self-attention over a packed projection `qkv` [B,L,3D] to the merged heads [B,L,D]
/// (`attention::packed_attention`).
struct PackedAttention {
    heads: usize,
    scale: f32,
}

impl CustomOp1 for PackedAttention {
    fn name(&self) -> &'static str {
        "packed-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, lay: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = cpu_values::<f32>(self.name(), s, lay)?;
        let (b, l, d3) = lay.shape().dims3()?;
        let d = d3 / 3;
        if d3 % 3 != 0 || d % self.heads != 0 {
            bail!("packed-attention: width {d3} is not 3 × heads × head_dim");
        }
        let out = attention::packed_attention(src, (b, l, d3), self.heads, self.scale);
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
    let att = candle_nn::ops::softmax_last_dim(&fixed_shape::matmul(&q, &k.t()?)?)?;
    fixed_shape::matmul(&att, &v)?
        .transpose(1, 2)?
        .reshape((b, l, d))
}

/// Self-attention from a packed `qkv` [B,L,3D] to merged heads [B,L,D], logits scaled by
/// `scale`. Inference only: F32 CPU runs the fused kernel, anything else
/// [`packed_attention_reference`].
pub fn packed_attention_inference(qkv: &Tensor, heads: usize, scale: f64) -> Result<Tensor> {
    if kernels_run_on(qkv.device()) && qkv.dtype() == DType::F32 {
        qkv.contiguous()?.apply_op1_no_bwd(&PackedAttention {
            heads,
            scale: scale as f32,
        })
    } else {
        packed_attention_reference(qkv, heads, scale)
    }
}

/// Self-attention with a key-padding mask (`attention::packed_attention_masked`).
struct PackedAttentionMasked {
    heads: usize,
    scale: f32,
    /// [B, L], 0 = the key is ignored
    key_keep: Vec<u8>,
}

impl CustomOp1 for PackedAttentionMasked {
    fn name(&self) -> &'static str {
        "packed-attention-masked"
    }

    fn cpu_fwd(&self, s: &CpuStorage, lay: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = cpu_values::<f32>(self.name(), s, lay)?;
        let (b, l, d3) = lay.shape().dims3()?;
        let d = d3 / 3;
        if d3 % 3 != 0 || d % self.heads != 0 {
            bail!("packed-attention-masked: width {d3} is not 3 × heads × head_dim");
        }
        check_key_keep(&self.key_keep, b, l)?;
        let out = attention::packed_attention_masked(
            src,
            (b, l, d3),
            self.heads,
            self.scale,
            &self.key_keep,
        );
        Ok((CpuStorage::F32(out), Shape::from((b, l, d))))
    }
}

/// A key-padding mask of [b, l] values that keeps at least one key of every sample.
fn check_key_keep(key_keep: &[u8], b: usize, l: usize) -> Result<()> {
    if key_keep.len() != b * l {
        bail!(
            "attention: key mask of {} values, expected [{b},{l}]",
            key_keep.len()
        );
    }
    if key_keep
        .chunks_exact(l.max(1))
        .any(|k| k.iter().all(|&v| v == 0))
    {
        bail!("attention: a sample's key mask ignores every key");
    }
    Ok(())
}

/// [`packed_attention_reference`] with a key-padding mask, from candle's ops: the ignored keys'
/// logits are −inf (torch's masked_fill), so their probability is exactly 0.
pub fn packed_attention_masked_reference(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    key_keep: &[u8],
) -> Result<Tensor> {
    let (b, l, d3) = qkv.dims3()?;
    check_key_keep(key_keep, b, l)?;
    let (d, hd) = (d3 / 3, d3 / 3 / heads);
    let qkv = qkv
        .reshape((b, l, 3, heads, hd))?
        .permute((2, 0, 3, 1, 4))?;
    let q = (qkv.get(0)?.contiguous()? * scale)?;
    let k = qkv.get(1)?.contiguous()?;
    let v = qkv.get(2)?.contiguous()?;
    let bias = key_padding_bias(key_keep, (b, l), q.dtype(), q.device())?;
    let att =
        candle_nn::ops::softmax_last_dim(&fixed_shape::matmul(&q, &k.t()?)?.broadcast_add(&bias)?)?;
    fixed_shape::matmul(&att, &v)?
        .transpose(1, 2)?
        .reshape((b, l, d))
}

/// The additive logit bias [B, 1, 1, L] of a key-padding mask: 0 for kept keys, −inf for ignored
/// ones (differentiable paths add it before `softmax(x, D::Minus1)`).
pub fn key_padding_bias(
    key_keep: &[u8],
    (b, l): (usize, usize),
    dtype: DType,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let v: Vec<f32> = key_keep
        .iter()
        .map(|&k| if k != 0 { 0.0 } else { f32::NEG_INFINITY })
        .collect();
    Tensor::from_vec(v, (b, 1, 1, l), device)?.to_dtype(dtype)
}

/// Self-attention from a packed `qkv` [B,L,3D] to merged heads [B,L,D] with a key-padding mask
/// `key_keep` [B, L] (flat; 0 = ignored key), logits scaled by `scale`. Inference only: F32 CPU
/// runs the masked kernel (a sample's result independent of its batch and of the thread count),
/// anything else [`packed_attention_masked_reference`].
pub fn packed_attention_masked_inference(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    key_keep: &[u8],
) -> Result<Tensor> {
    if kernels_run_on(qkv.device()) && qkv.dtype() == DType::F32 {
        qkv.contiguous()?.apply_op1_no_bwd(&PackedAttentionMasked {
            heads,
            scale: scale as f32,
            key_keep: key_keep.to_vec(),
        })
    } else {
        packed_attention_masked_reference(qkv, heads, scale, key_keep)
    }
}

// ------------------------------------------------------------------------------------------------
// DINOv2's attention pieces (head width 64: GEMM does the products, these do the glue)

/// Row softmax over the last axis (`rows::softmax`).
struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = cpu_values::<f32>(self.name(), s, l)?;
        let n = *l.shape().dims().last().unwrap_or(&1);
        let mut out = output_buffer(src.len());
        rows::softmax(src, n, &mut out);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Softmax over the last axis (inference only): f32 CPU through the vectorised kernel (candle's
/// `softmax_last_dim` calls scalar `expf`: 8 % of the encoder's time), else candle's op.
pub fn softmax_last_dim_inference(x: &Tensor) -> Result<Tensor> {
    if kernels_run_on(x.device()) && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// `x + (y + bias)` over the last axis (`rows::add_bias_residual`).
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
        let x = cpu_values::<f32>(self.name(), s1, l1)?;
        let y = cpu_values::<f32>(self.name(), s2, l2)?;
        let b = cpu_values::<f32>(self.name(), s3, l3)?;
        if x.len() != y.len()
            || x.len() % b.len() != 0
            || l1.shape().dims().last() != Some(&b.len())
        {
            bail!(
                "add-bias-residual: shapes {:?} {:?} {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let mut out = output_buffer(x.len());
        rows::add_bias_residual(x, y, b, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `x + (y + bias)` (a residual around an `nn.Linear` whose matmul gave `y`), one pass instead of
/// candle's two broadcast adds. Inference only; f32 CPU fused, else candle's ops.
pub fn add_bias_residual_inference(x: &Tensor, y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if kernels_run_on(x.device()) && x.dtype() == DType::F32 && y.dtype() == DType::F32 {
        x.contiguous()?
            .apply_op3_no_bwd(&y.contiguous()?, &bias.contiguous()?, &AddBiasResidual)
    } else {
        x + y.broadcast_add(bias)?
    }
}

/// The bias add and the head split of a packed projection (`rows::split_heads_bias`).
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
        let y = cpu_values::<f32>(self.name(), s1, l1)?;
        let b = cpu_values::<f32>(self.name(), s2, l2)?;
        let (m, n, d3) = l1.shape().dims3()?;
        let h = self.heads;
        if d3 % (3 * h) != 0 || b.len() != d3 {
            bail!("split-heads-bias: width {d3}, bias {}, {h} heads", b.len());
        }
        let out = rows::split_heads_bias(y, b, (m, n), h);
        Ok((CpuStorage::F32(out), Shape::from((3, m, h, n, d3 / 3 / h))))
    }
}

/// q, k, v [B,H,L,hd] (contiguous) from a packed projection `y` [B,L,3D] *without* its bias and
/// the bias [3D]: the bias add and the three head-split copies in one pass. Inference only; f32
/// CPU fused, else candle's ops.
pub fn split_heads_bias_inference(y: &Tensor, bias: &Tensor, heads: usize) -> Result<[Tensor; 3]> {
    let (m, n, d3) = y.dims3()?;
    let t = if kernels_run_on(y.device()) && y.dtype() == DType::F32 {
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
/// f32 CPU with AVX-512: `gemm::wide_head_attention` (both products on the GEMM's tiles, no
/// head-split copies), or at bf16 `gemm::wide_head_attention_bf16` (both products with bf16
/// inputs on the bf16 kernel, softmax f32); elsewhere the bias-adding head split, candle's
/// matmuls and the vectorised softmax, with q, k, v and the probabilities rounded to bf16 at
/// bf16 (on CUDA: candle's bf16 matmuls).
pub fn wide_head_attention_inference(
    y: &Tensor,
    bias: &Tensor,
    heads: usize,
    precision: Precision,
) -> Result<Tensor> {
    let (b, l, d3) = y.dims3()?;
    let bf16 = precision == Precision::Bf16;
    let kernel = if bf16 {
        gemm::Bf16Kernel::best().is_some()
    } else {
        use_small_gemm()
    };
    if kernels_run_on(y.device()) && y.dtype() == DType::F32 && bias.dtype() == DType::F32 && kernel
    {
        if !d3.is_multiple_of(3 * heads.max(1)) || bias.dims1()? != d3 {
            bail!(
                "attention: projection {:?} and bias {:?} are not 3 × {heads} heads",
                y.shape(),
                bias.shape()
            );
        }
        let (y, bias) = (y.contiguous()?, bias.contiguous()?);
        let (yg, yl) = y.storage_and_layout();
        let (bg, bl) = bias.storage_and_layout();
        let op = "wide-head-attention";
        let (ys, bs) = (storage_values(op, &yg, yl)?, storage_values(op, &bg, bl)?);
        let mut out = output_buffer(b * l * d3 / 3);
        if bf16 {
            gemm::wide_head_attention_bf16(ys, bs, (b, l), heads, &mut out);
        } else {
            gemm::wide_head_attention(ys, bs, (b, l), heads, &mut out);
        }
        return Tensor::from_vec(out, (b, l, d3 / 3), y.device());
    }
    let [q, k, v] = split_heads_bias_inference(y, bias, heads)?;
    if !bf16 {
        let att = softmax_last_dim_inference(&fixed_shape::matmul(&q, &k.t()?)?)?;
        return fixed_shape::matmul(&att, &v)?
            .transpose(1, 2)?
            .reshape((b, l, d3 / 3));
    }
    let product = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        if kernels_run_on(a.device()) {
            bf16_rounded(a)?.matmul(&bf16_rounded(b)?)
        } else {
            fixed_shape::matmul(&a.to_dtype(DType::BF16)?, &b.to_dtype(DType::BF16)?)?
                .to_dtype(a.dtype())
        }
    };
    let att = softmax_last_dim_inference(&product(&q, &k.t()?.contiguous()?)?)?;
    product(&att, &v)?.transpose(1, 2)?.reshape((b, l, d3 / 3))
}

/// `nn.LayerNorm` over the last axis through candle's fused kernel: fast, but it passes no
/// gradient (docs/candle.md §0.1), so only frozen, inference-only modules use it.
pub fn layer_norm_inference(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    candle_nn::ops::layer_norm(&x.contiguous()?, weight, bias, eps as f32)
}
