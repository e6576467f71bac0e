//! SlotFormer's ALOE transformer head (`CLEVRERTransformerModel`), as docs/cjepa.md §4 lays it
//! out and docs/models.md §6 describes its numerics: a pre-LN `nn.TransformerEncoder` over
//! `[CLS, F·N slot tokens, Q + C text tokens]` whose CLS output feeds a multiple-choice logit
//! (`mc_answer_mlp`) or the descriptive answer logits (`cls_answer_mlp`).
//!
//! The layout's quirks, kept because SlotFormer's checkpoints were trained with them:
//!
//! * the token width is `input_dim + 2` (18 at CLEVRER size) and `d_model = (input_dim + 2) ·
//!   heads` (144): every attention head is exactly one token width wide (head dim 18), which is
//!   how ALOE sized its transformer;
//! * fixed two-value flags are appended to the tokens before their input projections: `[0, 1]`
//!   to every slot (130 = 128 + 2 inputs of `vision_in_proj`); to every word embedding
//!   (`input_dim − 2` = 14 wide) first its type flag (`[1, 0]` on a multiple-choice question,
//!   `[0, 1]` on its choice and on every descriptive token) and then the text flag `[1, 0]`
//!   (14 + 2 + 2 = 18 inputs of `q_in_proj`). SlotFormer stores the flags as non-trainable
//!   Parameters, so they are in the file (and used from it), but never trained;
//! * CLS and the one absolute position table (`transformer_encoder.pos_embedding`, one row per
//!   position, no separate frame or slot encoding) are zero-initialised learnable tensors;
//! * there is **no final LayerNorm** after the last pre-LN layer (nerv's `norm_last=False`);
//! * text PAD tokens (id 0) are masked as attention keys (torch's `key_padding_mask`); CLS and
//!   slot tokens never are. PAD positions are still queries: their outputs are computed and never
//!   read.
//!
//! Tensor names are the module's own state_dict keys, **without** the `transformer_model.`
//! prefix of SlotFormer's checkpoint file (`ckp['state_dict']`): the exporter strips it, the
//! way back (`export/export_aloe.py --to-torch`) puts it back (docs/formats.md §2.3).
//!
//! Two paths, as every model here: [`Aloe::mc_logits`] is differentiable (on CPU the fused
//! training kernels of `ops::train`: LayerNorm, masked attention with dropout, bias + ReLU +
//! dropout; elsewhere candle's primitive ops), with dropout at exactly torch's four sites per
//! layer; the `*_inference` methods run the inference kernels (row-wise GEMM, masked attention per
//! (sample, head)), whose results do not depend on the batch or the thread count.

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::layers::{linear, linear_act_train, next_keep, DropoutSource, LayerNorm};
use super::ops::fixed_shape;
use super::ops::train::{self, Act};
use super::ops::{
    kernels_run_on, key_padding_bias, layer_norm_inference, packed_attention_masked_inference,
    packed_linear_inference, After, WeightPack,
};
use super::{bail, ensure};

/// The word of id 0, the padding id (SlotFormer's vocabulary file calls it `PAD`).
pub const PAD_WORD: &str = "<pad>";
/// The padding id: masked as an attention key.
pub(crate) const PAD_ID: u32 = 0;

/// The five fixed flags (non-trainable Parameters in SlotFormer) and their values.
pub(crate) const FLAGS: [(&str, [f32; 2]); 5] = [
    ("text_token", [1.0, 0.0]),
    ("vision_token", [0.0, 1.0]),
    ("cls_token", [0.0, 1.0]),
    ("mc_question_token", [1.0, 0.0]),
    ("mc_choice_token", [0.0, 1.0]),
];

// ------------------------------------------------------------------------------------------------
// Configuration

/// The ALOE head's hyperparameters, as the `ljepa.config` metadata of an `aloe_head` file holds
/// them (docs/formats.md §2.3; CLEVRER values in the field comments).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AloeConfig {
    /// Slot width D (128 in SlotFormer's CLEVRER configuration).
    pub slot_dim: usize,
    /// Slots per frame N (7).
    pub num_slots: usize,
    /// Frames F per sample (25).
    pub frames: usize,
    /// SlotFormer's `input_dim` (16): word embeddings are `input_dim − 2` wide, tokens
    /// `input_dim + 2`, and d_model = (input_dim + 2) · heads.
    pub input_dim: usize,
    /// Attention heads (8): d_model / (input_dim + 2), so each head is one token width (18) wide.
    pub heads: usize,
    /// Pre-LN encoder layers (12).
    pub layers: usize,
    /// Hidden width of each layer's feed-forward block (512).
    pub ffn_dim: usize,
    /// Hidden width of the two answer MLPs on the CLS output (128).
    pub cls_mlp_dim: usize,
    /// Question tokens Q (20) and choice tokens C (12) of a multiple-choice text.
    pub question_len: usize,
    /// Choice tokens C (12) of a multiple-choice text; the question's Q tokens come first.
    pub choice_len: usize,
    /// Outputs of `cls_answer_mlp` (22); 0 = the file has no `cls_answer_mlp` (a head trained
    /// for multiple choice only).
    pub answer_vocab: usize,
    /// Dropout probability at torch's four sites per layer (0.1); only the differentiable path
    /// applies it.
    pub dropout: f64,
    /// LayerNorm ε of every pre-LN layer (1e-5).
    pub ln_eps: f64,
    /// Ours, not SlotFormer's: L2-normalise each input slot over D first (F.normalize, eps
    /// 1e-12), so ground-truth slots and a normalising predictor's outputs reach the head in one
    /// space.
    #[serde(default)]
    pub slot_l2norm: bool,
    /// The word of each id; `vocab[0]` is [`PAD_WORD`]; `vocab.len()` = `q_embedding` rows.
    pub vocab: Vec<String>,
}

impl AloeConfig {
    /// (input_dim + 2) · heads: one head per token width (docs/cjepa.md §4.2).
    pub fn d_model(&self) -> usize {
        self.token_width() * self.heads
    }

    /// Width of a token before its input projection, and of one attention head: input_dim + 2.
    pub(crate) fn token_width(&self) -> usize {
        self.input_dim + 2
    }

    /// Width of a word embedding: input_dim − 2 (two flags of two values make a token).
    pub(crate) fn embed_dim(&self) -> usize {
        self.input_dim.saturating_sub(2)
    }

    /// Q + C: the text tokens of a multiple-choice sample (and of a descriptive one).
    pub(crate) fn text_len(&self) -> usize {
        self.question_len + self.choice_len
    }

    /// F · N slot tokens.
    pub(crate) fn vision_len(&self) -> usize {
        self.frames * self.num_slots
    }

    /// 1 + F·N + Q + C: the sequence length, the rows of `pos_embedding`.
    pub fn seq_len(&self) -> usize {
        1 + self.vision_len() + self.text_len()
    }

    /// Checks the sizes (positive; input_dim ≥ 3), dropout in [0,1), ln_eps, and the vocabulary
    /// (`vocab[0]` the PAD word, no empty or repeated word); errors name the field.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("slot_dim", self.slot_dim),
            ("num_slots", self.num_slots),
            ("frames", self.frames),
            ("heads", self.heads),
            ("layers", self.layers),
            ("ffn_dim", self.ffn_dim),
            ("cls_mlp_dim", self.cls_mlp_dim),
            ("question_len", self.question_len),
            ("choice_len", self.choice_len),
        ] {
            ensure!(v > 0, "ALOE configuration: {name} must be positive, got 0");
        }
        ensure!(
            self.input_dim >= 3,
            "ALOE configuration: input_dim {} must be at least 3 (word embeddings are input_dim - 2 wide)",
            self.input_dim
        );
        ensure!(
            (0.0..1.0).contains(&self.dropout),
            "ALOE configuration: dropout {} is not in [0, 1)",
            self.dropout
        );
        ensure!(
            self.ln_eps > 0.0 && self.ln_eps.is_finite(),
            "ALOE configuration: ln_eps {} must be positive",
            self.ln_eps
        );
        ensure!(
            self.vocab.len() >= 2,
            "ALOE configuration: vocab has {} words; it needs the PAD word and at least one more",
            self.vocab.len()
        );
        ensure!(
            self.vocab[0] == PAD_WORD,
            "ALOE configuration: vocab[0] is {:?}, it must be the PAD word {PAD_WORD:?}",
            self.vocab[0]
        );
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, w) in self.vocab.iter().enumerate() {
            ensure!(!w.is_empty(), "ALOE configuration: vocab word {i} is empty");
            if let Some(j) = seen.insert(w.as_str(), i) {
                bail!("ALOE configuration: vocab word {w:?} appears twice (ids {j} and {i})");
            }
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// Layers

/// How a forward runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Exec {
    /// Differentiable, through the fused training kernels with their own backward (CPU, f32 and
    /// f64).
    Fused,
    /// Differentiable, from candle's primitive ops (every other device and dtype; on CPU only
    /// in the test that holds it to the fused path).
    Composed,
    /// The inference kernels: no dropout, no backward (f32 on CPU).
    Inference,
}

/// `nn.Linear` + activation + dropout on a differentiable path ([`linear_act_train`]: fused
/// kernels, or candle's ops when composed).
fn linear_train(
    x: &Tensor,
    lin: &Linear,
    act: Act,
    keep: Option<Vec<u8>>,
    p: f64,
    exec: Exec,
) -> Result<Tensor> {
    linear_act_train(x, lin, act, keep, p, exec == Exec::Fused, false)
}

/// A LayerNorm on a differentiable path: the fused kernel, or candle's `layer_norm_slow`
/// (candle's fused LayerNorm passes no gradient, docs/candle.md §0.1).
fn layer_norm_train(ln: &LayerNorm, x: &Tensor, exec: Exec) -> Result<Tensor> {
    if exec == Exec::Fused {
        return train::layer_norm(x, &ln.weight, &ln.bias, ln.eps);
    }
    candle_nn::ops::layer_norm_slow(x, &ln.weight, &ln.bias, ln.eps as f32)
}

/// One `nn.TransformerEncoderLayer(d, heads, ffn, dropout, activation="relu", batch_first=True,
/// norm_first=True)` (`transformer_encoder.layers.{i}`):
/// x += dropout1(MHA(norm1(x))); x += dropout2(linear2(dropout(relu(linear1(norm2(x)))))).
#[derive(Clone, Debug)]
struct EncoderLayer {
    in_proj: Linear,
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    heads: usize,
    /// in_proj, out_proj, linear1, linear2 packed for the inference GEMM
    packs: [WeightPack; 4],
}

impl EncoderLayer {
    fn new(vb: &VarBuilder, cfg: &AloeConfig) -> Result<Self> {
        let (d, f) = (cfg.d_model(), cfg.ffn_dim);
        let sa = vb.pp("self_attn");
        Ok(Self {
            in_proj: Linear::new(
                sa.get((3 * d, d), "in_proj_weight")?,
                Some(sa.get(3 * d, "in_proj_bias")?),
            ),
            out_proj: linear(&sa.pp("out_proj"), d, d, true)?,
            linear1: linear(&vb.pp("linear1"), d, f, true)?,
            linear2: linear(&vb.pp("linear2"), f, d, true)?,
            norm1: LayerNorm::new(&vb.pp("norm1"), d, cfg.ln_eps)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), d, cfg.ln_eps)?,
            heads: cfg.heads,
            packs: Default::default(),
        })
    }

    /// torch scales q by 1/√head_dim (head_dim = the token width, 18 at CLEVRER size).
    fn scale(&self, d: usize) -> f64 {
        1.0 / ((d / self.heads) as f64).sqrt()
    }

    /// The differentiable layer (`exec` Fused or Composed). `key_keep` [B·L] (0 = a PAD key).
    /// Dropout keep masks are drawn in torch's order: attention probabilities [B,H,L,L],
    /// dropout1 [B,L,D], the FFN's inner dropout [B,L,ffn], dropout2 [B,L,D].
    fn forward(
        &self,
        x: &Tensor,
        key_keep: &[u8],
        p: f64,
        drop: &mut Option<&mut dyn DropoutSource>,
        exec: Exec,
    ) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let h = layer_norm_train(&self.norm1, x, exec)?;
        let qkv = linear_train(&h, &self.in_proj, Act::Identity, None, 0.0, exec)?;
        let keep = next_keep(&[b, self.heads, l, l], p, drop)?;
        let o = if exec == Exec::Fused {
            // softmax, the key mask, the dropout and the head split/merge in one op
            let ds = 1.0 / (1.0 - p);
            let kk = Some(key_keep.to_vec());
            train::attention_masked(&qkv, self.heads, self.scale(d), keep, ds, kk)?
        } else {
            let hd = d / self.heads;
            let split = |i: usize| -> Result<Tensor> {
                qkv.narrow(D::Minus1, i * d, d)?
                    .reshape((b, l, self.heads, hd))?
                    .transpose(1, 2)?
                    .contiguous()
            };
            let q = (split(0)? * self.scale(d))?;
            let (k, v) = (split(1)?, split(2)?);
            // PAD keys: −inf logits (torch's key_padding_mask), probability exactly 0
            let bias = key_padding_bias(key_keep, (b, l), x.dtype(), x.device())?;
            let logits = fixed_shape::matmul(&q, &k.t()?)?.broadcast_add(&bias)?;
            let att = candle_nn::ops::softmax(&logits, D::Minus1)?;
            let att = match keep {
                Some(k) => {
                    let m = Tensor::from_vec(k, att.dims(), att.device())?
                        .to_dtype(att.dtype())?
                        .affine(1.0 / (1.0 - p), 0.0)?;
                    (att * m)?
                }
                None => att,
            };
            fixed_shape::matmul(&att, &v)?
                .transpose(1, 2)?
                .reshape((b, l, d))?
        };
        let keep = next_keep(&[b, l, d], p, drop)?;
        let x = (x + linear_train(&o, &self.out_proj, Act::Identity, keep, p, exec)?)?;
        let h = layer_norm_train(&self.norm2, &x, exec)?;
        let keep = next_keep(&[b, l, self.linear1.weight().dim(0)?], p, drop)?;
        let h = linear_train(&h, &self.linear1, Act::Relu, keep, p, exec)?;
        let keep = next_keep(&[b, l, d], p, drop)?;
        x + linear_train(&h, &self.linear2, Act::Identity, keep, p, exec)?
    }

    /// Inference (no dropout, no backward), every op row-wise or per (sample, head): LayerNorm,
    /// the in-projection, the masked attention kernel, the out-projection with the residual, then
    /// LayerNorm, linear1 with bias + ReLU in the GEMM's epilogue, linear2 with the residual.
    fn forward_inference(&self, x: &Tensor, key_keep: &[u8]) -> Result<Tensor> {
        let x = x.contiguous()?;
        let d = x.dim(D::Minus1)?;
        let (w1, b1, e1) = self.norm1.parts();
        let h = layer_norm_inference(&x, w1, b1, e1)?;
        let qkv = packed_linear_inference(&h, &self.in_proj, Some(&self.packs[0]), After::Nothing)?;
        let o = packed_attention_masked_inference(&qkv, self.heads, self.scale(d), key_keep)?;
        let x = packed_linear_inference(
            &o,
            &self.out_proj,
            Some(&self.packs[1]),
            After::Residual(&x),
        )?;
        let (w2, b2, e2) = self.norm2.parts();
        let h = layer_norm_inference(&x, w2, b2, e2)?;
        let h = packed_linear_inference(&h, &self.linear1, Some(&self.packs[2]), After::Relu)?;
        packed_linear_inference(&h, &self.linear2, Some(&self.packs[3]), After::Residual(&x))
    }
}

/// `nn.Sequential(Linear(d, cls_mlp), ReLU, Linear(cls_mlp, out))` (`{name}.0`, `{name}.2`).
#[derive(Clone, Debug)]
struct AnswerMlp {
    fc1: Linear,
    fc2: Linear,
    packs: [WeightPack; 2],
}

impl AnswerMlp {
    fn new(vb: &VarBuilder, d: usize, hidden: usize, out: usize) -> Result<Self> {
        Ok(Self {
            fc1: linear(&vb.pp("0"), d, hidden, true)?,
            fc2: linear(&vb.pp("2"), hidden, out, true)?,
            packs: Default::default(),
        })
    }

    fn forward(&self, x: &Tensor, exec: Exec) -> Result<Tensor> {
        if exec == Exec::Inference {
            let h = packed_linear_inference(x, &self.fc1, Some(&self.packs[0]), After::Relu)?;
            return packed_linear_inference(&h, &self.fc2, Some(&self.packs[1]), After::Nothing);
        }
        let h = linear_train(x, &self.fc1, Act::Relu, None, 0.0, exec)?;
        linear_train(&h, &self.fc2, Act::Identity, None, 0.0, exec)
    }
}

/// Which text a sequence carries: its type flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum TextKind {
    /// `[1, 0]` on the Q question tokens, `[0, 1]` on the C choice tokens.
    MultipleChoice,
    /// `[0, 1]` (`cls_token`) on every token.
    Descriptive,
}

// ------------------------------------------------------------------------------------------------
// The head

/// What an `aloe_head` file holds.
#[derive(Clone, Debug)]
pub struct Aloe {
    /// The configuration the head was built from.
    pub cfg: AloeConfig,
    /// The five flags [2] in [`FLAGS`] order (used as stored; never trained).
    flags: [Tensor; 5],
    /// `CLS` [1,1,d]
    cls: Tensor,
    /// `transformer_encoder.pos_embedding` [1,L,d]
    pos_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    /// `q_embedding.weight` [V, input_dim − 2]
    q_embedding: Tensor,
    q_in_proj: Linear,
    vision_in_proj: Linear,
    cls_answer_mlp: Option<AnswerMlp>,
    mc_answer_mlp: AnswerMlp,
    /// q_in_proj and vision_in_proj packed for the inference GEMM
    packs: [WeightPack; 2],
    dtype: DType,
}

impl Aloe {
    /// Builds the head from `cfg` (validated first) with SlotFormer's state_dict keys under `vb`
    /// (without the `transformer_model.` prefix).
    pub fn new(vb: &VarBuilder, cfg: &AloeConfig) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.d_model();
        let te = vb.pp("transformer_encoder");
        let flag = |name: &str| vb.get(2, name);
        Ok(Self {
            cfg: cfg.clone(),
            flags: [
                flag(FLAGS[0].0)?,
                flag(FLAGS[1].0)?,
                flag(FLAGS[2].0)?,
                flag(FLAGS[3].0)?,
                flag(FLAGS[4].0)?,
            ],
            cls: vb.get((1, 1, d), "CLS")?,
            pos_embedding: te.get((1, cfg.seq_len(), d), "pos_embedding")?,
            layers: (0..cfg.layers)
                .map(|i| EncoderLayer::new(&te.pp("layers").pp(i), cfg))
                .collect::<Result<_>>()?,
            q_embedding: vb
                .pp("q_embedding")
                .get((cfg.vocab.len(), cfg.embed_dim()), "weight")?,
            q_in_proj: linear(&vb.pp("q_in_proj"), cfg.token_width(), d, true)?,
            vision_in_proj: linear(&vb.pp("vision_in_proj"), cfg.slot_dim + 2, d, true)?,
            cls_answer_mlp: if cfg.answer_vocab > 0 {
                Some(AnswerMlp::new(
                    &vb.pp("cls_answer_mlp"),
                    d,
                    cfg.cls_mlp_dim,
                    cfg.answer_vocab,
                )?)
            } else {
                None
            },
            mc_answer_mlp: AnswerMlp::new(&vb.pp("mc_answer_mlp"), d, cfg.cls_mlp_dim, 1)?,
            packs: Default::default(),
            dtype: vb.dtype(),
        })
    }

    /// Every tensor of a head with this configuration and its shape, in the order of SlotFormer's
    /// state_dict, under the module's own names (no `transformer_model.` prefix).
    pub(crate) fn tensor_shapes(cfg: &AloeConfig) -> Vec<(String, Vec<usize>)> {
        let (d, f, h) = (cfg.d_model(), cfg.ffn_dim, cfg.cls_mlp_dim);
        let mut v: Vec<(String, Vec<usize>)> = FLAGS
            .iter()
            .map(|(n, _)| (n.to_string(), vec![2]))
            .collect();
        v.push(("CLS".into(), vec![1, 1, d]));
        v.push((
            "transformer_encoder.pos_embedding".into(),
            vec![1, cfg.seq_len(), d],
        ));
        for i in 0..cfg.layers {
            let p = format!("transformer_encoder.layers.{i}");
            for (s, shape) in [
                ("self_attn.in_proj_weight", vec![3 * d, d]),
                ("self_attn.in_proj_bias", vec![3 * d]),
                ("self_attn.out_proj.weight", vec![d, d]),
                ("self_attn.out_proj.bias", vec![d]),
                ("linear1.weight", vec![f, d]),
                ("linear1.bias", vec![f]),
                ("linear2.weight", vec![d, f]),
                ("linear2.bias", vec![d]),
                ("norm1.weight", vec![d]),
                ("norm1.bias", vec![d]),
                ("norm2.weight", vec![d]),
                ("norm2.bias", vec![d]),
            ] {
                v.push((format!("{p}.{s}"), shape));
            }
        }
        v.push((
            "q_embedding.weight".into(),
            vec![cfg.vocab.len(), cfg.embed_dim()],
        ));
        v.push(("q_in_proj.weight".into(), vec![d, cfg.token_width()]));
        v.push(("q_in_proj.bias".into(), vec![d]));
        let mut mlp = |name: &str, out: usize| {
            v.push((format!("{name}.0.weight"), vec![h, d]));
            v.push((format!("{name}.0.bias"), vec![h]));
            v.push((format!("{name}.2.weight"), vec![out, h]));
            v.push((format!("{name}.2.bias"), vec![out]));
        };
        if cfg.answer_vocab > 0 {
            mlp("cls_answer_mlp", cfg.answer_vocab);
        }
        mlp("mc_answer_mlp", 1);
        v.push(("vision_in_proj.weight".into(), vec![d, cfg.slot_dim + 2]));
        v.push(("vision_in_proj.bias".into(), vec![d]));
        v
    }

    /// The trained tensors: all of `Self::tensor_shapes` but the five fixed flags.
    pub fn trainable_names(cfg: &AloeConfig) -> Vec<String> {
        Self::tensor_shapes(cfg)
            .into_iter()
            .map(|(n, _)| n)
            .filter(|n| !FLAGS.iter().any(|(f, _)| f == n))
            .collect()
    }

    /// A fresh head's tensors (f32), for training from scratch: PyTorch's default inits drawn
    /// from a ChaCha8 stream seeded with `seed` — `nn.Linear` weights and biases uniform in
    /// ±1/√fan_in; the attention's `in_proj_weight` Xavier-uniform (±√(6/(d + 3d))) with zero
    /// in_proj and out_proj biases (`nn.MultiheadAttention._reset_parameters`); `nn.Embedding`
    /// N(0, 1); LayerNorms 1 and 0; CLS and pos_embedding zero; the flags their fixed values.
    /// Every layer starts as the same draw, as in SlotFormer: `nn.TransformerEncoder` deep-copies
    /// one initialised layer `layers` times.
    pub fn init_tensors(
        cfg: &AloeConfig,
        seed: u64,
        device: &Device,
    ) -> Result<HashMap<String, Tensor>> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = cfg.d_model();
        let mut out = HashMap::new();
        let mut layer0: HashMap<String, Tensor> = HashMap::new();
        for (name, shape) in Self::tensor_shapes(cfg) {
            let n: usize = shape.iter().product();
            if let Some((_, v)) = FLAGS.iter().find(|(f, _)| *f == name) {
                out.insert(name, Tensor::from_vec(v.to_vec(), 2, device)?);
                continue;
            }
            // layers 1.. are copies of layer 0
            if let Some(rest) = name.strip_prefix("transformer_encoder.layers.") {
                let (i, leaf) = rest.split_once('.').expect("layer names have a leaf");
                if i != "0" {
                    let t = layer0[leaf].clone();
                    out.insert(name, t);
                    continue;
                }
            }
            let leaf = name.rsplit('.').next().unwrap_or(&name).to_string();
            let fan_in = *shape.last().unwrap_or(&1);
            let uniform = |rng: &mut ChaCha8Rng, bound: f64| -> Vec<f32> {
                (0..n)
                    .map(|_| ((rng.random::<f64>() * 2.0 - 1.0) * bound) as f32)
                    .collect()
            };
            let values: Vec<f32> = if name == "CLS" || name.ends_with("pos_embedding") {
                vec![0.0; n]
            } else if name.ends_with("in_proj_weight") {
                uniform(&mut rng, (6.0 / (d + 3 * d) as f64).sqrt())
            } else if name.ends_with("in_proj_bias") || name.ends_with("out_proj.bias") {
                vec![0.0; n]
            } else if name.contains(".norm") {
                vec![if leaf == "weight" { 1.0 } else { 0.0 }; n]
            } else if name == "q_embedding.weight" {
                (0..n)
                    .map(|_| {
                        let x: f64 = StandardNormal.sample(&mut rng);
                        x as f32
                    })
                    .collect()
            } else if leaf == "weight" {
                uniform(&mut rng, 1.0 / (fan_in as f64).sqrt())
            } else {
                // a Linear's bias: its fan-in is the weight's second axis
                let w = name.trim_end_matches("bias").to_string() + "weight";
                let fan = Self::tensor_shapes(cfg)
                    .into_iter()
                    .find(|(k, _)| *k == w)
                    .map(|(_, s)| s[1])
                    .unwrap_or(1);
                uniform(&mut rng, 1.0 / (fan as f64).sqrt())
            };
            let t = Tensor::from_vec(values, shape.as_slice(), device)?;
            if let Some(rest) = name.strip_prefix("transformer_encoder.layers.0.") {
                layer0.insert(rest.to_string(), t.clone());
            }
            out.insert(name, t);
        }
        Ok(out)
    }

    /// Multiple-choice logits [B] (differentiable, for training): slots [B,F,N,D], question ids
    /// [B,Q] and choice ids [B,C] (u32; PAD = 0 is masked as a key). `drop` Some = dropout p =
    /// `cfg.dropout` with keep masks from it (torch's four sites per layer); None = eval.
    pub fn mc_logits(
        &self,
        slots: &Tensor,
        question: &Tensor,
        choice: &Tensor,
        drop: Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        self.mc_logits_exec(slots, question, choice, drop, self.differentiable(slots))
    }

    /// [`Self::mc_logits`] without dropout and backward, through the inference kernels (f32 on
    /// CPU; other dtypes take the differentiable path): a sample's logit is bit-identical whatever
    /// the batch it is computed in and whatever the thread count.
    pub fn mc_logits_inference(
        &self,
        slots: &Tensor,
        question: &Tensor,
        choice: &Tensor,
    ) -> Result<Tensor> {
        let exec = self.inference(slots);
        self.on_pool(slots, || {
            self.mc_logits_exec(slots, question, choice, None, exec)
        })
    }

    /// Descriptive-question logits [B, answer_vocab] (differentiable): text ids [B, Q + C] with
    /// the type flag `[0, 1]` on every token; an error when the head has no `cls_answer_mlp`.
    pub fn answer_logits(
        &self,
        slots: &Tensor,
        text: &Tensor,
        drop: Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        self.answer_logits_exec(slots, text, drop, self.differentiable(slots))
    }

    /// [`Self::answer_logits`] for inference (batch- and thread-invariant like
    /// [`Self::mc_logits_inference`]).
    pub fn answer_logits_inference(&self, slots: &Tensor, text: &Tensor) -> Result<Tensor> {
        let exec = self.inference(slots);
        self.on_pool(slots, || self.answer_logits_exec(slots, text, None, exec))
    }

    fn mc_logits_exec(
        &self,
        slots: &Tensor,
        question: &Tensor,
        choice: &Tensor,
        drop: Option<&mut dyn DropoutSource>,
        exec: Exec,
    ) -> Result<Tensor> {
        let text = self.mc_text(question, choice)?;
        let cls = self.encode(slots, &text, TextKind::MultipleChoice, drop, exec)?;
        self.mc_answer_mlp.forward(&cls, exec)?.squeeze(1)
    }

    fn answer_logits_exec(
        &self,
        slots: &Tensor,
        text: &Tensor,
        drop: Option<&mut dyn DropoutSource>,
        exec: Exec,
    ) -> Result<Tensor> {
        let Some(mlp) = &self.cls_answer_mlp else {
            bail!(
                "this ALOE head has no descriptive answer MLP (answer_vocab 0: it was trained for multiple choice only)"
            )
        };
        self.check_ids(text, "text", self.cfg.text_len())?;
        let cls = self.encode(slots, text, TextKind::Descriptive, drop, exec)?;
        mlp.forward(&cls, exec)
    }

    /// The differentiable path for the model's device and dtype: the fused training kernels on
    /// the CPU (f32, f64), candle's ops elsewhere.
    fn differentiable(&self, slots: &Tensor) -> Exec {
        if kernels_run_on(slots.device()) && matches!(self.dtype, DType::F32 | DType::F64) {
            Exec::Fused
        } else {
            Exec::Composed
        }
    }

    /// The inference kernels run on f32 CPU tensors; F64 (the parity dtype) keeps the
    /// differentiable path.
    fn inference(&self, slots: &Tensor) -> Exec {
        if self.dtype == DType::F32 && kernels_run_on(slots.device()) {
            Exec::Inference
        } else {
            self.differentiable(slots)
        }
    }

    /// Runs an inference forward on the rayon pool (see `util::on_pool_hot`: a few samples' ops
    /// are short enough for the wake-ups to matter).
    fn on_pool<R: Send>(&self, slots: &Tensor, f: impl FnOnce() -> R + Send) -> R {
        if slots.device().is_cpu() && slots.dims().first().is_some_and(|&b| b <= 4) {
            crate::util::on_pool_hot(8, f)
        } else {
            crate::util::on_pool(f)
        }
    }

    /// [question | choice] ids [B, Q + C], both checked.
    fn mc_text(&self, question: &Tensor, choice: &Tensor) -> Result<Tensor> {
        let b = self.check_ids(question, "question", self.cfg.question_len)?;
        let b2 = self.check_ids(choice, "choice", self.cfg.choice_len)?;
        ensure!(
            b == b2,
            "question ids are for {b} samples but choice ids for {b2}"
        );
        Tensor::cat(&[question, choice], 1)
    }

    /// Checks ids [B, len] (u32, inside the vocabulary); returns B.
    fn check_ids(&self, ids: &Tensor, what: &str, len: usize) -> Result<usize> {
        let dims = ids.dims();
        ensure!(
            dims.len() == 2 && dims[1] == len,
            "{what} ids have shape {dims:?}, the ALOE head takes [B,{len}]"
        );
        ensure!(
            ids.dtype() == DType::U32,
            "{what} ids have dtype {:?}, expected U32 word ids",
            ids.dtype()
        );
        let v = self.cfg.vocab.len();
        for (bi, row) in ids.to_vec2::<u32>()?.iter().enumerate() {
            if let Some((t, &id)) = row.iter().enumerate().find(|(_, &id)| id as usize >= v) {
                bail!("{what} id {id} at [{bi},{t}] is outside the vocabulary of {v} words");
            }
        }
        Ok(dims[0])
    }

    fn check_slots(&self, slots: &Tensor) -> Result<usize> {
        let c = &self.cfg;
        let dims = slots.dims();
        let want = format!("[B,{},{},{}]", c.frames, c.num_slots, c.slot_dim);
        ensure!(
            dims.len() == 4,
            "slots have shape {dims:?}, the ALOE head takes {want} (frames × slots × slot width)"
        );
        ensure!(
            dims[3] == c.slot_dim,
            "slots have D = {} but the ALOE head takes {want}: slot width {} (slots from another encoder?)",
            dims[3],
            c.slot_dim
        );
        ensure!(
            dims[2] == c.num_slots,
            "slots have N = {} slots per frame but the ALOE head takes {want}",
            dims[2]
        );
        ensure!(
            dims[1] == c.frames,
            "slots have {} frames but the ALOE head takes {want}: {} frames (resample the trajectory)",
            dims[1],
            c.frames
        );
        ensure!(dims[0] > 0, "slots have shape {dims:?}: an empty batch");
        Ok(dims[0])
    }

    /// The transformer over [CLS, slot tokens, text tokens]; returns the CLS output [B, d].
    fn encode(
        &self,
        slots: &Tensor,
        text: &Tensor,
        kind: TextKind,
        mut drop: Option<&mut dyn DropoutSource>,
        exec: Exec,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        let b = self.check_slots(slots)?;
        ensure!(
            text.dim(0)? == b,
            "slots are for {b} samples but the text ids for {}",
            text.dim(0)?
        );
        let (d, tl, vl) = (c.d_model(), c.text_len(), c.vision_len());
        let lin = |x: &Tensor, l: &Linear, pack: &WeightPack| {
            if exec == Exec::Inference {
                packed_linear_inference(x, l, Some(pack), After::Nothing)
            } else {
                linear_train(x, l, Act::Identity, None, 0.0, exec)
            }
        };
        // slot tokens, frame-major (t·N + n), each with the vision flag appended
        let mut s = slots.to_dtype(self.dtype)?;
        if c.slot_l2norm {
            let n = s.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-12)?;
            s = s.broadcast_div(&n)?;
        }
        let s = s.reshape((b, vl, c.slot_dim))?;
        let vflag = self.flags[1].reshape((1, 1, 2))?.broadcast_as((b, vl, 2))?;
        let vision = lin(
            &Tensor::cat(&[&s, &vflag], 2)?,
            &self.vision_in_proj,
            &self.packs[1],
        )?;
        // text tokens: word embedding | type flag | text flag
        let emb = self
            .q_embedding
            .index_select(&text.flatten_all()?, 0)?
            .reshape((b, tl, c.embed_dim()))?;
        let type_flags = match kind {
            TextKind::MultipleChoice => Tensor::cat(
                &[
                    self.flags[3]
                        .reshape((1, 2))?
                        .broadcast_as((c.question_len, 2))?,
                    self.flags[4]
                        .reshape((1, 2))?
                        .broadcast_as((c.choice_len, 2))?,
                ],
                0,
            )?,
            TextKind::Descriptive => self.flags[2].reshape((1, 2))?.broadcast_as((tl, 2))?,
        };
        let text_flag = self.flags[0].reshape((1, 2))?.broadcast_as((tl, 2))?;
        let flags = Tensor::cat(&[&type_flags, &text_flag], 1)?
            .unsqueeze(0)?
            .broadcast_as((b, tl, 4))?;
        let words = lin(
            &Tensor::cat(&[&emb, &flags], 2)?,
            &self.q_in_proj,
            &self.packs[0],
        )?;
        let cls = self.cls.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &vision, &words], 1)?.broadcast_add(&self.pos_embedding)?;
        // key-padding mask: CLS and slot tokens always kept, text PAD ids ignored
        let mut key_keep = Vec::with_capacity(b * c.seq_len());
        for row in text.to_vec2::<u32>()? {
            key_keep.extend(std::iter::repeat_n(1u8, 1 + vl));
            key_keep.extend(row.iter().map(|&id| (id != PAD_ID) as u8));
        }
        let mut h = x;
        if exec == Exec::Inference {
            for layer in &self.layers {
                h = layer.forward_inference(&h, &key_keep)?;
            }
        } else {
            let p = c.dropout;
            for layer in &self.layers {
                h = layer.forward(&h, &key_keep, p, &mut drop, exec)?;
            }
        }
        // no final LayerNorm (nerv's norm_last=False): the CLS row as the last layer left it
        h.narrow(1, 0, 1)?.squeeze(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn clevrer() -> AloeConfig {
        let mut vocab = vec![PAD_WORD.to_string()];
        vocab.extend((1..82).map(|i| format!("w{i}")));
        AloeConfig {
            slot_dim: 128,
            num_slots: 7,
            frames: 25,
            input_dim: 16,
            heads: 8,
            layers: 12,
            ffn_dim: 512,
            cls_mlp_dim: 128,
            question_len: 20,
            choice_len: 12,
            answer_vocab: 22,
            dropout: 0.1,
            ln_eps: 1e-5,
            slot_l2norm: false,
            vocab,
        }
    }

    #[test]
    fn aloe_clevrer_sizes_are_the_ones_of_docs_cjepa_section_4() {
        let c = clevrer();
        assert_eq!(c.d_model(), 144);
        assert_eq!(c.token_width(), 18);
        assert_eq!(c.embed_dim(), 14);
        assert_eq!(c.seq_len(), 208);
        let shapes = Aloe::tensor_shapes(&c);
        let total: usize = shapes
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        assert_eq!(total, 2_879_437, "docs/cjepa.md §4.5 total");
        let trainable = Aloe::trainable_names(&c);
        assert_eq!(trainable.len(), shapes.len() - 5);
        assert!(!trainable.iter().any(|n| n.ends_with("_token")));
        // a multiple-choice-only head has no cls_answer_mlp
        let mc_only = AloeConfig {
            answer_vocab: 0,
            ..c
        };
        assert!(!Aloe::tensor_shapes(&mc_only)
            .iter()
            .any(|(n, _)| n.starts_with("cls_answer_mlp")));
    }

    #[test]
    fn aloe_validate_names_the_field() {
        let base = clevrer();
        let bad = |f: &dyn Fn(&mut AloeConfig), want: &str| {
            let mut c = base.clone();
            f(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        };
        bad(&|c| c.frames = 0, "frames");
        bad(&|c| c.heads = 0, "heads");
        bad(&|c| c.input_dim = 2, "input_dim");
        bad(&|c| c.dropout = 1.0, "dropout");
        bad(&|c| c.ln_eps = 0.0, "ln_eps");
        bad(&|c| c.vocab[0] = "PAD".into(), "vocab[0]");
        bad(&|c| c.vocab[5] = "w3".into(), "appears twice");
        bad(&|c| c.vocab[2] = String::new(), "vocab word 2 is empty");
        bad(&|c| c.vocab.truncate(1), "needs the PAD word");
        base.validate().unwrap();
    }

    #[test]
    fn aloe_init_follows_pytorch_defaults_and_clones_layers() {
        let mut c = clevrer();
        c.layers = 3;
        let t = Aloe::init_tensors(&c, 7, &Device::Cpu).unwrap();
        assert_eq!(t.len(), Aloe::tensor_shapes(&c).len());
        let v = |n: &str| t[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let maxabs = |n: &str| v(n).iter().fold(0f32, |a, x| a.max(x.abs()));
        assert_eq!(v("text_token"), [1.0, 0.0]);
        assert_eq!(v("mc_choice_token"), [0.0, 1.0]);
        assert_eq!(maxabs("CLS"), 0.0);
        assert_eq!(maxabs("transformer_encoder.pos_embedding"), 0.0);
        let xavier = (6.0f32 / (4.0 * 144.0)).sqrt();
        let w = "transformer_encoder.layers.0.self_attn.in_proj_weight";
        assert!(maxabs(w) <= xavier && maxabs(w) > 0.9 * xavier);
        assert_eq!(
            maxabs("transformer_encoder.layers.0.self_attn.in_proj_bias"),
            0.0
        );
        assert_eq!(
            maxabs("transformer_encoder.layers.0.self_attn.out_proj.bias"),
            0.0
        );
        let b = "transformer_encoder.layers.0.linear2.bias";
        assert!(maxabs(b) <= 1.0 / 512f32.sqrt() && maxabs(b) > 0.0);
        assert_eq!(
            v("transformer_encoder.layers.1.norm1.weight"),
            vec![1.0; 144]
        );
        // nn.TransformerEncoder deep-copies one layer: every layer starts equal
        assert_eq!(
            v("transformer_encoder.layers.2.linear1.weight"),
            v("transformer_encoder.layers.0.linear1.weight")
        );
        let e = v("q_embedding.weight");
        let var = e.iter().map(|x| x * x).sum::<f32>() / e.len() as f32;
        assert!((var - 1.0).abs() < 0.15, "embedding variance {var}");
        // seeded: the same seed gives the same tensors, another seed others
        let again = Aloe::init_tensors(&c, 7, &Device::Cpu).unwrap();
        let other = Aloe::init_tensors(&c, 8, &Device::Cpu).unwrap();
        let name = "mc_answer_mlp.0.weight";
        let flat =
            |m: &HashMap<String, Tensor>| m[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&t), flat(&again));
        assert_ne!(flat(&t), flat(&other));
        // a head built from them runs
        let vb = VarBuilder::from_tensors(t, DType::F32, &Device::Cpu);
        Aloe::new(&vb, &c).unwrap();
    }

    /// A tiny head with every tensor random (CLS and the position table too), as Vars.
    fn random_head(cfg: &AloeConfig, dtype: DType) -> (Aloe, HashMap<String, candle_core::Var>) {
        let dev = Device::Cpu;
        let mut t = Aloe::init_tensors(cfg, 3, &dev).unwrap();
        for (i, k) in ["CLS", "transformer_encoder.pos_embedding"]
            .into_iter()
            .enumerate()
        {
            let dims = t[k].dims().to_vec();
            t.insert(
                k.into(),
                crate::util::seeded_normal(40 + i as u64, &dims, &dev).unwrap(),
            );
        }
        let vars: HashMap<String, candle_core::Var> = Aloe::trainable_names(cfg)
            .into_iter()
            .map(|k| {
                let v = candle_core::Var::from_tensor(&t[&k].to_dtype(dtype).unwrap()).unwrap();
                (k, v)
            })
            .collect();
        for (k, v) in &vars {
            t.insert(k.clone(), v.as_tensor().clone());
        }
        let vb = VarBuilder::from_tensors(t, dtype, &dev);
        (Aloe::new(&vb, cfg).unwrap(), vars)
    }

    /// Records the masks it hands out, so that another forward can be given the same ones.
    struct Recording {
        inner: crate::models::layers::SeededDropout,
        masks: Vec<Tensor>,
    }

    impl DropoutSource for Recording {
        fn keep_mask(&mut self, shape: &[usize], p: f64, device: &Device) -> Result<Tensor> {
            let t = self.inner.keep_mask(shape, p, device)?;
            self.masks.push(t.clone());
            Ok(t)
        }

        fn keep_mask_values(&mut self, shape: &[usize], p: f64) -> Result<Vec<u8>> {
            let v = self.inner.keep_mask_values(shape, p)?;
            self.masks
                .push(Tensor::from_vec(v.clone(), shape, &Device::Cpu)?);
            Ok(v)
        }
    }

    /// The composition of candle ops (the path of every non-CPU device) against the fused
    /// training kernels, in F64 with dropout and PAD keys: forward values and every gradient.
    #[test]
    fn aloe_composed_path_equals_the_fused_one() {
        let mut vocab = vec![PAD_WORD.to_string()];
        vocab.extend((1..9).map(|i| format!("w{i}")));
        let cfg = AloeConfig {
            slot_dim: 5,
            num_slots: 3,
            frames: 2,
            input_dim: 5,
            heads: 2,
            layers: 2,
            ffn_dim: 11,
            cls_mlp_dim: 6,
            question_len: 4,
            choice_len: 3,
            answer_vocab: 4,
            dropout: 0.2,
            ln_eps: 1e-5,
            slot_l2norm: true,
            vocab,
        };
        let dev = Device::Cpu;
        let (h, vars) = random_head(&cfg, DType::F64);
        let slots = crate::util::seeded_normal(1, &[3, 2, 3, 5], &dev)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let ids = |rows: Vec<Vec<u32>>| Tensor::new(rows, &dev).unwrap();
        let q = ids(vec![vec![1, 2, 3, 4], vec![5, 6, 0, 0], vec![7, 0, 0, 0]]);
        let c = ids(vec![vec![8, 1, 2], vec![3, 0, 0], vec![4, 5, 0]]);
        let t = ids(vec![
            vec![1, 2, 3, 4, 5, 6, 7],
            vec![8, 1, 0, 0, 0, 0, 0],
            vec![2, 3, 4, 0, 0, 0, 0],
        ]);
        let run =
            |exec: Exec, drop_mc: &mut dyn DropoutSource, drop_ans: &mut dyn DropoutSource| {
                let mc = h
                    .mc_logits_exec(&slots, &q, &c, Some(drop_mc), exec)
                    .unwrap();
                let ans = h
                    .answer_logits_exec(&slots, &t, Some(drop_ans), exec)
                    .unwrap();
                let r = crate::util::seeded_normal(9, ans.dims(), &dev)
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap();
                let loss = ((mc.sum_all().unwrap() * 0.7).unwrap()
                    + (&ans * &r).unwrap().sum_all().unwrap())
                .unwrap();
                (mc, ans, loss.backward().unwrap())
            };
        let seeded = |s| Recording {
            inner: crate::models::layers::SeededDropout::new(s),
            masks: vec![],
        };
        let (mut rec_mc, mut rec_ans) = (seeded(5), seeded(6));
        let (mc_f, ans_f, g_f) = run(Exec::Fused, &mut rec_mc, &mut rec_ans);
        assert_eq!(
            rec_mc.masks.len(),
            4 * cfg.layers,
            "four dropout sites per layer"
        );
        let fixed = |r: Recording| crate::models::layers::FixedDropout {
            masks: r.masks.into_iter().collect(),
        };
        let (mut fix_mc, mut fix_ans) = (fixed(rec_mc), fixed(rec_ans));
        let (mc_c, ans_c, g_c) = run(Exec::Composed, &mut fix_mc, &mut fix_ans);
        assert!(fix_mc.masks.is_empty() && fix_ans.masks.is_empty());
        let diff = |a: &Tensor, b: &Tensor| -> f64 {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!(
            diff(&mc_f, &mc_c) < 1e-11,
            "mc logits {}",
            diff(&mc_f, &mc_c)
        );
        assert!(
            diff(&ans_f, &ans_c) < 1e-11,
            "answer logits {}",
            diff(&ans_f, &ans_c)
        );
        // dropout did something: eval logits differ
        let eval = h.mc_logits(&slots, &q, &c, None).unwrap();
        assert!(diff(&eval, &mc_f) > 1e-3);
        for (k, v) in &vars {
            let (a, b) = (g_f.get(v.as_tensor()), g_c.get(v.as_tensor()));
            let (a, b) = (
                a.unwrap_or_else(|| panic!("fused: no gradient for {k}")),
                b.unwrap_or_else(|| panic!("composed: no gradient for {k}")),
            );
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            let scale = scale.to_scalar::<f64>().unwrap().max(1e-12);
            assert!(
                diff(a, b) / scale < 1e-9,
                "{k}: {} (scale {scale})",
                diff(a, b)
            );
        }
    }
}
