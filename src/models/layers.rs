//! Building blocks shared by the models, with PyTorch's parameter names (blocks that one model
//! alone uses live in that model's file).

use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::ops::layer_norm_inference;
use super::ops::train;

/// `nn.Linear`: weight [out, in], optional bias.
pub fn linear(vb: &VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    let w = vb.get((out_dim, in_dim), "weight")?;
    let b = if bias {
        Some(vb.get(out_dim, "bias")?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// `nn.LayerNorm` with an explicit eps (DINOv2 uses 1e-6, VideoSAUR and C-JEPA 1e-5).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl LayerNorm {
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
