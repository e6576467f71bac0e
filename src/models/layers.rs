//! Building blocks shared by the models, with PyTorch's parameter names.

use candle_core::{Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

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
    /// The path for modules that are fine-tuned, because candle's fused kernel passes no
    /// gradient (candle.md §0.1): on CPU our fused LayerNorm with its own backward
    /// (`train_ops::layer_norm`), elsewhere `layer_norm_slow`, built from primitive ops.
    pub fn forward_differentiable(&self, x: &Tensor) -> Result<Tensor> {
        if super::train_ops::supported(x) {
            return super::train_ops::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
    }
}

impl Module for LayerNorm {
    /// The fused kernel: fast, but it passes no gradient (candle.md §0.1), so it is only used
    /// in frozen, inference-only modules.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
    }
}

/// Multi-head attention over a packed `qkv` projection (VideoSAUR `self_attn`).
///
/// Quirk kept from the source (videosaur.md §0.3): the code computes `q / head_dim**-0.5`, so the
/// logits are **multiplied** by √head_dim instead of divided.
#[derive(Clone, Debug)]
pub struct PackedQkvAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    qkv: Linear,
    out_proj: Linear,
    heads: usize,
    dim: usize,
}

impl PackedQkvAttention {
    pub fn new(vb: &VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        let qkv_w = vb.get((3 * dim, dim), "qkv.weight")?;
        let qkv_b = vb.get(3 * dim, "qkv.bias")?;
        let part = |i: usize| -> Result<Linear> {
            Ok(Linear::new(
                qkv_w.narrow(0, i * dim, dim)?.contiguous()?,
                Some(qkv_b.narrow(0, i * dim, dim)?.contiguous()?),
            ))
        };
        Ok(Self {
            q: part(0)?,
            k: part(1)?,
            v: part(2)?,
            qkv: Linear::new(qkv_w, Some(qkv_b)),
            out_proj: linear(&vb.pp("out_proj"), dim, dim, true)?,
            heads,
            dim,
        })
    }

    fn split_heads(&self, t: &Tensor) -> Result<Tensor> {
        let (b, n, _) = t.dims3()?;
        t.reshape((b, n, self.heads, self.dim / self.heads))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `x` [B,Nq,D] gives the queries; keys and values come from `memory` [B,Nk,D] when given
    /// (cross-attention, the decoder's allocator), else from `x`.
    pub fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let (b, nq, d) = x.dims3()?;
        let (q, k, v) = match memory {
            None => {
                let qkv = self.qkv.forward(x)?;
                (
                    qkv.narrow(D::Minus1, 0, d)?,
                    qkv.narrow(D::Minus1, d, d)?,
                    qkv.narrow(D::Minus1, 2 * d, d)?,
                )
            }
            Some(m) => (self.q.forward(x)?, self.k.forward(m)?, self.v.forward(m)?),
        };
        let hd = d / self.heads;
        let q = (self.split_heads(&q)? * (hd as f64).sqrt())?;
        let (k, v) = (self.split_heads(&k)?, self.split_heads(&v)?);
        let att = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let o = att.matmul(&v)?.transpose(1, 2)?.reshape((b, nq, d))?;
        self.out_proj.forward(&o)
    }
}

/// VideoSAUR `TransformerEncoderLayer`: pre-norm, ReLU FFN, no LayerScale, dropout 0.
#[derive(Clone, Debug)]
pub struct VideoSaurBlock {
    self_attn: PackedQkvAttention,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl VideoSaurBlock {
    pub fn new(vb: &VarBuilder, dim: usize, heads: usize, mlp: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            self_attn: PackedQkvAttention::new(&vb.pp("self_attn"), dim, heads)?,
            linear1: linear(&vb.pp("linear1"), dim, mlp, true)?,
            linear2: linear(&vb.pp("linear2"), mlp, dim, true)?,
            norm1: LayerNorm::new(&vb.pp("norm1"), dim, eps)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), dim, eps)?,
        })
    }

    /// `memory` is used as it is: the block does not normalise it (videosaur.md §3.6).
    pub fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.norm1.forward(x)?, memory)?)?;
        let h = self
            .linear2
            .forward(&self.linear1.forward(&self.norm2.forward(&x)?)?.relu()?)?;
        x + h
    }
}

/// VideoSAUR `TransformerEncoder`: a stack of blocks, no final norm.
#[derive(Clone, Debug)]
pub struct VideoSaurTransformer {
    blocks: Vec<VideoSaurBlock>,
}

impl VideoSaurTransformer {
    pub fn new(
        vb: &VarBuilder,
        n_blocks: usize,
        dim: usize,
        heads: usize,
        mlp: usize,
        eps: f64,
    ) -> Result<Self> {
        let blocks = (0..n_blocks)
            .map(|i| VideoSaurBlock::new(&vb.pp("blocks").pp(i), dim, heads, mlp, eps))
            .collect::<Result<_>>()?;
        Ok(Self { blocks })
    }

    pub fn forward(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let mut x = x.clone();
        for b in &self.blocks {
            x = b.forward(&x, memory)?;
        }
        Ok(x)
    }
}
