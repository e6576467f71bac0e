//! The C-JEPA masked slot predictor with its action and proprio encoders, as the public code runs
//! it (docs/cjepa.md §1), plus the LIBERO-JEPA options of docs/protocol.md §1.2.
//!
//! Tokens per frame are `[obj_0 .. obj_{N-1}, proprio?, action?]` (C-JEPA order). The predictor
//! works on the flattened grid of T·S tokens (index t·S + s) with a time-only positional table,
//! queries built as `mask_token + PE[t] + id_projector(x[0, s])`, and a transformer whose attention
//! has no pre-norm. Parameter paths mirror the PyTorch module names.
//!
//! Every module has two paths: `forward`, differentiable (on CPU the fused training ops of
//! `ops::train` with their own backward; elsewhere candle's primitive ops: `layer_norm_slow`,
//! `softmax(x, D::Minus1)`, erf GELU), which the fine-tuning code runs; and `forward_inference`,
//! the fused f32 inference kernels without a backward. Randomness (dropout keep masks, random mask
//! selection) comes from the caller's seeded streams.
//!
//! Over ~600 lines because the configuration, the dropout sources, the layers, the predictor and
//! the whole model (with its file loading) are one model's parts that change together; the
//! kernels they run are in `ops` and `ljepa_kernels`.

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use super::layers::gelu;
/// The dropout sources live in `layers` (the ALOE head uses them too); re-exported here, where
/// the fine-tuning code has always found them.
pub use super::layers::{draw_keep_mask, DropoutSource, FixedDropout, SeededDropout};
use super::layers::{dropout, linear, linear_act_train, next_keep, LayerNorm};
use super::ops::fixed_shape;
use super::ops::train::{self, Act};
use super::ops::{
    packed_linear_inference, residual_attention_inference, residual_mlp_inference, After,
    Precision, WeightPack,
};
use super::{bail, ensure};

// ------------------------------------------------------------------------------------------------
// Configuration

/// How the predictor's action token is made from the stacked actions (`action_encoder` in the
/// config).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ActionEncoderKind {
    /// No action token (the video-only MaskedSlotPredictor: CLEVRER, Phyre).
    None,
    /// C-JEPA's Conv1d(k=1), i.e. one Linear per time step.
    Linear,
    /// LIBERO-JEPA: Linear → LayerNorm → GELU → Linear.
    Mlp,
}

/// How the masked object slots of a training forward are chosen.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum MaskingMode {
    /// C-JEPA: numpy RandomState(42) on every call, so always the same slots.
    Fixed,
    /// LIBERO-JEPA: a fresh set per batch from the trainer's seeded stream.
    Random,
}

/// Masking of the training forward (docs/cjepa.md §1.4): how many object slots are hidden at t =
/// 1..T_h-1 and how they are drawn.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MaskingConfig {
    /// Masked object slots per training forward.
    pub k: usize,
    /// Fixed (C-JEPA's seed-42 draw, the same slots every batch) or fresh per batch.
    pub mode: MaskingMode,
    /// The fixed-mode indices as the exporter computed them with numpy; checked against
    /// [`fixed_mask_indices`].
    #[serde(default)]
    pub fixed_indices: Option<Vec<usize>>,
}

/// The predictor's hyperparameters, as the `ljepa.config` metadata of a `cjepa_predictor` file
/// holds them (docs/formats.md).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CjepaConfig {
    /// Object slots N per frame.
    pub num_slots: usize,
    /// Slot (and model) width D.
    pub slot_dim: usize,
    /// Tokens per frame S = N + proprio + action.
    pub tokens_per_frame: usize,
    /// Token groups in order: "objects", then "proprio" and "action" when present.
    pub token_order: Vec<String>,
    /// History frames T_h and predicted frames T_p of the time table (T = T_h + T_p rows).
    pub history: usize,
    /// Predicted frames T_p per forward (public PushT config: 1; CLEVRER: 10).
    pub num_preds: usize,
    /// Transformer blocks (public config: 6).
    pub depth: usize,
    /// Attention heads; they split D, so D = 128 with 16 heads gives 8-dim heads (docs/cjepa.md
    /// §1.2).
    pub heads: usize,
    /// Hidden width of each block's MLP (public config: 2048).
    pub mlp_dim: usize,
    /// Dropout probability on the attention probabilities and the MLP's hidden and output
    /// activations (public: 0.1); only the training forward applies it.
    pub dropout: f64,
    /// LayerNorm ε of the blocks, the final norm and the MLP action encoder (1e-5).
    pub ln_eps: f64,
    /// Which action encoder, if any, makes the action token.
    pub action_encoder: ActionEncoderKind,
    /// Raw action width and the number stacked per step (frameskip): input = dim × block.
    pub action_dim: usize,
    /// Actions stacked per row (the frameskip, public PushT: 5); see `action_dim`.
    pub action_block: usize,
    /// Hidden width H of the `mlp` action encoder; 0 for the other kinds.
    #[serde(default)]
    pub action_mlp_hidden: usize,
    /// Whether a proprio token, encoded by a Conv1d(k=1), follows the object slots.
    pub proprio: bool,
    /// Raw proprio width P, the proprio encoder's input (PushT: 4).
    pub proprio_dim: usize,
    /// Future action conditioning: future action tokens carry encoded actions instead of queries.
    pub fac: bool,
    /// L2-normalise object slots before the predictor.
    pub slot_l2norm: bool,
    /// The training forward's masking; a fine-tuning checkpoint stores the run's.
    pub masking: MaskingConfig,
    /// Where the weights came from: `lightning`, `state_dict` or `pickled_module`, with
    /// `+separate_encoders` when the encoders came from their own files.
    #[serde(default)]
    pub source_form: Option<String>,
    /// SHA-256 of the source checkpoint the file was converted from.
    #[serde(default)]
    pub source_sha256: Option<String>,
}

impl CjepaConfig {
    /// Whether frames carry an action token (any encoder kind but `none`).
    pub fn has_action(&self) -> bool {
        self.action_encoder != ActionEncoderKind::None
    }

    /// Width of one (stacked, normalised) action row.
    pub fn action_width(&self) -> usize {
        self.action_dim * self.action_block
    }

    /// Rows T = T_h + T_p of the time table: the frames of a training grid.
    pub fn total_frames(&self) -> usize {
        self.history + self.num_preds
    }

    /// Token index of the proprio token, if any.
    pub(crate) fn proprio_index(&self) -> Option<usize> {
        self.proprio.then_some(self.num_slots)
    }

    pub(crate) fn expected_token_order(&self) -> Vec<String> {
        let mut v = vec!["objects".to_string()];
        if self.proprio {
            v.push("proprio".into());
        }
        if self.has_action() {
            v.push("action".into());
        }
        v
    }

    /// Checks the fields against each other (positive sizes, heads divide D, dropout in [0,1), S
    /// and the token order match the token groups, FAC only with an action token, k ≤ N).
    pub fn validate(&self) -> Result<()> {
        let d = self.slot_dim;
        ensure!(
            self.num_slots > 0 && d > 0,
            "num_slots and slot_dim must be positive"
        );
        ensure!(
            self.heads > 0 && d.is_multiple_of(self.heads),
            "slot_dim {d} is not divisible by {} heads",
            self.heads
        );
        ensure!(
            self.history > 0 && self.num_preds > 0,
            "history and num_preds must be positive"
        );
        ensure!(
            self.depth > 0 && self.mlp_dim > 0,
            "depth and mlp_dim must be positive"
        );
        ensure!(
            (0.0..1.0).contains(&self.dropout),
            "dropout {} is not in [0, 1)",
            self.dropout
        );
        let s = self.num_slots + self.proprio as usize + self.has_action() as usize;
        ensure!(
            self.tokens_per_frame == s,
            "tokens_per_frame {} does not match {} object slots{}{}",
            self.tokens_per_frame,
            self.num_slots,
            if self.proprio { " + proprio" } else { "" },
            if self.has_action() { " + action" } else { "" }
        );
        ensure!(
            self.token_order == self.expected_token_order(),
            "token_order {:?} is not the C-JEPA order {:?}",
            self.token_order,
            self.expected_token_order()
        );
        if self.has_action() {
            ensure!(
                self.action_dim > 0 && self.action_block > 0,
                "action_dim and action_block must be positive with an action encoder"
            );
            if self.action_encoder == ActionEncoderKind::Mlp {
                ensure!(
                    self.action_mlp_hidden > 0,
                    "action_mlp_hidden must be positive"
                );
            }
        }
        ensure!(!self.fac || self.has_action(), "fac needs an action token");
        ensure!(
            !self.proprio || self.proprio_dim > 0,
            "proprio_dim must be positive"
        );
        let m = &self.masking;
        ensure!(
            m.k <= self.num_slots,
            "masking.k {} exceeds the {} object slots",
            m.k,
            self.num_slots
        );
        if m.mode == MaskingMode::Fixed {
            if let (Some(stored), Some(ours)) =
                (&m.fixed_indices, fixed_mask_indices(self.num_slots, m.k))
            {
                ensure!(
                    *stored == ours,
                    "masking.fixed_indices {stored:?} differ from numpy RandomState(42) {ours:?}"
                );
            }
            ensure!(
                self.fixed_mask().is_some(),
                "no fixed mask for {} slots: the file carries no masking.fixed_indices",
                self.num_slots
            );
        }
        Ok(())
    }

    /// The masked object slots of fixed mode.
    pub(crate) fn fixed_mask(&self) -> Option<Vec<usize>> {
        self.masking
            .fixed_indices
            .clone()
            .or_else(|| fixed_mask_indices(self.num_slots, self.masking.k))
    }
}

/// `numpy.random.RandomState(42).permutation(n)` for n = 1..=12. C-JEPA draws its masked slots as
/// `choice(n, k, replace=False)` from a fresh RandomState(42), which is this permutation's first k
/// entries (docs/cjepa.md §1.4), so the lists are hard-coded rather than reimplementing MT19937.
const NUMPY_SEED42_PERMUTATIONS: [&[usize]; 12] = [
    &[0],
    &[1, 0],
    &[0, 1, 2],
    &[1, 3, 0, 2],
    &[1, 4, 2, 0, 3],
    &[0, 1, 5, 2, 4, 3],
    &[0, 1, 5, 2, 4, 3, 6],
    &[1, 5, 0, 7, 2, 4, 3, 6],
    &[7, 1, 5, 0, 8, 2, 4, 3, 6],
    &[8, 1, 5, 0, 7, 2, 9, 4, 3, 6],
    &[5, 0, 9, 10, 2, 1, 8, 4, 7, 3, 6],
    &[10, 9, 0, 8, 5, 2, 1, 11, 4, 7, 3, 6],
];

/// C-JEPA's fixed masked set for `n` object slots and `k` masked, or None outside the table.
pub fn fixed_mask_indices(n: usize, k: usize) -> Option<Vec<usize>> {
    if k == 0 {
        return Some(vec![]);
    }
    if n == 0 || n > NUMPY_SEED42_PERMUTATIONS.len() || k > n {
        return None;
    }
    Some(NUMPY_SEED42_PERMUTATIONS[n - 1][..k].to_vec())
}

/// Picks the masked object slots of one training batch.
pub fn sample_mask(cfg: &CjepaConfig, rng: &mut ChaCha8Rng) -> Vec<usize> {
    match cfg.masking.mode {
        MaskingMode::Fixed => cfg.fixed_mask().unwrap_or_default(),
        MaskingMode::Random => {
            // partial Fisher-Yates: k distinct object slots, uniformly
            let mut idx: Vec<usize> = (0..cfg.num_slots).collect();
            for i in 0..cfg.masking.k {
                let j = rng.random_range(i..idx.len());
                idx.swap(i, j);
            }
            idx.truncate(cfg.masking.k);
            idx
        }
    }
}

/// An `nn.Linear` for the differentiable forward: [`linear_act_train`] with the fused kernels
/// wherever they run (CPU, f32/f64), and the exact GELU or no activation; its matmul at
/// `precision` (bf16: mixed-precision fine-tuning, on the Linears the inference path rounds).
pub(crate) fn linear_train(
    x: &Tensor,
    lin: &Linear,
    gelu_act: bool,
    keep: Option<Vec<u8>>,
    p: f64,
    precision: Precision,
) -> Result<Tensor> {
    let act = if gelu_act { Act::Gelu } else { Act::Identity };
    let bf16 = precision == Precision::Bf16 && x.dtype() == DType::F32;
    linear_act_train(x, lin, act, keep, p, train::supported(x), bf16)
}

// ------------------------------------------------------------------------------------------------
// Layers

/// `torch.nn.MultiheadAttention(D, heads, batch_first=True)` as self-attention, no mask.
/// The packed `in_proj_weight` holds Q, K, V as row blocks; heads are contiguous D/heads-wide
/// chunks of the feature axis (16 heads × 8 dims at D = 128: `dim_head` of the public config is
/// never used).
#[derive(Clone, Debug)]
pub(crate) struct SelfAttention {
    in_proj: Linear,
    out_proj: Linear,
    heads: usize,
    /// in_proj's and out_proj's weights packed for the inference GEMM
    packs: [WeightPack; 2],
}

impl SelfAttention {
    pub fn new(vb: &VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        let w = vb.get((3 * dim, dim), "in_proj_weight")?;
        let b = vb.get(3 * dim, "in_proj_bias")?;
        Ok(Self {
            in_proj: Linear::new(w, Some(b)),
            out_proj: linear(&vb.pp("out_proj"), dim, dim, true)?,
            heads,
            packs: Default::default(),
        })
    }

    pub fn forward(
        &self,
        x: &Tensor,
        p: f64,
        drop: &mut Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let hd = d / self.heads;
        if train::supported(x) {
            // fused: softmax, dropout and the head split/merge in one op with its own backward
            // in_proj in f32 at every precision, as in set_precision
            let qkv = linear_train(x, &self.in_proj, false, None, 0.0, Precision::F32)?;
            let keep = next_keep(&[b, self.heads, n, n], p, drop)?;
            let scale = 1.0 / (hd as f64).sqrt();
            let o = train::attention(&qkv, self.heads, scale, keep, 1.0 / (1.0 - p))?;
            let precision = self.packs[1].precision();
            return linear_train(&o, &self.out_proj, false, None, 0.0, precision);
        }
        // candle's ops (the GPU's path), with the products at the fused path's precisions:
        // in_proj f32, out_proj at its pack's (bf16 under mixed precision)
        let qkv = linear_train(x, &self.in_proj, false, None, 0.0, Precision::F32)?;
        let split = |i: usize| -> Result<Tensor> {
            qkv.narrow(D::Minus1, i * d, d)?
                .reshape((b, n, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        // torch scales q by 1/sqrt(head_dim) before the product
        let q = (split(0)? * (1.0 / (hd as f64).sqrt()))?;
        let (k, v) = (split(1)?, split(2)?);
        let att = candle_nn::ops::softmax(&fixed_shape::matmul(&q, &k.t()?)?, D::Minus1)?;
        let att = dropout(&att, p, drop)?;
        let o = fixed_shape::matmul(&att, &v)?
            .transpose(1, 2)?
            .reshape((b, n, d))?;
        let precision = self.packs[1].precision();
        linear_train(&o, &self.out_proj, false, None, 0.0, precision)
    }

    /// `x + self.forward(x)` without dropout and without a backward, through the fused attention
    /// kernel (`ops::residual_attention_inference`: no head-split copies, no [B,H,L,L] logits
    /// tensor), with the output projection's bias and the residual added in one pass.
    /// New packs at `precision` for the inference products.
    ///
    /// The in-projection stays f32 at every precision: q and k set the softmax logits, which
    /// bf16 inputs moved the most (full-size parity predictors: mean prediction cosine to f32
    /// 0.9987 with it in bf16, 0.9994 with it in f32), for 8 % of a block's products.
    pub fn set_precision(&mut self, precision: Precision) {
        self.packs = [WeightPack::new(Precision::F32), WeightPack::new(precision)];
    }

    pub(crate) fn forward_inference_residual(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let scale = 1.0 / ((d / self.heads) as f64).sqrt();
        let packs = [&self.packs[0], &self.packs[1]];
        residual_attention_inference(x, &self.in_proj, &self.out_proj, self.heads, scale, packs)
    }
}

/// One block: `x += MHA(x)` with **no LayerNorm before the attention**, then the pre-norm FFN
/// `x += Dropout(fc2(Dropout(GELU(fc1(LN(x))))))` (`layers.{i}.1.{0,1,4}`).
#[derive(Clone, Debug)]
pub struct Block {
    attn: SelfAttention,
    ln: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    /// fc1's and fc2's weights packed for the inference GEMM
    packs: [WeightPack; 2],
}

impl Block {
    /// Loads one block from the PyTorch layout: `0` the attention, `1.0` the LayerNorm, `1.1`/`1.4`
    /// the MLP's Linears.
    pub fn new(vb: &VarBuilder, cfg: &CjepaConfig) -> Result<Self> {
        let (d, m) = (cfg.slot_dim, cfg.mlp_dim);
        Ok(Self {
            attn: SelfAttention::new(&vb.pp("0"), d, cfg.heads)?,
            ln: LayerNorm::new(&vb.pp("1").pp("0"), d, cfg.ln_eps)?,
            fc1: linear(&vb.pp("1").pp("1"), d, m, true)?,
            fc2: linear(&vb.pp("1").pp("4"), m, d, true)?,
            packs: Default::default(),
        })
    }

    /// Differentiable forward of [B,L,D] tokens: x + attn(x), then x + MLP(LN(x)) (no pre-norm
    /// before the attention), with dropout `p` from `drop`.
    pub fn forward(
        &self,
        x: &Tensor,
        p: f64,
        drop: &mut Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        let x = (x + self.attn.forward(x, p, drop)?)?;
        if train::supported(&x) {
            let (b, n, _) = x.dims3()?;
            let h = self.ln.forward(&x)?;
            let keep = next_keep(&[b, n, self.fc1.weight().dim(0)?], p, drop)?;
            let h = linear_train(&h, &self.fc1, true, keep, p, self.packs[0].precision())?;
            let keep = next_keep(&[b, n, self.fc2.weight().dim(0)?], p, drop)?;
            return x + linear_train(&h, &self.fc2, false, keep, p, self.packs[1].precision())?;
        }
        // candle's ops, the products at the packs' precisions as on the fused path
        let (p1, p2) = (self.packs[0].precision(), self.packs[1].precision());
        let h = linear_train(&self.ln.forward(&x)?, &self.fc1, true, None, 0.0, p1)?;
        let h = dropout(&h, p, drop)?;
        let h = dropout(&linear_train(&h, &self.fc2, false, None, 0.0, p2)?, p, drop)?;
        x + h
    }

    /// New packs at `precision` for the inference products.
    pub fn set_precision(&mut self, precision: Precision) {
        self.attn.set_precision(precision);
        self.packs = std::array::from_fn(|_| WeightPack::new(precision));
    }

    /// Inference only (no dropout, no backward): fused LayerNorm, fused attention, and fc1's
    /// bias folded into the GELU kernel. `forward` stays the differentiable reference.
    pub fn forward_inference(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.attn.forward_inference_residual(&x.contiguous()?)?;
        let packs = [&self.packs[0], &self.packs[1]];
        residual_mlp_inference(&x, self.ln.parts(), &self.fc1, &self.fc2, packs)
    }
}

// ------------------------------------------------------------------------------------------------
// Predictor

/// `MaskedSlotPredictor` / `MaskedSlot_AP_Predictor` (the AP variant adds no parameters).
#[derive(Clone, Debug)]
pub struct Predictor {
    /// The configuration the predictor was built from.
    pub cfg: CjepaConfig,
    /// [1,1,D]
    pub mask_token: Tensor,
    /// [1,T,1,D]: time only, broadcast over the tokens of a frame.
    pub time_pos_embed: Tensor,
    /// Linear D→D giving each token's identity anchor from its frame-0 value.
    pub id_projector: Linear,
    /// The `depth` transformer blocks.
    pub blocks: Vec<Block>,
    /// Final LayerNorm after the blocks (`transformer.norm`).
    pub norm: LayerNorm,
    /// Linear D→D output projection.
    pub to_out: Linear,
    /// id_projector's and to_out's weights packed for the inference GEMM
    packs: [WeightPack; 2],
}

impl Predictor {
    /// Loads the predictor's tensors (`mask_token`, `time_pos_embed`, `id_projector`,
    /// `transformer.layers.*`, `transformer.norm`, `to_out`) under `vb`.
    pub fn new(vb: &VarBuilder, cfg: &CjepaConfig) -> Result<Self> {
        let d = cfg.slot_dim;
        let tv = vb.pp("transformer");
        Ok(Self {
            cfg: cfg.clone(),
            mask_token: vb.get((1, 1, d), "mask_token")?,
            time_pos_embed: vb.get((1, cfg.total_frames(), 1, d), "time_pos_embed")?,
            id_projector: linear(&vb.pp("id_projector"), d, d, true)?,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(&tv.pp("layers").pp(i), cfg))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(&tv.pp("norm"), d, cfg.ln_eps)?,
            to_out: linear(&vb.pp("to_out"), d, d, true)?,
            packs: Default::default(),
        })
    }

    /// The precision of the inference path's matrix products (every Linear of every block,
    /// id_projector, to_out); new packs, so the weights are rounded once more on first use.
    pub fn set_precision(&mut self, precision: Precision) {
        for blk in &mut self.blocks {
            blk.set_precision(precision);
        }
        self.packs = std::array::from_fn(|_| WeightPack::new(precision));
    }

    /// The precision of the inference path's matrix products (set by `set_precision`).
    pub fn precision(&self) -> Precision {
        self.packs[0].precision()
    }

    /// The shared core of both forwards. `x` [B,T',S,D] are the visible history tokens,
    /// `pe_start` the first time-table row they use, `masked` the object slots hidden at
    /// t = 1..T'-1, `future_action` [B,T_p,D] the FAC action tokens. Returns [B,T'+T_p,S,D].
    fn grid(
        &self,
        x: &Tensor,
        pe_start: usize,
        masked: &[usize],
        future_action: Option<&Tensor>,
        drop: Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        self.grid_impl(x, pe_start, masked, future_action, drop, false)
    }

    /// `grid`, with `fast` = the inference-only blocks (no dropout, no gradient).
    fn grid_impl(
        &self,
        x: &Tensor,
        pe_start: usize,
        masked: &[usize],
        future_action: Option<&Tensor>,
        mut drop: Option<&mut dyn DropoutSource>,
        fast: bool,
    ) -> Result<Tensor> {
        let (b, th, s, d) = x.dims4()?;
        let tp = self.cfg.num_preds;
        let t = th + tp;
        let pe = self.time_pos_embed.narrow(1, pe_start, t)?; // [1,T',1,D]
                                                              // Identity anchor: every token's query carries id_projector of its value in frame 0 of
                                                              // the window (the oldest frame), proprio and action tokens included.
        let first = x.narrow(1, 0, 1)?;
        // the inference path's Linears go through the row-wise inference GEMM: candle's batched
        // matmul gave a window other last bits in a chunk of one trajectory than of nine
        let anchor = if fast {
            packed_linear_inference(
                &first.contiguous()?,
                &self.id_projector,
                bf16_only(&self.packs[0]),
                After::Nothing,
            )?
        } else {
            let precision = self.packs[0].precision();
            linear_train(&first, &self.id_projector, false, None, 0.0, precision)?
        }; // [B,1,S,D]
        let query = self
            .mask_token
            .reshape((1, 1, 1, d))?
            .broadcast_add(&pe)?
            .broadcast_add(&anchor)?; // [B,T',S,D]
                                      // What would be visible at each position: the history, then (FAC) the future actions.
        let future = match future_action {
            Some(fa) => {
                let zeros = Tensor::zeros((b, tp, s - 1, d), x.dtype(), x.device())?;
                Tensor::cat(&[&zeros, &fa.unsqueeze(2)?], 2)?
            }
            None => Tensor::zeros((b, tp, s, d), x.dtype(), x.device())?,
        };
        let visible = Tensor::cat(&[x, &future], 1)?.broadcast_add(&pe)?;
        // 1 = real token, 0 = query. Frame 0 is always visible (masked slots included); masked
        // objects are queries at t = 1..T'-1; every future token is a query, except FAC actions.
        let mut keep = vec![0f32; t * s];
        for ti in 0..th {
            for si in 0..s {
                keep[ti * s + si] = if ti > 0 && masked.contains(&si) {
                    0.0
                } else {
                    1.0
                };
            }
        }
        if future_action.is_some() {
            for ti in th..t {
                keep[ti * s + s - 1] = 1.0;
            }
        }
        let keep = Tensor::from_vec(keep, (1, t, s, 1), x.device())?.to_dtype(x.dtype())?;
        let grid = (visible.broadcast_mul(&keep)? + query.broadcast_mul(&(1.0 - &keep)?)?)?;
        let mut h = grid.reshape((b, t * s, d))?;
        let p = self.cfg.dropout;
        if fast {
            for blk in &self.blocks {
                h = blk.forward_inference(&h)?;
            }
            let h = self.norm.forward_inference(&h)?;
            return packed_linear_inference(
                &h,
                &self.to_out,
                bf16_only(&self.packs[1]),
                After::Nothing,
            )?
            .reshape((b, t, s, d));
        }
        for blk in &self.blocks {
            h = blk.forward(&h, p, &mut drop)?;
        }
        let h = self.norm.forward(&h)?;
        let precision = self.packs[1].precision();
        linear_train(&h, &self.to_out, false, None, 0.0, precision)?.reshape((b, t, s, d))
    }

    /// Inference (docs/cjepa.md §1.5): no masking, dropout off. `x` [B,T',S,D] with 1 ≤ T' ≤ T_h; a
    /// shorter history uses the *last* T'+T_p rows of the time table, so its newest frame sits at
    /// row T_h-1 as in training. Returns the T_p predicted frames [B,T_p,S,D] (all tokens).
    pub fn forward_inference(&self, x: &Tensor, future_action: Option<&Tensor>) -> Result<Tensor> {
        let th = self.check_tokens(x, future_action)?;
        // The fused inference kernels are f32 (on CPU; elsewhere they fall back to candle's ops):
        // F64, the parity-check dtype, keeps the differentiable path.
        let fast = x.dtype() == DType::F32;
        let run = || self.grid_impl(x, self.cfg.history - th, &[], future_action, None, fast);
        // Keeping the pool awake pays where the parallel ops are short (a few samples: 0.1 ms
        // each at batch 1); at batch 32 they take milliseconds and the spinning only costs CPU.
        // Up to 4 samples, no op splits into more than 8 tasks (the MLP's hidden chunks; the
        // attention's 2 head groups per sample), so 8 threads at most are kept awake.
        let out = if x.device().is_cpu() && x.dim(0)? <= 4 {
            crate::util::on_pool_hot(8, run)
        } else {
            crate::util::on_pool(run)
        }?;
        out.narrow(1, th, self.cfg.num_preds)
    }

    /// Training forward (docs/cjepa.md §1.4) over the full T_h history [B,T_h,S,D]: the `masked`
    /// object slots are queries at t = 1..T_h-1, all future tokens are queries (FAC: except the
    /// actions). `dropout` None = eval numerics. Returns the full grid [B,T_h+T_p,S,D]; slice
    /// [:, :T_h] for the history loss and [:, T_h:] for the future.
    pub fn forward(
        &self,
        x: &Tensor,
        masked: &[usize],
        future_action: Option<&Tensor>,
        dropout: Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        let th = self.check_tokens(x, future_action)?;
        ensure!(
            th == self.cfg.history,
            "the training forward takes the full history of {} frames, got {th}",
            self.cfg.history
        );
        for &m in masked {
            ensure!(
                m < self.cfg.num_slots,
                "masked index {m} is not an object slot (0..{})",
                self.cfg.num_slots
            );
        }
        self.grid(x, 0, masked, future_action, dropout)
    }

    fn check_tokens(&self, x: &Tensor, future_action: Option<&Tensor>) -> Result<usize> {
        let c = &self.cfg;
        let dims = x.dims();
        ensure!(
            dims.len() == 4 && dims[2] == c.tokens_per_frame && dims[3] == c.slot_dim,
            "tokens have shape {dims:?}, the predictor takes [B,T',{},{}] ({:?})",
            c.tokens_per_frame,
            c.slot_dim,
            c.token_order
        );
        let th = dims[1];
        ensure!(
            (1..=c.history).contains(&th),
            "history of {th} frames; the predictor takes 1..={}",
            c.history
        );
        match (c.fac, future_action) {
            (true, None) => bail!("this predictor uses future action conditioning: future action tokens [B,{},{}] are needed", c.num_preds, c.slot_dim),
            (false, Some(_)) => bail!("future action tokens given, but this predictor does not use future action conditioning"),
            (true, Some(fa)) => ensure!(
                fa.dims() == [dims[0], c.num_preds, c.slot_dim],
                "future action tokens have shape {:?}, expected [{},{},{}]",
                fa.dims(), dims[0], c.num_preds, c.slot_dim
            ),
            (false, None) => {}
        }
        Ok(th)
    }
}

// ------------------------------------------------------------------------------------------------
// Encoders and the whole model

/// `action_encoder`: C-JEPA's Conv1d(k=1) (`patch_embed`, weight stored [D,A,1]) or the
/// LIBERO-JEPA MLP (`0` Linear, `1` LayerNorm, GELU, `3` Linear).
#[derive(Clone, Debug)]
pub enum ActionEncoder {
    /// C-JEPA's Conv1d(k=1): one Linear A→D per time step.
    Linear(Linear),
    /// LIBERO-JEPA's Linear A→H → LayerNorm → GELU → Linear H→D.
    Mlp {
        /// Linear A→H (`0`).
        fc1: Linear,
        /// LayerNorm over H (`1`).
        ln: LayerNorm,
        /// Linear H→D (`3`).
        fc2: Linear,
    },
}

impl ActionEncoder {
    /// The encoder the config's `action_encoder` names, loaded under `vb`; None for `none`.
    pub fn new(vb: &VarBuilder, cfg: &CjepaConfig) -> Result<Option<Self>> {
        let (a, d) = (cfg.action_width(), cfg.slot_dim);
        Ok(match cfg.action_encoder {
            ActionEncoderKind::None => None,
            ActionEncoderKind::Linear => Some(Self::Linear(conv1x1(&vb.pp("patch_embed"), a, d)?)),
            ActionEncoderKind::Mlp => {
                let hid = cfg.action_mlp_hidden;
                Some(Self::Mlp {
                    fc1: linear(&vb.pp("0"), a, hid, true)?,
                    ln: LayerNorm::new(&vb.pp("1"), hid, cfg.ln_eps)?,
                    fc2: linear(&vb.pp("3"), hid, d, true)?,
                })
            }
        })
    }
}

impl Module for ActionEncoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Linear(l) => fixed_shape::linear(x, l),
            Self::Mlp { fc1, ln, fc2 } => {
                let h = gelu(&ln.forward(&fixed_shape::linear(x, fc1)?)?)?;
                fixed_shape::linear(&h, fc2)
            }
        }
    }
}

impl ActionEncoder {
    /// The training path at `precision`: f32 is candle's `Linear` as it always was (so f32
    /// fine-tuning keeps its numbers), bf16 the mixed-precision matmul, as the predictor's other
    /// Linears train.
    fn forward_train(&self, x: &Tensor, precision: Precision) -> Result<Tensor> {
        let bf16 = |x: &Tensor, l: &Linear| linear_train(x, l, false, None, 0.0, Precision::Bf16);
        match (precision, self) {
            (Precision::F32, _) => self.forward(x),
            (Precision::Bf16, Self::Linear(l)) => bf16(x, l),
            (Precision::Bf16, Self::Mlp { fc1, ln, fc2 }) => {
                bf16(&gelu(&ln.forward(&bf16(x, fc1)?)?)?, fc2)
            }
        }
    }

    /// The inference path (rollouts, `predict`): the Linears through the packed inference GEMM,
    /// whose result for a row does not depend on how many rows go in together. candle's matmul
    /// gave other last bits for a trajectory encoded in a chunk of 4 than in a chunk of 9, so
    /// `--batch` changed report numbers.
    pub fn forward_inference(&self, x: &Tensor, packs: [&WeightPack; 2]) -> Result<Tensor> {
        use super::ops::gelu_erf_inference;
        // F64 (the parity-check dtype) keeps the differentiable path, as the predictor does
        if x.dtype() != DType::F32 {
            return self.forward(x);
        }
        match self {
            Self::Linear(l) => packed_linear_inference(x, l, bf16_only(packs[0]), After::Nothing),
            Self::Mlp { fc1, ln, fc2 } => {
                let h = packed_linear_inference(x, fc1, bf16_only(packs[0]), After::Nothing)?;
                let h = gelu_erf_inference(&ln.forward_inference(&h)?)?;
                packed_linear_inference(&h, fc2, bf16_only(packs[1]), After::Nothing)
            }
        }
    }
}

/// The pack of a Linear outside the blocks (id_projector, to_out, the action and proprio
/// encoders) only at bf16: in f32 these are packed during every call, as before `--dtype`
/// existed (caching them made the fine-tuning resume tests' evaluations differ from an
/// uninterrupted run's; not investigated further, so f32 keeps its old path).
fn bf16_only(pack: &WeightPack) -> Option<&WeightPack> {
    (pack.precision() == Precision::Bf16).then_some(pack)
}

/// A Conv1d with kernel 1 (weight [out,in,1]) is a Linear per time step.
fn conv1x1(vb: &VarBuilder, in_dim: usize, out_dim: usize) -> Result<Linear> {
    let w = vb.get((out_dim, in_dim, 1), "weight")?.squeeze(2)?;
    Ok(Linear::new(w, Some(vb.get(out_dim, "bias")?)))
}

/// Actions for a token grid: normalised stacked rows [B,T,A] (encoded by the model) or action
/// tokens [B,T,D] already encoded.
#[derive(Debug, Clone, Copy)]
pub enum TokenActions<'a> {
    /// Normalised stacked action rows [B,T,A], encoded by the model's action encoder.
    Raw(&'a Tensor),
    /// Action tokens [B,T,D], already encoded.
    Encoded(&'a Tensor),
}

/// Predictor + encoders: what a `cjepa_predictor` file holds.
#[derive(Clone, Debug)]
pub struct Cjepa {
    /// The configuration the model was built from.
    pub cfg: CjepaConfig,
    /// The masked slot predictor.
    pub predictor: Predictor,
    /// Encodes stacked actions [B,T,A] into action tokens [B,T,D]; None without an action token.
    pub action_encoder: Option<ActionEncoder>,
    /// Conv1d(k=1) proprio encoder P→D; None without a proprio token.
    pub proprio_encoder: Option<Linear>,
    device: Device,
    /// the action encoder's (up to two) and the proprio encoder's weights packed for inference
    packs: [WeightPack; 3],
}

impl Cjepa {
    /// Builds the model from `cfg` (validated first) with its tensors under `vb`: `predictor`,
    /// `action_encoder`, `proprio_encoder.patch_embed`.
    pub fn new(vb: &VarBuilder, cfg: &CjepaConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            cfg: cfg.clone(),
            predictor: Predictor::new(&vb.pp("predictor"), cfg)?,
            action_encoder: ActionEncoder::new(&vb.pp("action_encoder"), cfg)?,
            proprio_encoder: if cfg.proprio {
                Some(conv1x1(
                    &vb.pp("proprio_encoder").pp("patch_embed"),
                    cfg.proprio_dim,
                    cfg.slot_dim,
                )?)
            } else {
                None
            },
            device: vb.device().clone(),
            packs: Default::default(),
        })
    }

    /// The precision of the inference path's matrix products: the predictor's and the
    /// encoders' Linears (`--dtype`).
    pub fn set_precision(&mut self, precision: Precision) {
        self.predictor.set_precision(precision);
        self.packs = std::array::from_fn(|_| WeightPack::new(precision));
    }

    /// The precision of the inference path's matrix products (`--dtype`).
    pub fn precision(&self) -> Precision {
        self.predictor.precision()
    }

    /// The device the model's tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Encodes normalised stacked actions [B,T,A] into action tokens [B,T,D] (differentiable:
    /// the training path), its products at the precision its inference rounds them (bf16 under
    /// `set_precision(Bf16)`, as the rest of the predictor's Linears).
    pub fn encode_actions(&self, actions: &Tensor) -> Result<Tensor> {
        let enc = self.action_encoder_checked(actions)?;
        enc.forward_train(actions, self.packs[0].precision())
    }

    /// [`Self::encode_actions`] for inference: a row's tokens do not depend on the batch.
    pub fn encode_actions_inference(&self, actions: &Tensor) -> Result<Tensor> {
        self.action_encoder_checked(actions)?
            .forward_inference(actions, [&self.packs[0], &self.packs[1]])
    }

    fn action_encoder_checked(&self, actions: &Tensor) -> Result<&ActionEncoder> {
        let Some(enc) = self.action_encoder.as_ref() else {
            bail!("this predictor has no action token (video-only layout); actions cannot be used")
        };
        let a = self.cfg.action_width();
        ensure!(
            actions.rank() == 3 && actions.dim(2)? == a,
            "actions have shape {:?}, expected [B,T,{a}] ({} × {} stacked)",
            actions.dims(),
            self.cfg.action_dim,
            self.cfg.action_block
        );
        Ok(enc)
    }

    /// Encodes normalised proprio [B,T,P] into proprio tokens [B,T,D] (differentiable; bf16
    /// products under `set_precision(Bf16)`, as its inference).
    pub fn encode_proprio(&self, proprio: &Tensor) -> Result<Tensor> {
        let enc = self.proprio_encoder_checked(proprio)?;
        match self.packs[2].precision() {
            Precision::F32 => fixed_shape::linear(proprio, enc),
            Precision::Bf16 => linear_train(proprio, enc, false, None, 0.0, Precision::Bf16),
        }
    }

    /// [`Self::encode_proprio`] for inference: a row's token does not depend on the batch.
    pub fn encode_proprio_inference(&self, proprio: &Tensor) -> Result<Tensor> {
        let enc = self.proprio_encoder_checked(proprio)?;
        packed_linear_inference(proprio, enc, bf16_only(&self.packs[2]), After::Nothing)
    }

    fn proprio_encoder_checked(&self, proprio: &Tensor) -> Result<&Linear> {
        let Some(enc) = self.proprio_encoder.as_ref() else {
            bail!("this predictor has no proprio token; proprio cannot be used")
        };
        let p = self.cfg.proprio_dim;
        ensure!(
            proprio.rank() == 3 && proprio.dim(2)? == p,
            "proprio has shape {:?}, expected [B,T,{p}]",
            proprio.dims()
        );
        Ok(enc)
    }

    /// Object slots as the predictor sees them (L2-normalised over D when `slot_l2norm`,
    /// F.normalize's eps 1e-12).
    pub(crate) fn prepare_slots(&self, slots: &Tensor) -> Result<Tensor> {
        if !self.cfg.slot_l2norm {
            return Ok(slots.clone());
        }
        let n = slots
            .sqr()?
            .sum_keepdim(D::Minus1)?
            .sqrt()?
            .maximum(1e-12)?;
        slots.broadcast_div(&n)
    }

    /// Builds the token grid [B,T,S,D] from object slots [B,T,N,D] and (when the layout has
    /// them) normalised actions [B,T,A] and proprio [B,T,P]; differentiable (training).
    pub fn tokens(
        &self,
        slots: &Tensor,
        actions: Option<&Tensor>,
        proprio: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.token_grid(slots, actions.map(TokenActions::Raw), proprio, false)
    }

    /// [`Self::tokens`] for inference (`predict`, rollouts), with the actions either normalised
    /// rows or already-encoded action tokens [B,T,D] (a rollout encodes every row once).
    pub(crate) fn tokens_inference(
        &self,
        slots: &Tensor,
        actions: Option<TokenActions>,
        proprio: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.token_grid(slots, actions, proprio, true)
    }

    fn token_grid(
        &self,
        slots: &Tensor,
        actions: Option<TokenActions>,
        proprio: Option<&Tensor>,
        inference: bool,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        let dims = slots.dims();
        ensure!(
            dims.len() == 4,
            "slots have shape {dims:?}, expected [B,T,N,D]"
        );
        ensure!(
            dims[3] == c.slot_dim,
            "slots have D = {} but the predictor was exported for slot_dim {} (slots from another encoder?)",
            dims[3],
            c.slot_dim
        );
        ensure!(
            dims[2] == c.num_slots,
            "slots have N = {} object slots per frame but the predictor's token layout has {} ({:?})",
            dims[2],
            c.num_slots,
            c.token_order
        );
        let (b, t) = (dims[0], dims[1]);
        ensure!(
            b > 0 && t > 0,
            "slots have shape {dims:?}: a batch and a history of at least one frame are needed"
        );
        let mut parts = vec![self.prepare_slots(slots)?];
        match (c.proprio, proprio) {
            (true, Some(p)) => {
                ensure!(
                    p.dims()[..2.min(p.rank())] == [b, t],
                    "proprio has shape {:?}, expected [{b},{t},{}]",
                    p.dims(),
                    c.proprio_dim
                );
                let tok = if inference {
                    self.encode_proprio_inference(p)?
                } else {
                    self.encode_proprio(p)?
                };
                parts.push(tok.unsqueeze(2)?);
            }
            (true, None) => bail!(
                "this predictor has a proprio token: `proprio` [B,T,{}] is needed",
                c.proprio_dim
            ),
            (false, Some(_)) => bail!(
                "proprio given, but this predictor's token layout {:?} has no proprio token",
                c.token_order
            ),
            (false, None) => {}
        }
        match (c.has_action(), actions) {
            (true, Some(a)) => {
                let (TokenActions::Raw(x) | TokenActions::Encoded(x)) = a;
                ensure!(
                    x.dims()[..2.min(x.rank())] == [b, t],
                    "actions have shape {:?}, expected [{b},{t},{}]",
                    x.dims(),
                    c.action_width()
                );
                let tok = match a {
                    TokenActions::Raw(x) if inference => self.encode_actions_inference(x)?,
                    TokenActions::Raw(x) => self.encode_actions(x)?,
                    TokenActions::Encoded(e) => {
                        ensure!(
                            e.rank() == 3 && e.dim(2)? == c.slot_dim,
                            "encoded actions have shape {:?}, expected [{b},{t},{}]",
                            e.dims(),
                            c.slot_dim
                        );
                        e.clone()
                    }
                };
                parts.push(tok.unsqueeze(2)?);
            }
            (true, None) => bail!(
                "this predictor has an action token: `actions` [B,T,{}] is needed",
                c.action_width()
            ),
            (false, Some(_)) => bail!(
                "actions given, but this predictor's token layout {:?} has no action token",
                c.token_order
            ),
            (false, None) => {}
        }
        Tensor::cat(&parts, 2)
    }

    /// `ljepa predict`: slots [B,T',N,D], actions [B,T',A] (FAC: [B,T'+T_p,A], the future rows
    /// feed the future action tokens), proprio [B,T',P] → the predicted grid [B,T_p,S,D].
    pub fn predict(
        &self,
        slots: &Tensor,
        actions: Option<&Tensor>,
        proprio: Option<&Tensor>,
    ) -> Result<Tensor> {
        let th = if slots.rank() == 4 { slots.dim(1)? } else { 0 };
        let (hist_actions, future) = match actions {
            Some(a) if self.cfg.fac => {
                let want = th + self.cfg.num_preds;
                ensure!(
                    a.rank() == 3 && a.dim(1)? == want,
                    "with future action conditioning, actions cover the history and the {} predicted frames: expected [B,{want},{}], got {:?}",
                    self.cfg.num_preds,
                    self.cfg.action_width(),
                    a.dims()
                );
                let fut = self.encode_actions_inference(&a.narrow(1, th, self.cfg.num_preds)?)?;
                (Some(a.narrow(1, 0, th)?), Some(fut))
            }
            other => (other.cloned(), None),
        };
        let tokens =
            self.tokens_inference(slots, hist_actions.as_ref().map(TokenActions::Raw), proprio)?;
        self.predictor.forward_inference(&tokens, future.as_ref())
    }
}

/// Every tensor name a file with this configuration holds.
pub(crate) fn expected_tensor_names(cfg: &CjepaConfig) -> Vec<String> {
    let mut v: Vec<String> = [
        "mask_token",
        "time_pos_embed",
        "id_projector.weight",
        "id_projector.bias",
        "transformer.norm.weight",
        "transformer.norm.bias",
        "to_out.weight",
        "to_out.bias",
    ]
    .iter()
    .map(|s| format!("predictor.{s}"))
    .collect();
    for i in 0..cfg.depth {
        let p = format!("predictor.transformer.layers.{i}");
        for s in [
            "0.in_proj_weight",
            "0.in_proj_bias",
            "0.out_proj.weight",
            "0.out_proj.bias",
        ] {
            v.push(format!("{p}.{s}"));
        }
        for j in [0, 1, 4] {
            v.push(format!("{p}.1.{j}.weight"));
            v.push(format!("{p}.1.{j}.bias"));
        }
    }
    let wb = |v: &mut Vec<String>, p: &str| {
        v.push(format!("{p}.weight"));
        v.push(format!("{p}.bias"));
    };
    match cfg.action_encoder {
        ActionEncoderKind::None => {}
        ActionEncoderKind::Linear => wb(&mut v, "action_encoder.patch_embed"),
        ActionEncoderKind::Mlp => {
            for j in [0, 1, 3] {
                wb(&mut v, &format!("action_encoder.{j}"));
            }
        }
    }
    if cfg.proprio {
        wb(&mut v, "proprio_encoder.patch_embed");
    }
    v
}
