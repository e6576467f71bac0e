//! The VideoSAUR slot encoder as C-JEPA's public code runs it (docs/videosaur.md; as
//! implemented here: docs/models.md §2).
//!
//! DINOv2 → feature MLP → RandomInit slots → per frame: slot attention (GRU update) corrects the
//! slots, a one-block transformer carries them to the next frame. The optional SlotMixer decoder
//! gives per-patch masks. Parameter paths mirror the checkpoint's state_dict keys.
//!
//! The encoder is frozen: its modules have only the fused inference path, `forward_inference`
//! (candle's fused LayerNorm and softmax pass no gradient). Over ~600 lines because it holds
//! VideoSAUR's own transformer blocks (used by no other model) beside the slot attention, the
//! decoder and the whole encoder.

use candle_core::{Device, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::dinov2::{Dinov2, Dinov2Config};
use super::layers::{linear, LayerNorm};
use super::ops::fixed_shape;
use super::{bail, ensure};

/// The SlotMixer decoder's sizes (`decoder` in the config; LIBERO-JEPA values in docs/formats.md
/// §2.1).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DecoderConfig {
    /// Allocator transformer blocks (3).
    pub num_blocks: usize,
    /// Allocator attention heads (4).
    pub num_heads: usize,
    /// Hidden width of the allocator blocks' MLP (512).
    pub mlp_dim: usize,
    /// Hidden widths of the ReLU renderer MLP after the slot mix ([1024, 1024, 1024]).
    pub renderer_dims: Vec<usize>,
    /// Channels of the reconstruction per patch (580 = 384 DINOv2 features + 196 next-frame
    /// key-similarity logits, the latter used only in training).
    pub output_dim: usize,
}

/// The encoder's hyperparameters, as the `ljepa.config` metadata of a `videosaur_encoder` file
/// holds them (docs/formats.md §2.1).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct VideoSaurConfig {
    /// Input side in pixels (196); frames are resized to this square before the backbone.
    pub image_size: usize,
    /// The DINOv2 backbone's sizes and checkpoint conventions.
    pub backbone: Dinov2Config,
    /// Hidden width of the feature MLP from backbone features to slot-attention inputs (768).
    pub feature_mlp_hidden: usize,
    /// Slot width D (128).
    pub slot_dim: usize,
    /// Slots per frame N (7); not stored in the weights, so `--num-slots` may change it.
    pub num_slots: usize,
    /// Slot attention's key/value/query projection width (128).
    pub kvq_dim: usize,
    /// Slot-attention iterations per frame, and on the first frame of a scan.
    pub n_iters: usize,
    /// Iterations on the first frame of a scan (3), where the slots start from the random init.
    pub n_iters_first: usize,
    /// ε added to the attention weights before they are normalised over the patches (1e-8).
    pub slot_attention_eps: f64,
    /// eps of every VideoSAUR LayerNorm (the backbone has its own).
    pub ln_eps: f64,
    /// Blocks of the transition transformer that carries slots to the next frame (1).
    pub predictor_blocks: usize,
    /// Attention heads of the transition transformer (4).
    pub predictor_heads: usize,
    /// Hidden width of the transition transformer's MLP (512).
    pub predictor_mlp_dim: usize,
    /// The SlotMixer decoder's sizes; None when the file has no decoder (no masks then).
    pub decoder: Option<DecoderConfig>,
    /// Per-channel RGB mean subtracted from frames in [0,1] (ImageNet: [0.485, 0.456, 0.406]).
    pub image_mean: [f32; 3],
    /// Per-channel RGB std dividing frames after the mean (ImageNet: [0.229, 0.224, 0.225]).
    pub image_std: [f32; 3],
}

impl VideoSaurConfig {
    /// Patches per side: `image_size / patch_size` (196 / 14 = 14).
    pub fn grid(&self) -> usize {
        self.image_size / self.backbone.patch_size
    }

    pub(crate) fn n_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Checks that the sizes fit together (the backbone, the slots, the decoder): a file's
    /// configuration is checked before any tensor is read.
    pub fn validate(&self) -> Result<()> {
        let b = &self.backbone;
        ensure!(
            b.patch_size > 0 && self.image_size.is_multiple_of(b.patch_size),
            "image_size {} is not a multiple of patch_size {}",
            self.image_size,
            b.patch_size
        );
        ensure!(
            b.num_heads > 0 && b.hidden_size.is_multiple_of(b.num_heads),
            "backbone width {} is not divisible by {} heads",
            b.hidden_size,
            b.num_heads
        );
        ensure!(
            self.predictor_heads > 0 && self.slot_dim.is_multiple_of(self.predictor_heads),
            "slot_dim {} is not divisible by {} predictor heads",
            self.slot_dim,
            self.predictor_heads
        );
        ensure!(
            self.num_slots > 0 && self.n_iters > 0 && self.n_iters_first > 0,
            "num_slots, n_iters and n_iters_first must be positive"
        );
        if let Some(d) = &self.decoder {
            ensure!(
                d.num_heads > 0 && self.slot_dim.is_multiple_of(d.num_heads),
                "slot_dim {} is not divisible by {} decoder heads",
                self.slot_dim,
                d.num_heads
            );
        }
        Ok(())
    }
}

/// `RandomInit`: slots₀ = mean + ε ⊙ exp(log_std), one Gaussian shared by all slots.
struct RandomInit {
    mean: Tensor,
    std: Tensor,
}

impl RandomInit {
    fn new(vb: &VarBuilder, d: usize) -> Result<Self> {
        Ok(Self {
            mean: vb.get((1, 1, d), "mean")?,
            std: vb.get((1, 1, d), "log_std")?.exp()?,
        })
    }

    fn forward(&self, noise: &Tensor) -> Result<Tensor> {
        noise.broadcast_mul(&self.std)?.broadcast_add(&self.mean)
    }
}

/// `encoder.module.output_transform`: LN → Linear → ReLU → Linear (indices 0, 1, 3).
struct FeatureMlp {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl FeatureMlp {
    fn new(vb: &VarBuilder, c: &VideoSaurConfig) -> Result<Self> {
        let l = vb.pp("layers");
        let inp = c.backbone.hidden_size;
        Ok(Self {
            norm: LayerNorm::new(&l.pp(0), inp, c.ln_eps)?,
            fc1: linear(&l.pp(1), inp, c.feature_mlp_hidden, true)?,
            fc2: linear(&l.pp(3), c.feature_mlp_hidden, c.slot_dim, true)?,
        })
    }

    fn forward_inference(&self, x: &Tensor) -> Result<Tensor> {
        let h = fixed_shape::linear(&self.norm.forward_inference(x)?, &self.fc1)?.relu()?;
        fixed_shape::linear(&h, &self.fc2)
    }
}

// ------------------------------------------------------------------------------------------------
// Transformer blocks (VideoSAUR's own: the predictor and the decoder's allocator)

/// Multi-head attention over a packed `qkv` projection (VideoSAUR `self_attn`).
///
/// Quirk kept from the source (docs/videosaur.md §0.3): the code computes `q / head_dim**-0.5`, so the
/// logits are **multiplied** by √head_dim instead of divided.
#[derive(Clone, Debug)]
struct PackedQkvAttention {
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
    pub fn forward_inference(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let (b, nq, d) = x.dims3()?;
        let (q, k, v) = match memory {
            None => {
                let qkv = fixed_shape::linear(x, &self.qkv)?;
                (
                    qkv.narrow(D::Minus1, 0, d)?,
                    qkv.narrow(D::Minus1, d, d)?,
                    qkv.narrow(D::Minus1, 2 * d, d)?,
                )
            }
            Some(m) => (
                fixed_shape::linear(x, &self.q)?,
                fixed_shape::linear(m, &self.k)?,
                fixed_shape::linear(m, &self.v)?,
            ),
        };
        let hd = d / self.heads;
        let q = (self.split_heads(&q)? * (hd as f64).sqrt())?;
        let (k, v) = (self.split_heads(&k)?, self.split_heads(&v)?);
        let att = candle_nn::ops::softmax_last_dim(&fixed_shape::matmul(&q, &k.t()?)?)?;
        let o = fixed_shape::matmul(&att, &v)?
            .transpose(1, 2)?
            .reshape((b, nq, d))?;
        fixed_shape::linear(&o, &self.out_proj)
    }
}

/// VideoSAUR `TransformerEncoderLayer`: pre-norm, ReLU FFN, no LayerScale, dropout 0.
#[derive(Clone, Debug)]
struct VideoSaurBlock {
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

    /// `memory` is used as it is: the block does not normalise it (docs/videosaur.md §3.6).
    pub fn forward_inference(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let x = (x + self
            .self_attn
            .forward_inference(&self.norm1.forward_inference(x)?, memory)?)?;
        let h = fixed_shape::linear(&self.norm2.forward_inference(&x)?, &self.linear1)?.relu()?;
        let h = fixed_shape::linear(&h, &self.linear2)?;
        x + h
    }
}

/// VideoSAUR `TransformerEncoder`: a stack of blocks, no final norm.
#[derive(Clone, Debug)]
struct VideoSaurTransformer {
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

    pub fn forward_inference(&self, x: &Tensor, memory: Option<&Tensor>) -> Result<Tensor> {
        let mut x = x.clone();
        for b in &self.blocks {
            x = b.forward_inference(&x, memory)?;
        }
        Ok(x)
    }
}

// ------------------------------------------------------------------------------------------------
// Slot attention

/// `nn.GRUCell` with PyTorch's gate order (r, z, n) in the rows of the packed weights.
struct GruCell {
    ih: Linear,
    hh: Linear,
    hidden: usize,
}

impl GruCell {
    fn new(vb: &VarBuilder, input: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            ih: Linear::new(
                vb.get((3 * hidden, input), "weight_ih")?,
                Some(vb.get(3 * hidden, "bias_ih")?),
            ),
            hh: Linear::new(
                vb.get((3 * hidden, hidden), "weight_hh")?,
                Some(vb.get(3 * hidden, "bias_hh")?),
            ),
            hidden,
        })
    }

    fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let d = self.hidden;
        let gi = fixed_shape::linear(x, &self.ih)?;
        let gh = fixed_shape::linear(h, &self.hh)?;
        let part = |t: &Tensor, i: usize| t.narrow(D::Minus1, i * d, d);
        let r = candle_nn::ops::sigmoid(&(part(&gi, 0)? + part(&gh, 0)?)?)?;
        let z = candle_nn::ops::sigmoid(&(part(&gi, 1)? + part(&gh, 1)?)?)?;
        let n = (part(&gi, 2)? + (r * part(&gh, 2)?)?)?.tanh()?;
        // h' = (1 - z) ⊙ n + z ⊙ h  =  n + z ⊙ (h - n)
        &n + (z * (h - &n)?)?
    }
}

/// `processor.module.corrector`: single-head slot attention with a GRU update and no MLP.
struct SlotAttention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    gru: GruCell,
    norm_features: LayerNorm,
    norm_slots: LayerNorm,
    eps: f64,
    scale: f64,
}

impl SlotAttention {
    fn new(vb: &VarBuilder, c: &VideoSaurConfig) -> Result<Self> {
        let (d, k) = (c.slot_dim, c.kvq_dim);
        Ok(Self {
            to_q: linear(&vb.pp("to_q"), d, k, false)?,
            to_k: linear(&vb.pp("to_k"), d, k, false)?,
            to_v: linear(&vb.pp("to_v"), d, k, false)?,
            gru: GruCell::new(&vb.pp("gru"), k, d)?,
            norm_features: LayerNorm::new(&vb.pp("norm_features"), d, c.ln_eps)?,
            norm_slots: LayerNorm::new(&vb.pp("norm_slots"), d, c.ln_eps)?,
            eps: c.slot_attention_eps,
            scale: 1.0 / (k as f64).sqrt(),
        })
    }

    /// One frame: slots [B,N,D], features [B,P,D] -> (corrected slots, masks [B,N,P] of the last iteration).
    fn forward_inference(
        &self,
        slots: &Tensor,
        features: &Tensor,
        n_iters: usize,
    ) -> Result<(Tensor, Tensor)> {
        let (b, n, d) = slots.dims3()?;
        let f = self.norm_features.forward_inference(features)?;
        let k = (fixed_shape::linear(&f, &self.to_k)? * self.scale)?;
        let v = fixed_shape::linear(&f, &self.to_v)?;
        let mut slots = slots.clone();
        let mut masks_t = None;
        for _ in 0..n_iters {
            let s_hat = self.norm_slots.forward_inference(&slots)?;
            let q = fixed_shape::linear(&s_hat, &self.to_q)?;
            // logits laid out [B,P,N] so that the softmax over *slots* runs on the last axis
            let a_t = candle_nn::ops::softmax_last_dim(&fixed_shape::matmul(&k, &q.t()?)?)?;
            let a_eps = (&a_t + self.eps)?;
            let weights = a_eps.broadcast_div(&a_eps.sum_keepdim(1)?)?; // weighted mean over inputs
            let updates = fixed_shape::matmul(&weights.t()?, &v)?;
            // the GRU's hidden state is the *normed* slots Ŝ, not the previous slots (docs/videosaur.md §0.4)
            slots = self
                .gru
                .forward(&updates.reshape((b * n, ()))?, &s_hat.reshape((b * n, d))?)?
                .reshape((b, n, d))?;
            masks_t = Some(a_t);
        }
        let masks = masks_t.expect("n_iters > 0").t()?.contiguous()?;
        Ok((slots, masks))
    }
}

/// `decoder.module`: SlotMixer. Only its masks are used by the toolkit.
struct SlotMixerDecoder {
    pos_emb: Tensor,
    allocator: VideoSaurTransformer,
    to_q: Linear,
    to_k: Linear,
    norm_q: LayerNorm,
    norm_k: LayerNorm,
    norm_memory: LayerNorm,
    renderer: Vec<Linear>,
    output_transform: Linear,
    scale: f64,
}

impl SlotMixerDecoder {
    fn new(vb: &VarBuilder, c: &VideoSaurConfig, dc: &DecoderConfig) -> Result<Self> {
        let d = c.slot_dim;
        let mut renderer = vec![];
        let mut prev = d;
        for (i, &h) in dc.renderer_dims.iter().enumerate() {
            renderer.push(linear(
                &vb.pp("renderer").pp("layers").pp(2 * i),
                prev,
                h,
                true,
            )?);
            prev = h;
        }
        Ok(Self {
            pos_emb: vb.get((1, c.n_patches(), d), "pos_emb")?,
            allocator: VideoSaurTransformer::new(
                &vb.pp("allocator"),
                dc.num_blocks,
                d,
                dc.num_heads,
                dc.mlp_dim,
                c.ln_eps,
            )?,
            to_q: linear(&vb.pp("to_q"), d, d, false)?,
            to_k: linear(&vb.pp("to_k"), d, d, false)?,
            norm_q: LayerNorm::new(&vb.pp("norm_q"), d, c.ln_eps)?,
            norm_k: LayerNorm::new(&vb.pp("norm_k"), d, c.ln_eps)?,
            norm_memory: LayerNorm::new(&vb.pp("norm_memory"), d, c.ln_eps)?,
            renderer,
            output_transform: linear(&vb.pp("output_transform"), prev, dc.output_dim, true)?,
            scale: 1.0 / (d as f64).sqrt(),
        })
    }

    /// slots [M,N,D] -> (alpha [M,P,N], pos [M,P,D]).
    fn alpha(&self, slots: &Tensor) -> Result<(Tensor, Tensor)> {
        let (m, _, d) = slots.dims3()?;
        let pos = self
            .pos_emb
            .broadcast_as((m, self.pos_emb.dim(1)?, d))?
            .contiguous()?;
        let mem = self.norm_memory.forward_inference(slots)?;
        // cross-attention only: positions attend to the normed slots
        let x = self.allocator.forward_inference(&pos, Some(&mem))?;
        let q =
            (fixed_shape::linear(&self.norm_q.forward_inference(&x)?, &self.to_q)? * self.scale)?;
        let k = fixed_shape::linear(&self.norm_k.forward_inference(slots)?, &self.to_k)?; // raw slots through norm_k, not mem
        Ok((
            candle_nn::ops::softmax_last_dim(&fixed_shape::matmul(&q, &k.t()?)?)?,
            pos,
        ))
    }

    /// slots [M,N,D] -> masks [M,N,P]; per patch they sum to 1 over the slots.
    fn masks(&self, slots: &Tensor) -> Result<Tensor> {
        self.alpha(slots)?.0.t()?.contiguous()
    }

    /// slots [M,N,D] -> reconstruction [M,P,output_dim] (DINOv2 features, then similarity logits).
    fn reconstruct(&self, slots: &Tensor) -> Result<Tensor> {
        let (alpha, pos) = self.alpha(slots)?;
        let mut x = (fixed_shape::matmul(&alpha, slots)? + pos)?; // mixes the *raw* slots
        for l in &self.renderer {
            x = fixed_shape::linear(&x, l)?.relu()?; // ReLU after every renderer layer, the last one included
        }
        fixed_shape::linear(&x, &self.output_transform)
    }
}

/// What one encode produces (shapes for B clips of T frames).
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// [B,T,P,C], only when asked for (it is large).
    pub backbone_features: Option<Tensor>,
    /// [B,T,P,D]
    pub features: Tensor,
    /// [B,T,N,D]: the corrected slots, what the predictor consumes.
    pub slots: Tensor,
    /// [B,T,N,D]: the transition predictor's output (seeds the next frame).
    pub predicted_slots: Tensor,
    /// [B,T,N,P]: slot-attention masks of the last iteration.
    pub masks: Tensor,
    /// [B,T,N,P]: SlotMixer masks, when the decoder ran.
    pub decoder_masks: Option<Tensor>,
}

/// One frame of the scan ([`VideoSaur::scan_step`]), shapes for B frames.
#[derive(Debug, Clone)]
pub struct ScanStep {
    /// [B,N,D]: the corrected slots of this frame.
    pub slots: Tensor,
    /// [B,N,D]: the transition predictor's output, the next frame's initialisation.
    pub predicted_slots: Tensor,
    /// [B,N,P]: slot-attention masks of the last iteration.
    pub masks: Tensor,
}

/// A finished piece of [`VideoSaur::encode_observed`]'s work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeStage {
    /// This many more frames went through the backbone.
    Backbone(usize),
    /// This many more time steps of one clip's slot-attention scan (the clips are scanned one
    /// after the other).
    SlotAttention(usize),
    /// The decoder's masks, for every frame at once.
    Decoder,
}

/// What `VideoSaur::encode` computes besides the slots.
#[derive(Debug, Clone, Copy)]
pub struct EncodeOptions {
    /// Also run the SlotMixer decoder for per-patch masks [B,T,N,P] (needs a file with a decoder).
    pub decoder: bool,
    /// Also return the backbone features [B,T,P,C] (large: 384 floats per patch).
    pub keep_backbone_features: bool,
    /// How many frames go through the backbone at once (bounds memory).
    pub frame_batch: usize,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        Self {
            decoder: false,
            keep_backbone_features: false,
            frame_batch: 16,
        }
    }
}

/// The frozen VideoSAUR encoder: DINOv2, feature MLP, slot attention with its GRU, the transition
/// transformer and the optional decoder, inference only.
pub struct VideoSaur {
    /// The configuration the encoder was built from.
    pub cfg: VideoSaurConfig,
    backbone: Dinov2,
    feature_mlp: FeatureMlp,
    initializer: RandomInit,
    corrector: SlotAttention,
    predictor: VideoSaurTransformer,
    decoder: Option<SlotMixerDecoder>,
    device: Device,
    precision: super::ops::Precision,
}

impl VideoSaur {
    /// Loads the encoder from the checkpoint's state_dict layout (`encoder.module.*`,
    /// `processor.module.*`, `initializer.*`, `decoder.module.*`) under `vb`.
    pub fn new(vb: &VarBuilder, cfg: &VideoSaurConfig) -> Result<Self> {
        let enc = vb.pp("encoder").pp("module");
        let proc = vb.pp("processor").pp("module");
        Ok(Self {
            cfg: cfg.clone(),
            backbone: Dinov2::new(&enc.pp("backbone"), &cfg.backbone, cfg.image_size)?,
            feature_mlp: FeatureMlp::new(&enc.pp("output_transform"), cfg)?,
            initializer: RandomInit::new(&vb.pp("initializer"), cfg.slot_dim)?,
            corrector: SlotAttention::new(&proc.pp("corrector"), cfg)?,
            predictor: VideoSaurTransformer::new(
                &proc.pp("predictor"),
                cfg.predictor_blocks,
                cfg.slot_dim,
                cfg.predictor_heads,
                cfg.predictor_mlp_dim,
                cfg.ln_eps,
            )?,
            decoder: match &cfg.decoder {
                Some(dc) => Some(SlotMixerDecoder::new(
                    &vb.pp("decoder").pp("module"),
                    cfg,
                    dc,
                )?),
                None => None,
            },
            device: vb.device().clone(),
            precision: Default::default(),
        })
    }

    /// The device the encoder's tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The precision of the backbone's matrix products (`--dtype`; 97 % of an encode's FLOPs).
    /// The feature MLP, slot attention (its normalisation and the GRU), the transition
    /// transformer and the decoder stay f32.
    pub fn set_precision(&mut self, precision: super::ops::Precision) {
        self.backbone.set_precision(precision);
        self.precision = precision;
    }

    /// The backbone's matrix-product precision (`set_precision`).
    pub fn precision(&self) -> super::ops::Precision {
        self.precision
    }

    /// Whether the file had a SlotMixer decoder, so `EncodeOptions::decoder` can give masks.
    pub fn has_decoder(&self) -> bool {
        self.decoder.is_some()
    }

    /// [M,3,H,W] -> [M,P,C]
    pub fn backbone_features(&self, frames: &Tensor) -> Result<Tensor> {
        self.backbone.forward_inference(frames)
    }

    /// [..,P,C] -> [..,P,D]
    pub fn features(&self, backbone_features: &Tensor) -> Result<Tensor> {
        self.feature_mlp.forward_inference(backbone_features)
    }

    /// ε [B,N,D] -> slots₀ [B,N,D]
    pub fn initial_slots(&self, noise: &Tensor) -> Result<Tensor> {
        self.initializer.forward(noise)
    }

    /// The scan over time (docs/videosaur.md §3.8). `slots0` [B,N,D], `features` [B,T,P,D] ->
    /// (slots, predicted slots, masks). The first frame of every scan gets `n_iters_first`.
    pub fn scan(&self, slots0: &Tensor, features: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        self.scan_observed(slots0, features, &mut |_| {})
    }

    /// [`scan`](Self::scan), calling `on_step(EncodeStage::SlotAttention(1))` after each frame
    /// (a progress bar; it sees counts only).
    fn scan_observed(
        &self,
        slots0: &Tensor,
        features: &Tensor,
        on_step: &mut dyn FnMut(EncodeStage),
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let t = features.dim(1)?;
        let (mut states, mut preds, mut masks) = (vec![], vec![], vec![]);
        let mut s = slots0.clone();
        for i in 0..t {
            let step = self.scan_step(&s, &features.get_on_dim(1, i)?.contiguous()?, i == 0)?;
            states.push(step.slots);
            masks.push(step.masks);
            preds.push(step.predicted_slots.clone());
            s = step.predicted_slots;
            on_step(EncodeStage::SlotAttention(1));
        }
        Ok((
            Tensor::stack(&states, 1)?,
            Tensor::stack(&preds, 1)?,
            Tensor::stack(&masks, 1)?,
        ))
    }

    /// One frame of [`scan`](Self::scan): slot attention from `init` [B,N,D] over the frame's
    /// `features` [B,P,D] (`n_iters_first` iterations on a scan's first frame, else `n_iters`),
    /// then the transition predictor, whose output initialises the next frame. A control loop
    /// that calls this frame by frame computes exactly what `scan` computes over the clip.
    pub fn scan_step(&self, init: &Tensor, features: &Tensor, first: bool) -> Result<ScanStep> {
        let iters = if first {
            self.cfg.n_iters_first
        } else {
            self.cfg.n_iters
        };
        let (slots, masks) = self.corrector.forward_inference(init, features, iters)?;
        let predicted_slots = self.predictor.forward_inference(&slots, None)?;
        Ok(ScanStep {
            slots,
            predicted_slots,
            masks,
        })
    }

    /// SlotMixer masks for slots [M,N,D] -> [M,N,P].
    pub fn decoder_masks(&self, slots: &Tensor) -> Result<Tensor> {
        match &self.decoder {
            Some(d) => Ok(d.masks(slots)?),
            None => bail!("this encoder was exported without its decoder (rerun the export without --no-decoder)"),
        }
    }

    /// SlotMixer reconstruction for slots [M,N,D] -> [M,P,output_dim].
    pub fn decoder_reconstruction(&self, slots: &Tensor) -> Result<Tensor> {
        match &self.decoder {
            Some(d) => Ok(d.reconstruct(slots)?),
            None => bail!("this encoder was exported without its decoder"),
        }
    }

    /// Checks that `frames` is [B,T,3,S,S] and `noise` [B,N,D] for this encoder.
    pub(crate) fn check_inputs(&self, frames: &Tensor, noise: &Tensor) -> Result<()> {
        let c = &self.cfg;
        let fd = frames.dims();
        ensure!(
            fd.len() == 5 && fd[2] == 3 && fd[3] == c.image_size && fd[4] == c.image_size,
            "frames have shape {fd:?}, expected [B,T,3,{s},{s}]",
            s = c.image_size
        );
        ensure!(fd[1] > 0, "a clip needs at least one frame");
        let nd = noise.dims();
        ensure!(
            nd.len() == 3 && nd[0] == fd[0] && nd[2] == c.slot_dim,
            "noise has shape {nd:?}, expected [{}, N, {}]",
            fd[0],
            c.slot_dim
        );
        Ok(())
    }

    /// Encodes B clips at once: frames [B,T,3,S,S] (normalised), noise ε [B,N,D].
    pub fn encode(
        &self,
        frames: &Tensor,
        noise: &Tensor,
        opts: EncodeOptions,
    ) -> Result<EncoderOutput> {
        self.encode_observed(frames, noise, opts, &mut |_| {})
    }

    /// [`encode`](Self::encode), reporting each finished piece of work to `on_progress` (a
    /// progress bar): B·T frames through the backbone, B·T time steps of slot attention (each
    /// clip's scan alone, so a clip's slots do not depend on the others), then the decoder. The observer sees counts only, so the numbers are those of `encode`.
    pub fn encode_observed(
        &self,
        frames: &Tensor,
        noise: &Tensor,
        opts: EncodeOptions,
        on_progress: &mut dyn FnMut(EncodeStage),
    ) -> Result<EncoderOutput> {
        self.check_inputs(frames, noise)?;
        let (b, t) = (frames.dim(0)?, frames.dim(1)?);
        let flat = frames.flatten_to(1)?;
        let m = b * t;
        let step = opts.frame_batch.max(1);
        let (mut bbs, mut feats) = (vec![], vec![]);
        for start in (0..m).step_by(step) {
            let len = step.min(m - start);
            let bb = self.backbone_features(&flat.narrow(0, start, len)?.contiguous()?)?;
            feats.push(self.features(&bb)?);
            if opts.keep_backbone_features {
                bbs.push(bb);
            }
            on_progress(EncodeStage::Backbone(len));
        }
        let p = self.cfg.n_patches();
        let features = Tensor::cat(&feats, 0)?.reshape((b, t, p, self.cfg.slot_dim))?;
        let backbone_features = if opts.keep_backbone_features {
            Some(Tensor::cat(&bbs, 0)?.reshape((b, t, p, self.cfg.backbone.hidden_size))?)
        } else {
            None
        };
        let slots0 = self.initial_slots(noise)?;
        // each clip's scan alone: slot attention's reductions over a batch of clips need not
        // give a clip the bits it gets alone (measured: ~4e-6 in a batch of two), and a clip's
        // slots must not depend on the clips it was passed with
        let (mut slots, mut predicted_slots, mut masks) = (vec![], vec![], vec![]);
        for i in 0..b {
            let (s, p, m) = self.scan_observed(
                &slots0.narrow(0, i, 1)?,
                &features.narrow(0, i, 1)?,
                on_progress,
            )?;
            slots.push(s);
            predicted_slots.push(p);
            masks.push(m);
        }
        let (slots, predicted_slots, masks) = (
            Tensor::cat(&slots, 0)?,
            Tensor::cat(&predicted_slots, 0)?,
            Tensor::cat(&masks, 0)?,
        );
        let decoder_masks = if opts.decoder {
            // each clip alone as well: the SlotMixer decoder's rows are not invariant to how
            // many frames share a call (measured ~3e-8 between a clip alone and in a batch)
            let n = slots.dim(2)?;
            let per_clip = (0..b)
                .map(|i| self.decoder_masks(&slots.get(i)?))
                .collect::<Result<Vec<_>>>()?;
            let d = Tensor::stack(&per_clip, 0)?.reshape((b, t, n, p))?;
            on_progress(EncodeStage::Decoder);
            Some(d)
        } else {
            None
        };
        Ok(EncoderOutput {
            backbone_features,
            features,
            slots,
            predicted_slots,
            masks,
            decoder_masks,
        })
    }
}
