//! `x·Wᵀ` for inference with its epilogues, the weight packs tied to a tensor id, and the fused
//! MLP and attention halves of a block: the small AVX-512 GEMM of `ljepa_kernels::gemm` on f32
//! CPU tensors, the `gemm` crate where it does not run (or `LJEPA_GEMM=crate`), candle's ops off
//! the CPU or off f32.

use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use ljepa_kernels::alloc::output_buffer;
use ljepa_kernels::gemm::{self, Epilogue, Weights};
use ljepa_kernels::rows::RowNorm;

use super::fixed_shape;
use super::inference::{
    add_bias_residual_inference, bias_gelu_erf_inference, gelu_erf_inference, layer_norm_inference,
    packed_attention_inference,
};
use super::precision::{bf16_rounded, Precision};
use super::{cpu_values, kernels_run_on, storage_values, use_small_gemm};

/// The name the storage errors of this file carry.
const OP: &str = "small_gemm";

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
        let x = cpu_values::<f32>(self.name(), s1, l1)?;
        let w = cpu_values::<f32>(self.name(), s2, l2)?;
        let (m, k) = l1.shape().dims2()?;
        let (n, k2) = l2.shape().dims2()?;
        if k != k2 {
            bail!(
                "gemm-wt: x {:?} and W {:?} do not chain",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = output_buffer(m * n);
        gemm::gemm_crate_wt(x, w, m, n, k, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// [`matmul_wt`] for inference: f32 CPU through the small GEMM on AVX-512, else `GemmWt` (no zero
/// fill); off the CPU or off f32, candle's matmul.
pub fn matmul_wt_inference(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !(kernels_run_on(x.device()) && x.dtype() == DType::F32 && w.dtype() == DType::F32) {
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
    /// Just the product plus bias.
    Nothing,
    /// erf GELU
    Gelu,
    /// ReLU
    Relu,
    /// `residual + ·` (same shape as the output)
    Residual(&'a Tensor),
}

/// A packed copy, tied to the id of the weight tensor it was made from.
type Tied<P> = std::sync::Arc<std::sync::OnceLock<Option<(candle_core::TensorId, P)>>>;

/// The packed copy of one `nn.Linear` weight for the inference GEMM, at the precision the pack
/// was made for: f32 (`gemm::PackedWeight`) or bf16 (`gemm::PackedWeightBf16`, rounded once per
/// model). Made by the first inference forward that uses it and kept for the next ones (a model
/// struct holds one per Linear; clones share it). Only for weights that cannot change: a weight
/// that is a `Var` (a model being fine-tuned, whose live weights are also evaluated) is packed
/// during every call instead, and the copy is tied to the weight tensor's id, so a struct given
/// another weight never reads a stale one. A model's precision is that of its packs
/// (`set_precision` on the models makes new ones).
#[derive(Clone, Default)]
pub struct WeightPack {
    precision: Precision,
    f32: Tied<gemm::PackedWeight>,
    bf16: Tied<gemm::PackedWeightBf16>,
    /// Where no kernel of ours runs (the GPU): the weight cast to bf16 once, for candle's bf16
    /// matmul, instead of on every call.
    cast_bf16: Tied<Tensor>,
}

impl std::fmt::Debug for WeightPack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let state = match (self.f32.get(), self.bf16.get(), self.cast_bf16.get()) {
            (None, None, None) => "not packed",
            (Some(Some(_)), _, _) | (_, Some(Some(_)), _) => "packed",
            (_, _, Some(Some(_))) => "cast to bf16",
            _ => "not packable",
        };
        write!(f, "WeightPack({}, {state})", self.precision.name())
    }
}

impl WeightPack {
    /// An empty pack for products at `precision`.
    pub fn new(precision: Precision) -> Self {
        Self {
            precision,
            ..Self::default()
        }
    }

    /// The precision this pack's products run at.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The f32 packed copy of `w` [N, K], made now if this is the first call; None where the
    /// kernel does not run, `w` may change, or the pack is for bf16 products.
    fn get(&self, w: &Tensor) -> Option<&gemm::PackedWeight> {
        if self.precision != Precision::F32 || !use_small_gemm() || !packable(w) {
            return None;
        }
        tied(&self.f32, w, gemm::PackedWeight::new)
    }

    /// The bf16 packed copy of `w`, as [`Self::get`]; None also where no bf16 kernel runs.
    fn get_bf16(&self, w: &Tensor) -> Option<&gemm::PackedWeightBf16> {
        if self.precision != Precision::Bf16 || gemm::Bf16Kernel::best().is_none() || !packable(w) {
            return None;
        }
        tied(&self.bf16, w, gemm::PackedWeightBf16::new)
    }

    /// `w` cast to bf16 on its device, made on the first call, for candle's bf16 matmul where
    /// the kernels do not run; None for f32 products, on the kernels' CPU, or for a `Var`.
    fn get_cast_bf16(&self, w: &Tensor) -> Option<Tensor> {
        if self.precision != Precision::Bf16 || w.is_variable() || kernels_run_on(w.device()) {
            return None;
        }
        tied_with(&self.cast_bf16, w, |w| w.to_dtype(DType::BF16).ok()).cloned()
    }
}

impl WeightPack {
    /// The packed copy of `w` at this pack's precision ([`Self::get`] or [`Self::get_bf16`]).
    fn packed(&self, w: &Tensor) -> Option<Packed<'_>> {
        match self.precision {
            Precision::F32 => self.get(w).map(Packed::F32),
            Precision::Bf16 => self.get_bf16(w).map(Packed::Bf16),
        }
    }
}

/// A weight that may be packed once: f32, on the CPU, not a `Var`.
fn packable(w: &Tensor) -> bool {
    !w.is_variable() && kernels_run_on(w.device()) && w.dtype() == DType::F32
}

/// The copy in `cell`, packed from `w` by `pack` on the first call; None if `w` is not the
/// tensor it was made from.
fn tied<'a, P>(
    cell: &'a Tied<P>,
    w: &Tensor,
    pack: impl FnOnce(&[f32], usize, usize) -> P,
) -> Option<&'a P> {
    tied_with(cell, w, |w| {
        let (n, k) = w.dims2().ok()?;
        let values = w.contiguous().ok()?;
        let (g, l) = values.storage_and_layout();
        let ws = storage_values(OP, &g, l).ok()?;
        Some(pack(ws, n, k))
    })
}

/// The copy in `cell`, made from `w` by `make` on the first call (None: it cannot be made);
/// None if `w` is not the tensor it was made from.
fn tied_with<'a, P>(
    cell: &'a Tied<P>,
    w: &Tensor,
    make: impl FnOnce(&Tensor) -> Option<P>,
) -> Option<&'a P> {
    let entry = cell.get_or_init(|| Some((w.id(), make(w)?)));
    match entry {
        Some((id, packed)) if *id == w.id() => Some(packed),
        _ => None,
    }
}

/// `after(lin(x))` for inference, with `lin` an `nn.Linear` [out, in] and x [.., in]: on
/// AVX-512 CPUs one pass of the small GEMM with the bias and `after` applied to each finished tile,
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
    let cpu_f32 = kernels_run_on(x.device()) && x.dtype() == DType::F32 && w.dtype() == DType::F32;
    let bf16_pack = pack.filter(|p| p.precision() == Precision::Bf16);
    let bf16 = bf16_pack.is_some();
    if let Some(p) = bf16_pack.filter(|_| !(cpu_f32 && gemm::Bf16Kernel::best().is_some())) {
        return rounded_linear_inference(x, lin, p, after);
    }
    if !(bf16 || cpu_f32 && use_small_gemm()) {
        let y = matmul_wt_inference(x, w)?; // gemm crate or candle: no recursion back here
        return finish_unfused(y, lin.bias(), after);
    }
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let m: usize = dims[..dims.len() - 1].iter().product();
    let (n, k2) = w.dims2()?;
    if k != k2 {
        bail!(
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
                bail!(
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
        storage_values(OP, &xg, xl)?,
        storage_values(OP, &wg, wl)?,
        storage_values(OP, &bg, bl)?,
    );
    let rg = residual.as_ref().map(|r| r.storage_and_layout());
    let epilogue = match (&rg, after) {
        (Some((g, l)), _) => Epilogue::BiasResidual {
            bias: bs,
            residual: storage_values(OP, g, l)?,
        },
        (None, _) if no_bias => Epilogue::None,
        (None, After::Gelu) => Epilogue::BiasGelu(bs),
        (None, After::Relu) => Epilogue::BiasRelu(bs),
        (None, _) => Epilogue::Bias(bs),
    };
    let mut out = output_buffer(m * n);
    if bf16 {
        // a weight that may change (a Var) is rounded and packed for this call only
        let owned;
        let packed = match pack.and_then(|p| p.get_bf16(lin.weight())) {
            Some(packed) => packed,
            None => {
                owned = gemm::PackedWeightBf16::new(ws, n, k);
                &owned
            }
        };
        gemm::gemm_wt_bf16(xs, packed, m, n, k, epilogue, &mut out);
    } else {
        let weights = match pack.and_then(|p| p.get(lin.weight())) {
            Some(packed) => Weights::Packed(packed),
            None => Weights::Rows(ws),
        };
        gemm::gemm_wt(xs, weights, m, n, k, epilogue, &mut out);
    }
    Tensor::from_vec(out, shape, x.device())
}

/// The bias and `after` on a matmul's output `y`, one op each.
fn finish_unfused(y: Tensor, bias: Option<&Tensor>, after: After) -> Result<Tensor> {
    match (after, bias) {
        (After::Nothing, None) => Ok(y),
        (After::Nothing, Some(b)) => y.broadcast_add(b),
        (After::Gelu, Some(b)) => bias_gelu_erf_inference(&y, b),
        (After::Gelu, None) => gelu_erf_inference(&y),
        (After::Relu, Some(b)) => y.broadcast_add(b)?.relu(),
        (After::Relu, None) => y.relu(),
        (After::Residual(r), Some(b)) => add_bias_residual_inference(r, &y, b),
        (After::Residual(r), None) => r + y,
    }
}

/// A bf16 product where no bf16 kernel of ours runs. Where the kernels do not run (the CUDA
/// build's GPU, or `LJEPA_KERNELS=candle`): candle's bf16 matmul on the weight cast once (the
/// pack's copy; a `Var` is cast per call), its output widened back to x's dtype. On a CPU with
/// neither AVX-512 nor AVX2 + FMA: x and W rounded to bf16 (candle's conversion: ties to even,
/// subnormals kept) and the f32 path, which computes the same products exactly and sums them in
/// f32.
fn rounded_linear_inference(
    x: &Tensor,
    lin: &candle_nn::Linear,
    pack: &WeightPack,
    after: After,
) -> Result<Tensor> {
    let w = lin.weight();
    if kernels_run_on(x.device()) {
        let rounded = candle_nn::Linear::new(bf16_rounded(w)?, lin.bias().cloned());
        return packed_linear_inference(&bf16_rounded(x)?, &rounded, None, after);
    }
    let w16 = match pack.get_cast_bf16(w) {
        Some(w16) => w16,
        None => w.to_dtype(DType::BF16)?,
    };
    let y = matmul_wt(&x.to_dtype(DType::BF16)?, &w16)?.to_dtype(x.dtype())?;
    finish_unfused(y, lin.bias(), after)
}

/// `x + out_proj(MHA(in_proj(x)))` over x [B, L, D] for inference, softmax logits scaled by
/// `scale`. Where both weights pack and D is a multiple of 64, one fused pass of
/// `gemm::residual_attention` (q, k, v, the heads and the out-projection per sample and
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
    let usable = kernels_run_on(x.device())
        && x.dtype() == DType::F32
        && in_proj.bias().is_some()
        && out_proj.bias().is_some();
    // the in-projection is f32 at either precision; the out-projection's pack is its own
    let packed = if usable {
        let pq = packs[0].get(in_proj.weight());
        pq.zip(packs[1].packed(out_proj.weight()))
    } else {
        None
    };
    if let Some((pq, po)) = packed {
        if pq.dims() != (3 * d, d) || po.dims() != (d, d) {
            bail!(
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
            storage_values(OP, &qg, ql)?,
            storage_values(OP, &og, ol)?,
            storage_values(OP, &xg, xl)?,
        );
        let mut out = output_buffer(b * l * d);
        let (s, dims) = (scale as f32, (b, l));
        let fused = match po {
            Packed::F32(po) => {
                gemm::residual_attention(xs, dims, pq, bq, heads, s, po, bo, &mut out)
            }
            Packed::Bf16(po) => {
                gemm::residual_attention_bf16(xs, dims, pq, bq, heads, s, po, bo, &mut out)
            }
        };
        if fused {
            return Tensor::from_vec(out, (b, l, d), x.device());
        }
    }
    let qkv = packed_linear_inference(&x, in_proj, Some(packs[0]), After::Nothing)?;
    let o = packed_attention_inference(&qkv, heads, scale)?;
    packed_linear_inference(&o, out_proj, Some(packs[1]), After::Residual(&x))
}

/// `x + fc2(gelu(fc1(norm(x))))`, the MLP half of a pre-norm block, for inference, with `norm`
/// a LayerNorm given as (weight, bias, eps). Where both
/// weights pack (f32 CPU with AVX-512, weights that are not `Var`s) one fused pass of
/// `gemm::residual_mlp`, whose hidden activations never leave L2 and whose result is
/// bit-equal to the three ops it replaces (its LayerNorm is its own, not candle's); elsewhere
/// LayerNorm, fc1 with the GELU, and fc2 with the residual, one op each.
pub fn residual_mlp_inference(
    x: &Tensor,
    (norm_weight, norm_bias, eps): (&Tensor, &Tensor, f64),
    fc1: &candle_nn::Linear,
    fc2: &candle_nn::Linear,
    packs: [&WeightPack; 2],
) -> Result<Tensor> {
    let fused = kernels_run_on(x.device())
        && x.dtype() == DType::F32
        && norm_weight.dtype() == DType::F32
        && fc1.bias().is_some()
        && fc2.bias().is_some();
    let packed = if fused {
        // fused at one precision; packs of two (never made by the models) take the ops
        match (packs[0].packed(fc1.weight()), packs[1].packed(fc2.weight())) {
            (Some(Packed::F32(a)), Some(Packed::F32(b))) => Some(MlpPacks::F32(a, b)),
            (Some(Packed::Bf16(a)), Some(Packed::Bf16(b))) => Some(MlpPacks::Bf16(a, b)),
            _ => None,
        }
    } else {
        None
    };
    let Some(packed) = packed else {
        let h = layer_norm_inference(x, norm_weight, norm_bias, eps)?;
        let h = packed_linear_inference(&h, fc1, Some(packs[0]), After::Gelu)?;
        return packed_linear_inference(&h, fc2, Some(packs[1]), After::Residual(x));
    };
    let d = *x.dims().last().unwrap_or(&0);
    let (dims1, dims2) = match packed {
        MlpPacks::F32(p1, p2) => (p1.dims(), p2.dims()),
        MlpPacks::Bf16(p1, p2) => (p1.dims(), p2.dims()),
    };
    if dims1.1 != d || dims2 != (d, dims1.0) {
        bail!(
            "mlp: input {:?} does not chain with fc1 {:?} and fc2 {:?}",
            x.shape(),
            fc1.weight().shape(),
            fc2.weight().shape()
        );
    }
    let m = x.elem_count() / d.max(1);
    let x = x.contiguous()?;
    let tensors = [
        norm_weight.contiguous()?,
        norm_bias.contiguous()?,
        fc1.bias().expect("checked above").contiguous()?,
        fc2.bias().expect("checked above").contiguous()?,
    ];
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let values = guards
        .iter()
        .map(|(g, l)| storage_values(OP, g, l))
        .collect::<Result<Vec<_>>>()?;
    let (xg, xl) = x.storage_and_layout();
    let xs = storage_values(OP, &xg, xl)?;
    let rn = RowNorm {
        weight: values[0],
        bias: values[1],
        eps: eps as f32,
    };
    let mut out = output_buffer(m * d);
    match packed {
        MlpPacks::F32(p1, p2) => {
            gemm::residual_mlp(xs, m, rn, p1, values[2], p2, values[3], &mut out)
        }
        MlpPacks::Bf16(p1, p2) => {
            gemm::residual_mlp_bf16(xs, m, rn, p1, values[2], p2, values[3], &mut out)
        }
    }
    Tensor::from_vec(out, x.shape(), x.device())
}

/// One weight's packed copy at its pack's precision, for the fused kernels that take either
/// (the attention half's out-projection, the MLP half's fc1 and fc2).
#[derive(Clone, Copy)]
enum Packed<'a> {
    F32(&'a gemm::PackedWeight),
    Bf16(&'a gemm::PackedWeightBf16),
}

impl Packed<'_> {
    fn dims(&self) -> (usize, usize) {
        match self {
            Self::F32(p) => p.dims(),
            Self::Bf16(p) => p.dims(),
        }
    }
}

/// fc1's and fc2's packs for the fused MLP half, at one precision.
#[derive(Clone, Copy)]
enum MlpPacks<'a> {
    F32(&'a gemm::PackedWeight, &'a gemm::PackedWeight),
    Bf16(&'a gemm::PackedWeightBf16, &'a gemm::PackedWeightBf16),
}

/// `x·Wᵀ` for x [.., in] and W [out, in] (an nn.Linear without its bias), as one 2-D matmul
/// (off the kernels' CPU in row blocks of one shape: [`fixed_shape::matmul`]).
pub fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = fixed_shape::matmul(&x.contiguous()?.reshape((rows, k))?, &w.t()?)?;
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    y.reshape(out)
}
