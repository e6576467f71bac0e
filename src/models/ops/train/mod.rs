//! The training ops **with their own backward** for the predictor's training forward
//! (fine-tuning): candle custom ops around the kernels of `ljepa_kernels::train`.
//!
//! The differentiable predictor built from candle's primitive ops spends most of a training step
//! outside GEMM (`perf` on a batch-16 v6e step: element-wise binary ops 19 %, strided copies and
//! reductions 9 %, zero-filled gradient buffers 4 %, scalar `expf`/`erff` 7 %, page faults; GEMM
//! 13 %): every op of the composition is a graph node with a fresh output, a zero-initialised
//! gradient and its own backward sweep. Three groups of ops carry almost all of it, and each
//! becomes one candle custom op whose backward is one more fused kernel:
//!
//! * `attention`: packed qkv [B,L,3D] → merged heads [B,L,D], softmax and attention dropout
//!   inside (`attention_masked`: with a key-padding mask, for the ALOE head's padded text). The backward recomputes the probabilities (L = 72 at full size: cheaper than
//!   keeping [B,H,L,L] alive) and uses δᵢ = dOᵢ·Oᵢ for the softmax's row term (FlashAttention's
//!   identity, which holds with dropout because O is the output after it).
//! * `layer_norm`: LayerNorm over the last axis with weight and bias (candle's fused LN has no
//!   backward at all; `layer_norm_slow` is seven ops).
//! * `bias_act_with`: `act(x + bias) · keep/(1−p)` for an `nn.Linear` whose matmul ran as one 2-D GEMM:
//!   the bias add, the activation (identity, exact GELU or ReLU) and the dropout that follows it
//!   in one sweep.
//!
//! The kernels are generic over f32 (what runs) and f64 (the dtype of the parity tests against
//! PyTorch, which hold these backwards to ~1e-11). Reductions over rows (the bias and LN
//! parameter gradients) run over fixed 64-row chunks whose partial sums are added in order, so
//! the result does not depend on the thread count: resumed runs stay bit-exact. Every kernel is
//! also compiled with AVX-512 / AVX2 and picked at run time (see `ljepa_kernels::cpu`).
//!
//! CPU only; `supported` says whether a tensor can take this path, and the predictor keeps its
//! composition of candle ops for every other device (the CUDA build).

use std::sync::Arc;

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape,
    Tensor, WithDType,
};
use ljepa_kernels::train::{self, Real};

/// The activation of `bias_act_with`: identity, exact GELU or ReLU.
pub use ljepa_kernels::train::Act;

use super::{contiguous, kernels_run_on, with_values};

const OP_LN: &str = "train-layer-norm";
const OP_BA: &str = "train-bias-act";

/// Whether `t` can use the fused training kernels (CPU, f32 or f64).
pub(crate) fn supported(t: &Tensor) -> bool {
    kernels_run_on(t.device()) && matches!(t.dtype(), DType::F32 | DType::F64)
}

// ------------------------------------------------------------------------------------------------
// Attention

struct Attention {
    heads: usize,
    scale: f64,
    /// Dropout keep masks [B, H, L, L] (1 = keep), or None.
    keep: Option<Arc<Vec<u8>>>,
    /// 1/(1−p), applied to kept entries.
    drop_scale: f64,
    /// Key-padding mask [B, L] (0 = the key is ignored), or None.
    key_keep: Option<Arc<Vec<u8>>>,
}

impl Attention {
    fn dims(&self, shape: &Shape) -> Result<(usize, usize, usize)> {
        let (b, l, d3) = shape.dims3()?;
        let d = d3 / 3;
        if d3 % 3 != 0 || d % self.heads != 0 {
            bail!(
                "train-attention: width {d3} is not 3 × {} heads × head_dim",
                self.heads
            );
        }
        if let Some(k) = &self.keep {
            if k.len() != b * self.heads * l * l {
                bail!(
                    "train-attention: dropout mask of {} values, expected [{b},{},{l},{l}]",
                    k.len(),
                    self.heads
                );
            }
        }
        if let Some(k) = &self.key_keep {
            if k.len() != b * l {
                bail!(
                    "train-attention: key mask of {} values, expected [{b},{l}]",
                    k.len()
                );
            }
            if k.chunks_exact(l.max(1)).any(|s| s.iter().all(|&v| v == 0)) {
                bail!("train-attention: a sample's key mask ignores every key");
            }
        }
        Ok((b, l, d))
    }

    fn fwd<T: Real>(&self, x: &[T], b: usize, l: usize, d: usize) -> Vec<T> {
        let keep = self.keep.as_deref().map(|k| k.as_slice());
        let key_keep = self.key_keep.as_deref().map(|k| k.as_slice());
        let (s, ds) = (self.scale, self.drop_scale);
        train::attention_forward(x, keep, key_keep, (b, l, d), self.heads, s, ds)
    }

    fn bwd_typed<T: Real + WithDType>(
        &self,
        x: &Tensor,
        out: &Tensor,
        g: &Tensor,
    ) -> Result<Tensor> {
        let (b, l, d) = self.dims(x.shape())?;
        let keep = self.keep.as_deref().map(|k| k.as_slice());
        let key_keep = self.key_keep.as_deref().map(|k| k.as_slice());
        let op = "train-attention";
        let dx = with_values::<T, _>(op, x, |xs| {
            with_values::<T, _>(op, out, |os| {
                with_values::<T, _>(op, g, |gs| {
                    let (s, ds) = (self.scale, self.drop_scale);
                    Ok(train::attention_backward(
                        xs,
                        os,
                        gs,
                        keep,
                        key_keep,
                        (b, l, d),
                        self.heads,
                        s,
                        ds,
                    ))
                })
            })
        })?;
        Tensor::from_vec(dx, (b, l, 3 * d), &Device::Cpu)
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "train-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, lay: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, l, d) = self.dims(lay.shape())?;
        let out = match s {
            CpuStorage::F32(v) => {
                CpuStorage::F32(self.fwd(contiguous(self.name(), v, lay)?, b, l, d))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(self.fwd(contiguous(self.name(), v, lay)?, b, l, d))
            }
            _ => bail!("train-attention: f32 or f64 only"),
        };
        Ok((out, Shape::from((b, l, d))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(match arg.dtype() {
            DType::F32 => self.bwd_typed::<f32>(arg, res, grad)?,
            DType::F64 => self.bwd_typed::<f64>(arg, res, grad)?,
            dt => bail!("train-attention: no backward for {dt:?}"),
        }))
    }
}

/// Multi-head self-attention over a packed `qkv` [B,L,3D] (q | k | v row blocks, heads
/// contiguous column chunks, as torch's MultiheadAttention packs them): softmax(q·scale·kᵀ),
/// then dropout with the given keep masks [B,H,L,L] scaled by `drop_scale`, then ·v, heads
/// merged to [B,L,D]. Differentiable with respect to `qkv`.
pub fn attention(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    keep: Option<Vec<u8>>,
    drop_scale: f64,
) -> Result<Tensor> {
    attention_masked(qkv, heads, scale, keep, drop_scale, None)
}

/// [`attention`] with a key-padding mask `key_keep` [B, L] (flat; 0 = the key is ignored by every
/// query of its sample, torch's `key_padding_mask` = True): an ignored key gets probability
/// exactly 0, and its k and v rows a zero gradient. Every sample must keep at least one key.
pub(crate) fn attention_masked(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    keep: Option<Vec<u8>>,
    drop_scale: f64,
    key_keep: Option<Vec<u8>>,
) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(Attention {
        heads,
        scale,
        keep: keep.map(Arc::new),
        drop_scale,
        key_keep: key_keep.map(Arc::new),
    })
}

// ------------------------------------------------------------------------------------------------
// LayerNorm

struct LayerNormOp {
    eps: f64,
}

impl LayerNormOp {
    fn fwd<T: Real>(&self, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
        train::layer_norm_forward(x, w, b, self.eps)
    }

    fn bwd_typed<T: Real + WithDType>(
        &self,
        x: &Tensor,
        w: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let d = w.elem_count();
        let op = "train-layer-norm";
        let (dx, dw, db) = with_values::<T, _>(op, x, |xs| {
            with_values::<T, _>(op, w, |ws| {
                with_values::<T, _>(op, g, |gs| {
                    Ok(train::layer_norm_backward(xs, ws, gs, self.eps))
                })
            })
        })?;
        Ok((
            Tensor::from_vec(dx, x.shape(), &Device::Cpu)?,
            Tensor::from_vec(dw, d, &Device::Cpu)?,
            Tensor::from_vec(db, d, &Device::Cpu)?,
        ))
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "train-layer-norm"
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
        let d = l2.shape().elem_count();
        if l1.shape().dims().last() != Some(&d) || l3.shape().elem_count() != d {
            bail!(
                "train-layer-norm: input {:?}, weight {:?}, bias {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                CpuStorage::F32(self.fwd(
                    contiguous(OP_LN, x, l1)?,
                    contiguous(OP_LN, w, l2)?,
                    contiguous(OP_LN, b, l3)?,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                CpuStorage::F64(self.fwd(
                    contiguous(OP_LN, x, l1)?,
                    contiguous(OP_LN, w, l2)?,
                    contiguous(OP_LN, b, l3)?,
                ))
            }
            _ => bail!("train-layer-norm: f32 or f64 only, all three the same dtype"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, w, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, w, grad)?,
            dt => bail!("train-layer-norm: no backward for {dt:?}"),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `nn.LayerNorm` over the last axis (biased variance, eps inside the root), differentiable in
/// the input, the weight and the bias.
pub(crate) fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

// ------------------------------------------------------------------------------------------------
// Bias + activation + dropout

struct BiasAct {
    act: Act,
    /// Dropout keep masks, one per element of the input (1 = keep), or None.
    keep: Option<Arc<Vec<u8>>>,
    drop_scale: f64,
}

impl BiasAct {
    fn check(&self, x: &Shape, bias: &Shape) -> Result<usize> {
        let m = bias.elem_count();
        if x.dims().last() != Some(&m) {
            bail!("train-bias-act: input {x:?} does not end in the bias width {m}");
        }
        if let Some(k) = &self.keep {
            if k.len() != x.elem_count() {
                bail!(
                    "train-bias-act: dropout mask of {} values for an input {x:?}",
                    k.len()
                );
            }
        }
        Ok(m)
    }

    fn fwd<T: Real>(&self, x: &[T], bias: &[T]) -> Vec<T> {
        let keep = self.keep.as_deref().map(|k| k.as_slice());
        train::bias_act_forward(x, bias, keep, self.act, self.drop_scale)
    }

    fn bwd_typed<T: Real + WithDType>(
        &self,
        x: &Tensor,
        bias: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let m = self.check(x.shape(), bias.shape())?;
        let keep = self.keep.as_deref().map(|k| k.as_slice());
        let op = "train-bias-act";
        let (dx, db) = with_values::<T, _>(op, x, |xs| {
            with_values::<T, _>(op, bias, |bs| {
                with_values::<T, _>(op, g, |gs| {
                    Ok(train::bias_act_backward(
                        xs,
                        bs,
                        keep,
                        gs,
                        self.act,
                        self.drop_scale,
                    ))
                })
            })
        })?;
        Ok((
            Tensor::from_vec(dx, x.shape(), &Device::Cpu)?,
            Tensor::from_vec(db, m, &Device::Cpu)?,
        ))
    }
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "train-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.check(l1.shape(), l2.shape())?;
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(b)) => {
                CpuStorage::F32(self.fwd(contiguous(OP_BA, x, l1)?, contiguous(OP_BA, b, l2)?))
            }
            (CpuStorage::F64(x), CpuStorage::F64(b)) => {
                CpuStorage::F64(self.fwd(contiguous(OP_BA, x, l1)?, contiguous(OP_BA, b, l2)?))
            }
            _ => bail!("train-bias-act: f32 or f64 only, both the same dtype"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, db) = match x.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, bias, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, bias, grad)?,
            dt => bail!("train-bias-act: no backward for {dt:?}"),
        };
        Ok((Some(dx), Some(db)))
    }
}

/// `act(x + bias)`, then dropout with one keep value per element (`keep`, scaled by
/// `drop_scale`), over the last axis of `x` [.., M] with `bias` [M], for any [`Act`] (exact
/// GELU, identity, ReLU: its gradient passes where `x + bias` > 0, as torch's
/// `threshold_backward` on the output). Differentiable in `x` and `bias`.
pub(crate) fn bias_act_with(
    x: &Tensor,
    bias: &Tensor,
    act: Act,
    keep: Option<Vec<u8>>,
    drop_scale: f64,
) -> Result<Tensor> {
    x.contiguous()?.apply_op2(
        &bias.contiguous()?,
        BiasAct {
            act,
            keep: keep.map(Arc::new),
            drop_scale,
        },
    )
}

// ------------------------------------------------------------------------------------------------
// Mixed-precision matmul

/// `x·Wᵀ` with bf16 inputs and f32 accumulation for x [M, K] and W [N, K], f32 in and out, with a
/// backward in the same precision: dx = bf16(g)·bf16(W), dW = bf16(g)ᵀ·bf16(x) — the products
/// torch's bf16 autocast runs for an `nn.Linear`, with the master weights and every other op
/// in f32. Each product packs its right operand per call (the weight changes every step); the
/// backward's read W and x transposed while packing, and only gᵀ is copied (a blocked transpose).
#[derive(Clone, Copy)]
enum MatmulBf16 {
    /// (x [M, K], W [N, K]) → x·Wᵀ [M, N]
    Forward,
    /// (g [M, N], W [N, K]) → g·W [M, K]
    GradInput,
    /// (g [M, N], x [M, K]) → gᵀ·x [N, K]
    GradWeight,
}

impl CustomOp2 for MatmulBf16 {
    fn name(&self) -> &'static str {
        "train-matmul-bf16"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (r1, c1) = l1.shape().dims2()?;
        let (r2, c2) = l2.shape().dims2()?;
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
            bail!("train-matmul-bf16: f32 inputs only (the products round them to bf16)");
        };
        let (a, b) = (
            contiguous(self.name(), a, l1)?,
            contiguous(self.name(), b, l2)?,
        );
        let chained = match self {
            Self::Forward => c1 == c2,
            Self::GradInput => c1 == r2,
            Self::GradWeight => r1 == r2,
        };
        if !chained {
            bail!(
                "train-matmul-bf16: operands {:?} and {:?} do not chain",
                l1.shape(),
                l2.shape()
            );
        }
        use ljepa_kernels::gemm::{gemm_wt_bf16, transpose, Epilogue, PackedWeightBf16};
        // (activations [m, k], packed right operand [n, k])
        let (rows, m, n, k, packed) = match self {
            Self::Forward => (None, r1, r2, c1, PackedWeightBf16::new(b, r2, c2)),
            // g·W = g·(Wᵀ)ᵀ: the right operand is Wᵀ [K, N], read from W
            Self::GradInput => (
                None,
                r1,
                c2,
                c1,
                PackedWeightBf16::new_transposed(b, c2, r2),
            ),
            // gᵀ·x = gᵀ·(xᵀ)ᵀ: rows gᵀ [N, M], right operand xᵀ [K, M], read from x
            Self::GradWeight => (
                Some(transpose(a, r1, c1)),
                c1,
                c2,
                r1,
                PackedWeightBf16::new_transposed(b, c2, r1),
            ),
        };
        let mut out = ljepa_kernels::alloc::output_buffer(m * n);
        let rows = rows.as_deref().unwrap_or(a);
        gemm_wt_bf16(rows, &packed, m, n, k, Epilogue::None, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !matches!(self, Self::Forward) {
            bail!("train-matmul-bf16: the backward products have no backward of their own");
        }
        let g = grad.contiguous()?;
        let dx = g.apply_op2_no_bwd(w, &Self::GradInput)?;
        let dw = g.apply_op2_no_bwd(x, &Self::GradWeight)?;
        Ok((Some(dx), Some(dw)))
    }
}

/// Whether [`matmul_wt_bf16`] runs on `x` here: an f32 CPU tensor on a CPU with a bf16 GEMM of
/// `ljepa_kernels` (AMX, AVX512-BF16, or the f32 tile on rounded values: AVX-512 or AVX2 + FMA).
pub(crate) fn bf16_supported(x: &Tensor) -> bool {
    kernels_run_on(x.device())
        && x.dtype() == DType::F32
        && ljepa_kernels::gemm::Bf16Kernel::best().is_some()
}

/// `x·Wᵀ` for x [.., K] and W [N, K] in mixed precision (bf16 products, f32 accumulation, see
/// [`MatmulBf16`]), differentiable in both. Where our kernels do not run (the CUDA build's GPU,
/// `LJEPA_KERNELS=candle`): candle's bf16 matmul on x and W cast to bf16, as bf16 inference
/// there and torch's autocast compute it — its output, and the gradients it passes back to x
/// and W, are rounded to bf16 before they are widened to f32 (candle's backward of a cast
/// casts the gradient), where the kernel keeps f32 sums; that is what gives a GPU its bf16
/// matmul speed. On a CPU with the kernels but no bf16 GEMM (neither AVX-512 nor AVX2 + FMA):
/// the kernel's products and gradients by candle's f32 ops, x and W rounded to bf16 and
/// multiplied in f32 (which sums the exact products in f32), and the incoming gradient rounded
/// before both backward products, as the kernel's backward does.
pub(crate) fn matmul_wt_bf16(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !(kernels_run_on(x.device()) && kernels_run_on(w.device())) {
        let y = super::matmul_wt(&x.to_dtype(DType::BF16)?, &w.to_dtype(DType::BF16)?)?;
        return y.to_dtype(x.dtype());
    }
    if !(bf16_supported(x) && w.dtype() == DType::F32) {
        let y = super::matmul_wt(&rounded_straight_through(x)?, &rounded_straight_through(w)?)?;
        return with_gradient_rounded(&y);
    }
    let dims = x.dims().to_vec();
    let k = dims[dims.len() - 1];
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = x
        .contiguous()?
        .reshape((rows, k))?
        .apply_op2(&w.contiguous()?, MatmulBf16::Forward)?;
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    y.reshape(out)
}

/// `t` rounded to bf16 in the forward, while its gradient passes unchanged: `t + (r(t) − t)`
/// with the difference detached. Not `bf16_rounded(t)` alone: candle's cast passes a gradient
/// back through the bf16 dtype too, which would round dx and dW (the kernel sums them in f32).
/// The forward is exactly r(t): r(t) − t is exact (the two are within a factor of two), and so
/// is adding it back.
fn rounded_straight_through(t: &Tensor) -> Result<Tensor> {
    t + (super::bf16_rounded(t)? - t)?.detach()
}

/// `y` unchanged in the forward (`y` detached plus `r(y) − r(y)`, exactly zero for finite y),
/// with the gradient that reaches it rounded to bf16 on its way back: the bf16 cast inside
/// r(y) rounds what passes through it (candle's backward of a cast casts the gradient), and the
/// detached copies pass nothing.
fn with_gradient_rounded(y: &Tensor) -> Result<Tensor> {
    let r = super::bf16_rounded(y)?;
    y.detach() + (&r - r.detach())?
}

#[cfg(test)]
mod tests;
