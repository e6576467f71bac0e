//! DINOv2 ViT backbone with transformers-4.x parameter names (docs/videosaur.md §3.2).
//!
//! Our own module rather than candle-transformers' `dinov2`: that one uses LN eps 1e-5, tanh
//! GELU, a nearest-neighbour position resize and fails for batch > 1 (docs/candle.md §4). Here the
//! position table arrives already resampled by the exporter
//! (`embeddings.position_embeddings_resampled`), so Rust never resamples.

use candle_core::{Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::{linear, LayerNorm};
use super::ops::fixed_shape;
use super::ops::{
    packed_linear_inference, residual_mlp_inference, wide_head_attention_inference, After,
    Precision, WeightPack,
};

/// The DINOv2 backbone's sizes and checkpoint conventions (`backbone` in a `videosaur_encoder`
/// file's config; DINOv2-S values in docs/formats.md §2.1).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Dinov2Config {
    /// Token width C (384).
    pub hidden_size: usize,
    /// Transformer layers (12).
    pub num_layers: usize,
    /// Attention heads (6, so 64 dims each).
    pub num_heads: usize,
    /// Hidden width of each layer's MLP (1536).
    pub mlp_dim: usize,
    /// Patch side in pixels (14); a 196 px frame gives a 14×14 grid.
    pub patch_size: usize,
    /// Side of the grid the checkpoint's position table was trained for (37 for 518 px).
    pub source_grid: usize,
    /// ε of the backbone's LayerNorms (1e-6, unlike VideoSAUR's 1e-5).
    pub layer_norm_eps: f64,
    /// `hf` (transformers-4.x names) or `timm`; the export always stores HF names.
    pub naming: String,
    /// HF checkpoints take features after the final LayerNorm; timm feature extractors before it.
    pub final_layernorm: bool,
    /// How the exporter resampled the position table (recorded for provenance).
    pub pos_interp: String,
}

/// One pre-norm ViT block. The constant factors of the PyTorch graph are folded into the weights
/// at load time (the numbers equal the unfolded graph's up to f32 rounding, ~1e-7 relative):
/// the 1/√head_dim attention scale into the query rows, and each LayerScale γ into the rows of
/// the projection it multiplies, `γ ⊙ (x·Wᵀ + b) = x·(γ ⊙ W)ᵀ + γ ⊙ b`.
struct Dinov2Layer {
    norm1: LayerNorm,
    /// q, k and v stacked, without their bias: the attention adds `qkv_bias` as it gathers
    /// each head's q, k and v
    qkv: Linear,
    qkv_bias: Tensor,
    dense: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    num_heads: usize,
    /// qkv's, dense's, fc1's and fc2's weights packed for the inference GEMM
    packs: [WeightPack; 4],
}

/// Scales the output rows of a Linear by `gamma` [out].
fn scale_rows(w: Tensor, b: Tensor, gamma: &Tensor) -> Result<Linear> {
    Ok(Linear::new(
        w.broadcast_mul(&gamma.unsqueeze(1)?)?,
        Some(b.mul(gamma)?),
    ))
}

impl Dinov2Layer {
    fn new(vb: &VarBuilder, c: &Dinov2Config) -> Result<Self> {
        let h = c.hidden_size;
        let att = vb.pp("attention").pp("attention");
        let q_scale = 1.0 / ((h / c.num_heads) as f64).sqrt();
        // q, k and v are separate Linears in HF; one packed matmul computes the same numbers faster.
        let w = Tensor::cat(
            &[
                (att.get((h, h), "query.weight")? * q_scale)?,
                att.get((h, h), "key.weight")?,
                att.get((h, h), "value.weight")?,
            ],
            0,
        )?;
        let b = Tensor::cat(
            &[
                (att.get(h, "query.bias")? * q_scale)?,
                att.get(h, "key.bias")?,
                att.get(h, "value.bias")?,
            ],
            0,
        )?;
        let dense = vb.pp("attention").pp("output").pp("dense");
        let fc2 = vb.pp("mlp").pp("fc2");
        Ok(Self {
            norm1: LayerNorm::new(&vb.pp("norm1"), h, c.layer_norm_eps)?,
            qkv: Linear::new(w, None),
            qkv_bias: b,
            dense: scale_rows(
                dense.get((h, h), "weight")?,
                dense.get(h, "bias")?,
                &vb.get(h, "layer_scale1.lambda1")?,
            )?,
            norm2: LayerNorm::new(&vb.pp("norm2"), h, c.layer_norm_eps)?,
            fc1: linear(&vb.pp("mlp").pp("fc1"), h, c.mlp_dim, true)?,
            fc2: scale_rows(
                fc2.get((h, c.mlp_dim), "weight")?,
                fc2.get(h, "bias")?,
                &vb.get(h, "layer_scale2.lambda1")?,
            )?,
            num_heads: c.num_heads,
            packs: Default::default(),
        })
    }

    fn set_precision(&mut self, precision: Precision) {
        self.packs = std::array::from_fn(|_| WeightPack::new(precision));
    }

    fn forward_inference(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.norm1.forward_inference(x)?;
        let y = packed_linear_inference(&h, &self.qkv, Some(&self.packs[0]), After::Nothing)?;
        let precision = self.packs[0].precision();
        let o = wide_head_attention_inference(&y, &self.qkv_bias, self.num_heads, precision)?;
        let x = packed_linear_inference(&o, &self.dense, Some(&self.packs[1]), After::Residual(x))?;
        // exact (erf) GELU, as HF's "gelu"; the layer scale is folded into fc2
        let packs = [&self.packs[2], &self.packs[3]];
        residual_mlp_inference(&x, self.norm2.parts(), &self.fc1, &self.fc2, packs)
    }
}

pub(crate) struct Dinov2 {
    cfg: Dinov2Config,
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Tensor,
    pos_table: Tensor,
    layers: Vec<Dinov2Layer>,
    layernorm: Option<LayerNorm>,
    grid: usize,
}

/// Whether `LJEPA_NO_FRAME_SPLIT` is set (a measuring switch, docs/kernels.md): read once.
fn frame_split_off() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var_os("LJEPA_NO_FRAME_SPLIT").is_some())
}

impl Dinov2 {
    /// `vb` points at `encoder.module.backbone`.
    pub fn new(vb: &VarBuilder, cfg: &Dinov2Config, image_size: usize) -> Result<Self> {
        let (h, p) = (cfg.hidden_size, cfg.patch_size);
        let grid = image_size / p;
        let emb = vb.pp("embeddings");
        let patch_weight = emb
            .get((h, 3, p, p), "patch_embeddings.projection.weight")?
            .reshape((h, 3 * p * p))?;
        let layers = (0..cfg.num_layers)
            .map(|i| Dinov2Layer::new(&vb.pp("encoder").pp("layer").pp(i), cfg))
            .collect::<Result<_>>()?;
        let layernorm = if cfg.final_layernorm {
            Some(LayerNorm::new(&vb.pp("layernorm"), h, cfg.layer_norm_eps)?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            patch_weight: patch_weight.t()?.contiguous()?,
            patch_bias: emb.get(h, "patch_embeddings.projection.bias")?,
            cls_token: emb.get((1, 1, h), "cls_token")?,
            pos_table: emb.get((1, 1 + grid * grid, h), "position_embeddings_resampled")?,
            layers,
            layernorm,
            grid,
        })
    }

    /// The precision of the inference products of every layer (qkv, dense, fc1, fc2, and the
    /// attention's q·kᵀ and p·v). The patch embedding (1 % of a frame's FLOPs), LayerNorm,
    /// softmax and GELU stay f32.
    pub fn set_precision(&mut self, precision: Precision) {
        for layer in &mut self.layers {
            layer.set_precision(precision);
        }
    }

    /// `frames` [M,3,H,W] (normalised) -> patch features [M, grid², hidden] (CLS dropped).
    ///
    /// On CPU with several rayon threads, the frames are split into one group per thread and
    /// the groups run side by side, each on a private one-thread pool. Why: one batch on two
    /// threads keeps only ~1.15 of 2 cores busy (GEMM splits its blocks but every element-wise
    /// op, LayerNorm and softmax ends in a barrier, and candle's small ops do not split at all),
    /// whereas independent frames need no synchronisation. Per-frame numbers are unchanged: each
    /// frame's computation does not depend on which others share its batch. `LJEPA_NO_FRAME_SPLIT`
    /// (read once per process) runs them as one batch on the whole pool (docs/kernels.md).
    pub fn forward_inference(&self, frames: &Tensor) -> Result<Tensor> {
        let m = frames.dim(0)?;
        let threads = rayon::current_num_threads();
        if !frames.device().is_cpu() || threads < 2 || m < 2 || frame_split_off() {
            return self.forward_inference_batch(frames);
        }
        let groups = threads.min(m);
        let per = m.div_ceil(groups);
        let outs: Vec<Result<Tensor>> = std::thread::scope(|sc| {
            let handles: Vec<_> = (0..m)
                .step_by(per)
                .map(|start| {
                    let len = per.min(m - start);
                    sc.spawn(move || -> Result<Tensor> {
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(1)
                            .build()
                            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                        pool.install(|| {
                            self.forward_inference_batch(&frames.narrow(0, start, len)?)
                        })
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(candle_core::Error::Msg("backbone worker panicked".into()))
                    })
                })
                .collect()
        });
        let outs = outs.into_iter().collect::<Result<Vec<_>>>()?;
        Tensor::cat(&outs, 0)
    }

    fn forward_inference_batch(&self, frames: &Tensor) -> Result<Tensor> {
        let (m, _, _, _) = frames.dims4()?;
        let (g, p, h) = (self.grid, self.cfg.patch_size, self.cfg.hidden_size);
        // The stride-p convolution as a matmul over flattened patches (row-major, token = g*row + col).
        let patches = frames
            .reshape(vec![m, 3, g, p, g, p])?
            .permute(vec![0, 2, 4, 1, 3, 5])?
            .reshape((m * g * g, 3 * p * p))?;
        let x = fixed_shape::matmul(&patches, &self.patch_weight)?
            .broadcast_add(&self.patch_bias)?
            .reshape((m, g * g, h))?;
        let cls = self.cls_token.broadcast_as((m, 1, h))?;
        let mut x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_table)?;
        for layer in &self.layers {
            x = layer.forward_inference(&x)?;
        }
        if let Some(ln) = &self.layernorm {
            x = ln.forward_inference(&x)?;
        }
        x.narrow(D::Minus2, 1, g * g)?.contiguous()
    }
}
