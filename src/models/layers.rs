//! Building blocks shared by the models, with PyTorch's parameter names (blocks that one model
//! alone uses live in that model's file), and the dropout keep-mask sources of their training
//! forwards.

use std::collections::VecDeque;

use candle_core::{Device, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::ops::layer_norm_inference;
use super::ops::train::{self, Act};
use super::ops::{fixed_shape, matmul_wt};

/// `nn.Linear`: weight [out, in], optional bias.
pub(crate) fn linear(vb: &VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    let w = vb.get((out_dim, in_dim), "weight")?;
    let b = if bias {
        Some(vb.get(out_dim, "bias")?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// Exact (erf) GELU, `nn.GELU()`'s default, from primitive ops: `0.5 x (1 + erf(x / √2))`.
/// Not `Tensor::gelu_erf`: its backward hard-codes 1/√(2π) as 0.398942 (relative error 7e-7),
/// which leaves F64 gradients ~3e-7 off PyTorch's instead of ~1e-11 (measured on the full-size
/// fixtures; F32 gradients are the same either way). `erf`'s backward uses the exact constant.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    (x * 0.5)?
        * (x * std::f64::consts::FRAC_1_SQRT_2)?
            .erf()?
            .affine(1.0, 1.0)?
}

/// `nn.Linear`, then an activation, then dropout with one keep value per element (`keep`, scaled
/// by 1/(1 − p)), on a differentiable path. `fused` (CPU, f32/f64): the matmul as one 2-D GEMM
/// over all rows and the bias, the activation and the dropout as one op with its own backward
/// (ops/train), instead of a broadcast add (whose backward is a strided reduction), an activation
/// and a mask multiply, each a graph node with its own zero-filled gradient. Otherwise candle's
/// ops. `bf16`: the matmul (forward and backward) with bf16 inputs and f32 accumulation
/// (`train::matmul_wt_bf16`, mixed-precision fine-tuning); everything after it stays f32.
pub(crate) fn linear_act_train(
    x: &Tensor,
    lin: &Linear,
    act: Act,
    keep: Option<Vec<u8>>,
    p: f64,
    fused: bool,
    bf16: bool,
) -> Result<Tensor> {
    let product = |x: &Tensor| {
        if bf16 {
            train::matmul_wt_bf16(x, lin.weight())
        } else {
            matmul_wt(x, lin.weight())
        }
    };
    if fused {
        let y = product(x)?;
        let zero;
        let bias = match lin.bias() {
            Some(b) => b,
            None => {
                zero = Tensor::zeros(lin.weight().dim(0)?, x.dtype(), x.device())?;
                &zero
            }
        };
        return train::bias_act_with(&y, bias, act, keep, 1.0 / (1.0 - p));
    }
    let y = if bf16 {
        match lin.bias() {
            Some(b) => product(x)?.broadcast_add(b)?,
            None => product(x)?,
        }
    } else {
        fixed_shape::linear(x, lin)?
    };
    let y = match act {
        Act::Identity => y,
        Act::Relu => y.relu()?,
        Act::Gelu => gelu(&y)?,
    };
    match keep {
        Some(k) => {
            let m = Tensor::from_vec(k, y.dims(), y.device())?
                .to_dtype(y.dtype())?
                .affine(1.0 / (1.0 - p), 0.0)?;
            y * m
        }
        None => Ok(y),
    }
}

/// `nn.LayerNorm` with an explicit eps (DINOv2 uses 1e-6, VideoSAUR and C-JEPA 1e-5).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// Scale γ [dim].
    pub weight: Tensor,
    /// Shift β [dim].
    pub bias: Tensor,
    /// ε added to the variance before the square root.
    pub eps: f64,
}

impl LayerNorm {
    /// Loads `weight` and `bias` [dim] under `vb`.
    pub fn new(vb: &VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            bias: vb.get(dim, "bias")?,
            eps,
        })
    }

    /// The differentiable path, for modules that are fine-tuned, because candle's fused kernel
    /// passes no gradient (docs/candle.md §0.1): on CPU our fused LayerNorm with its own backward
    /// (`ops::train::layer_norm`), elsewhere `layer_norm_slow`, built from primitive ops.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if train::supported(x) {
            return train::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
    }

    /// candle's fused kernel: fast, but it passes no gradient (docs/candle.md §0.1), so it is
    /// only used in frozen, inference-only modules.
    pub fn forward_inference(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm_inference(x, &self.weight, &self.bias, self.eps)
    }

    /// The parameters as the fused inference kernels take them: (weight, bias, eps).
    pub fn parts(&self) -> (&Tensor, &Tensor, f64) {
        (&self.weight, &self.bias, self.eps)
    }
}

// ------------------------------------------------------------------------------------------------
// Dropout keep masks

/// Where a training forward gets its dropout keep masks from: 0/1 keep masks of `shape` (1 =
/// keep). The forward scales them by 1/(1-p) in the activations' dtype, as torch's dropout does.
/// The C-JEPA predictor asks, per block, for the attention probabilities [B,H,L,L], the FFN
/// hidden [B,L,mlp] and the FFN output [B,L,D]; the ALOE head for the attention probabilities,
/// the attention output [B,L,D], the FFN hidden [B,L,ffn] and the FFN output [B,L,D]
/// (`nn.TransformerEncoderLayer`'s order).
pub trait DropoutSource {
    /// 0/1 keep mask of `shape` (1 = keep, with probability 1 − p) on `device`, not yet scaled.
    fn keep_mask(&mut self, shape: &[usize], p: f64, device: &Device) -> Result<Tensor>;

    /// The same mask as flat values (row-major), for the fused training kernels.
    fn keep_mask_values(&mut self, shape: &[usize], p: f64) -> Result<Vec<u8>> {
        // masks given as floats (fixtures) are 0/1 too
        self.keep_mask(shape, p, &Device::Cpu)?
            .ne(0f64)?
            .flatten_all()?
            .to_vec1::<u8>()
    }
}

/// Bernoulli keep masks from a seeded ChaCha8 stream (candle's own RNG cannot be seeded). The
/// stream is public so a trainer can checkpoint and restore it (`get_word_pos`/`set_word_pos`).
#[derive(Debug, Clone)]
pub struct SeededDropout {
    /// The stream the masks are drawn from, one 64-bit word per mask.
    pub rng: ChaCha8Rng,
}

impl SeededDropout {
    /// A stream seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl DropoutSource for SeededDropout {
    fn keep_mask(&mut self, shape: &[usize], p: f64, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.keep_mask_values(shape, p)?, shape, device)
    }

    fn keep_mask_values(&mut self, shape: &[usize], p: f64) -> Result<Vec<u8>> {
        Ok(draw_keep_mask(&mut self.rng, shape.iter().product(), p))
    }
}

/// Dropout keep values for `n` elements (1 = keep, with probability 1 − p) from one 64-bit draw
/// of `rng`: element i is kept iff the high 32 bits of the i-th output of SplitMix64 seeded with
/// that draw are ≥ p·2³². Counter-based, so the mask fills in parallel, vectorised, with the
/// same values for any thread count (drawing every element from ChaCha, as f64s, was 9–11 % of a
/// fine-tuning step).
pub fn draw_keep_mask(rng: &mut ChaCha8Rng, n: usize, p: f64) -> Vec<u8> {
    let seed = rng.next_u64();
    let threshold = (p.clamp(0.0, 1.0) * 4_294_967_296.0).round() as u64;
    ljepa_kernels::dropout::keep_mask(seed, n, threshold)
}

/// Given 0/1 keep masks, used in order (parity tests against PyTorch with the same masks).
#[derive(Debug, Clone, Default)]
pub struct FixedDropout {
    /// The masks still to hand out, front first; each request takes the next one (its shape must
    /// match).
    pub masks: VecDeque<Tensor>,
}

impl DropoutSource for FixedDropout {
    fn keep_mask(&mut self, shape: &[usize], _: f64, _: &Device) -> Result<Tensor> {
        let m = self.masks.pop_front().ok_or_else(|| {
            candle_core::Error::Msg("FixedDropout: ran out of dropout masks".into())
        })?;
        if m.dims() != shape {
            candle_core::bail!(
                "FixedDropout: next mask has shape {:?}, the forward needs {shape:?}",
                m.dims()
            );
        }
        Ok(m)
    }
}

/// The next keep mask as flat values when dropout is on (the fused kernels take them so).
pub(crate) fn next_keep(
    shape: &[usize],
    p: f64,
    src: &mut Option<&mut dyn DropoutSource>,
) -> Result<Option<Vec<u8>>> {
    match src {
        Some(s) if p > 0.0 => Ok(Some(s.keep_mask_values(shape, p)?)),
        _ => Ok(None),
    }
}

/// `x * (keep / (1 - p))`, the scale formed in x's dtype (an f32 1/0.9 would put F64 gradients
/// 4e-8 off PyTorch's).
pub(crate) fn dropout(
    x: &Tensor,
    p: f64,
    src: &mut Option<&mut dyn DropoutSource>,
) -> Result<Tensor> {
    match src {
        Some(s) if p > 0.0 => {
            let m = s
                .keep_mask(x.dims(), p, x.device())?
                .to_dtype(x.dtype())?
                .affine(1.0 / (1.0 - p), 0.0)?;
            x * m
        }
        _ => Ok(x.clone()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keep_masks_have_the_right_rate_and_ignore_the_thread_count() {
        let n = 1_000_003;
        let draw = |threads: usize, p: f64| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| draw_keep_mask(&mut ChaCha8Rng::seed_from_u64(5), n, p))
        };
        for p in [0.1, 0.5] {
            let m = draw(1, p);
            assert_eq!(m, draw(4, p), "p {p}");
            let kept = m.iter().map(|&k| k as f64).sum::<f64>() / n as f64;
            // binomial standard deviation is < 5e-4 here
            assert!((kept - (1.0 - p)).abs() < 3e-3, "p {p}: kept {kept}");
        }
        assert!(draw(2, 0.0).iter().all(|&k| k == 1));
        assert!(draw(2, 1.0).iter().all(|&k| k == 0));
        // successive masks from one stream differ
        let mut r = ChaCha8Rng::seed_from_u64(5);
        assert_ne!(
            draw_keep_mask(&mut r, 4096, 0.5),
            draw_keep_mask(&mut r, 4096, 0.5)
        );
    }
}
