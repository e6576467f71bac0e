//! The autoregressive rollout engine of docs/protocol.md §3.1, over in-memory tensors and batched over
//! trajectories, plus the action conditions of docs/protocol.md §3.2 and the persistence baseline.
//!
//! Frame indices are global: history frames 0..T_h-1, predicted frames T_h, T_h+1, ... Action
//! row g is the (stacked) action leading from frame g to g+1, i.e. the action token of frame g,
//! so the last history frame's token already carries the action into the first predicted frame.
//!
//! Each step: the last ≤ cfg.history frames of the window go through the predictor's inference
//! forward; the T_p predicted frames have their object slots Hungarian-reordered to the window's
//! last frame (squared L2, matched on the first predicted frame, the same permutation for all
//! T_p; proprio and action tokens are not permuted); `stride` of them are kept; when more frames
//! are needed they are appended with their action token overwritten by the encoded action of
//! that step (the predicted proprio token is kept as predicted), and the oldest frames leave the
//! window.

use crate::error::{bail, ensure, Context, Result};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::hungarian::{match_slots, permute_slots, SlotCost};
use crate::models::cjepa::Cjepa;
use crate::train::rng::derangement;

/// Actions as normalised stacked rows [B,K,A] (encoded here) or already-encoded tokens [B,K,D].
pub use crate::models::cjepa::TokenActions as Actions;

/// How [`rollout`] runs: how many frames, how many per predictor call, and whether predicted slots
/// are reordered.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    /// Frames to predict (k).
    pub steps: usize,
    /// Predicted frames appended per predictor call, 1..=T_p.
    pub stride: usize,
    /// Hungarian-reorder predicted object slots to the window's last frame before appending.
    pub reorder: bool,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        Self {
            steps: 1,
            stride: 1,
            reorder: true,
        }
    }
}

/// What [`rollout`] returns: the predicted frames and the whole sequence it fed back.
#[derive(Debug, Clone)]
pub struct RolloutOutput {
    /// Predicted object slots [B,k,N,D] (frames T_h .. T_h+k-1), as the predictor output them
    /// (reordered when asked).
    pub slots: Tensor,
    /// The full predicted token grid of those frames [B,k,S,D], before any action overwrite.
    pub tokens: Tensor,
    /// The whole sequence as the rollout holds it at the end, [B,T_h+k,S,D]: the history's
    /// tokens, every appended frame as it was fed back (action token overwritten), and the last
    /// call's kept frames as predicted. The planning cost reads its frames from here.
    pub sequence: Tensor,
}

/// Action rows a rollout reads, counted from history frame 0: T_h + k - 1 without FAC (the last
/// predicted frame is never appended), more with FAC (every call's T_p future action tokens).
pub fn required_action_rows(model: &Cjepa, history: usize, opts: &RolloutOptions) -> usize {
    let need = history + opts.steps.saturating_sub(1);
    if !model.cfg.fac {
        return need;
    }
    let mut produced = 0;
    let mut need_fac = need;
    while produced < opts.steps {
        need_fac = need_fac.max(history + produced + model.cfg.num_preds);
        produced += opts.stride.min(opts.steps - produced);
    }
    need_fac
}

/// [`required_action_rows`] for an explicit schedule of kept frames per call.
fn rows_for_chunks(model: &Cjepa, history: usize, chunks: &[usize]) -> usize {
    let steps: usize = chunks.iter().sum();
    let mut need = history + steps.saturating_sub(1);
    if model.cfg.fac {
        let mut produced = 0;
        for c in chunks {
            need = need.max(history + produced + model.cfg.num_preds);
            produced += c;
        }
    }
    need
}

/// Rolls `opts.steps` frames forward from `history_slots` [B,T_h,N,D] (any T_h ≥ 1; the window
/// holds at most the predictor's T_h). `actions` has at least [`required_action_rows`] rows
/// (extra rows are ignored); `history_proprio` [B,T_h,P] when the model has a proprio token.
pub fn rollout(
    model: &Cjepa,
    history_slots: &Tensor,
    actions: Option<Actions>,
    history_proprio: Option<&Tensor>,
    opts: &RolloutOptions,
) -> Result<RolloutOutput> {
    ensure!(opts.steps >= 1, "the rollout needs steps ≥ 1");
    ensure!(
        (1..=model.cfg.num_preds).contains(&opts.stride),
        "stride {} must be in 1..={} (the predictor's T_p)",
        opts.stride,
        model.cfg.num_preds
    );
    let mut chunks = vec![];
    let mut produced = 0;
    while produced < opts.steps {
        let take = opts.stride.min(opts.steps - produced);
        chunks.push(take);
        produced += take;
    }
    rollout_chunks(
        model,
        history_slots,
        actions,
        history_proprio,
        &chunks,
        opts.reorder,
    )
}

/// [`rollout`] with an explicit schedule: predictor call i keeps `chunks[i]` (1..=T_p) of its
/// predicted frames, and every call but the last appends them to the window. `rollout` cuts its
/// `steps` into `stride`-sized chunks; the planning rollout (crate::planning) appends
/// `min(T_p, remaining)` per call and then makes one more call that keeps one frame, as the
/// public code's `CausalWM_AP.rollout` does (docs/cjepa.md §2.1).
pub(crate) fn rollout_chunks(
    model: &Cjepa,
    history_slots: &Tensor,
    actions: Option<Actions>,
    history_proprio: Option<&Tensor>,
    chunks: &[usize],
    reorder: bool,
) -> Result<RolloutOutput> {
    let cfg = &model.cfg;
    let steps: usize = chunks.iter().sum();
    ensure!(
        !chunks.is_empty() && chunks.iter().all(|c| (1..=cfg.num_preds).contains(c)),
        "every rollout call keeps 1..={} frames (the predictor's T_p), the schedule is {chunks:?}",
        cfg.num_preds
    );
    let opts = &RolloutOptions {
        steps,
        stride: chunks[0],
        reorder,
    };
    let (b, th, _, _) = history_slots.dims4().with_context(|| {
        format!(
            "history slots have shape {:?}, expected [B,T_h,N,D]",
            history_slots.dims()
        )
    })?;
    ensure!(th >= 1, "the rollout needs at least one history frame");
    // Encoded action tokens for every row.
    let enc = match (cfg.has_action(), actions) {
        (true, Some(Actions::Raw(a))) => Some(model.encode_actions_inference(a)?),
        (true, Some(Actions::Encoded(e))) => {
            ensure!(
                e.rank() == 3 && e.dim(2)? == cfg.slot_dim,
                "encoded actions have shape {:?}, expected [B,K,{}]",
                e.dims(),
                cfg.slot_dim
            );
            Some(e.clone())
        }
        (true, None) => bail!("this predictor has an action token: the rollout needs actions"),
        (false, Some(_)) => bail!(
            "actions given, but this predictor has no action token ({:?})",
            cfg.token_order
        ),
        (false, None) => None,
    };
    if let Some(e) = &enc {
        let need = rows_for_chunks(model, th, chunks);
        ensure!(
            e.dim(0)? == b,
            "actions are for {} trajectories, the history for {b}",
            e.dim(0)?
        );
        ensure!(
            e.dim(1)? >= need,
            "{} action rows given; a rollout of {} steps from {th} history frames (stride {}{}) needs {need}",
            e.dim(1)?,
            opts.steps,
            opts.stride,
            if cfg.fac { ", FAC" } else { "" }
        );
    }
    let hist_actions = enc.as_ref().map(|e| e.narrow(1, 0, th)).transpose()?;
    // The history's tokens, from the model's own token builder (actions already encoded).
    let mut window = model
        .tokens_inference(
            history_slots,
            hist_actions.as_ref().map(Actions::Encoded),
            history_proprio,
        )
        .context("the rollout's history")?;
    let n = cfg.num_slots;
    let mut out = Vec::new();
    let mut produced = 0;
    for &take in chunks {
        let len = window.dim(1)?;
        let w = window.narrow(1, len.saturating_sub(cfg.history), len.min(cfg.history))?;
        let first = th + produced; // global index of the first predicted frame
        let fa = match (&enc, cfg.fac) {
            (Some(e), true) => Some(e.narrow(1, first, cfg.num_preds)?),
            _ => None,
        };
        let mut pred = model.predictor.forward_inference(&w, fa.as_ref())?; // [B,T_p,S,D]
        if opts.reorder {
            let last = w.narrow(1, w.dim(1)? - 1, 1)?.squeeze(1)?.narrow(1, 0, n)?;
            let cand = pred.narrow(1, 0, 1)?.squeeze(1)?.narrow(1, 0, n)?;
            let perms = match_slots(&last, &cand, SlotCost::SquaredL2)?;
            let objects = permute_slots(&pred.narrow(2, 0, n)?, &perms)?;
            let rest = cfg.tokens_per_frame - n;
            pred = if rest > 0 {
                Tensor::cat(&[&objects, &pred.narrow(2, n, rest)?], 2)?
            } else {
                objects
            };
        }
        let kept = pred.narrow(1, 0, take)?;
        out.push(kept.clone());
        produced += take;
        if produced < opts.steps {
            window = Tensor::cat(
                &[
                    &window,
                    &as_input_frames(model, &kept, enc.as_ref(), first)?,
                ],
                1,
            )?;
        }
    }
    let tokens = Tensor::cat(&out, 1)?;
    let last = out.last().expect("at least one chunk");
    let sequence = Tensor::cat(&[&window, last], 1)?;
    Ok(RolloutOutput {
        slots: tokens.narrow(2, 0, n)?,
        tokens,
        sequence,
    })
}

/// Predicted frames as window input: object slots re-normalised when the model L2-normalises
/// its inputs (so fed-back predictions are in the distribution it was trained on), the action
/// token overwritten with the encoded action of that step.
fn as_input_frames(
    model: &Cjepa,
    kept: &Tensor,
    enc: Option<&Tensor>,
    first: usize,
) -> Result<Tensor> {
    let cfg = &model.cfg;
    let (_, t, s, _) = kept.dims4()?;
    let n = cfg.num_slots;
    let mut parts = vec![model.prepare_slots(&kept.narrow(2, 0, n)?)?];
    if cfg.proprio {
        parts.push(kept.narrow(2, n, 1)?);
    }
    if let Some(e) = enc {
        parts.push(e.narrow(1, first, t)?.unsqueeze(2)?);
    }
    let f = Tensor::cat(&parts, 2)?;
    debug_assert_eq!(f.dim(2)?, s);
    Ok(f)
}

/// The persistence baseline: the last history frame [B,N,D] repeated for k frames → [B,k,N,D].
pub fn persistence(history_slots: &Tensor, steps: usize) -> Result<Tensor> {
    let (b, t, n, d) = history_slots.dims4()?;
    Ok(history_slots
        .narrow(1, t - 1, 1)?
        .broadcast_as((b, steps, n, d))?
        .contiguous()?)
}

// ------------------------------------------------------------------------------------------------
// Action conditions (docs/protocol.md §3.2)

/// Per-dimension statistics of the stacked actions (training split), for normalising raw actions.
#[derive(Debug, Clone)]
pub struct ActionStats {
    /// Mean of each stacked action dimension [A].
    pub mean: Vec<f32>,
    /// Standard deviation of each stacked action dimension [A]; must be positive.
    pub std: Vec<f32>,
}

impl ActionStats {
    fn check(&self, width: usize) -> Result<()> {
        ensure!(
            self.mean.len() == width && self.std.len() == width,
            "action statistics have {} / {} dims, the actions {width}",
            self.mean.len(),
            self.std.len()
        );
        if let Some(i) = self.std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            bail!(
                "action std of dim {i} is {}; it must be positive",
                self.std[i]
            );
        }
        Ok(())
    }

    /// (raw − mean) / std over the last axis.
    pub fn normalise(&self, raw: &Tensor) -> Result<Tensor> {
        let w = raw.dim(candle_core::D::Minus1)?;
        self.check(w)?;
        let mean = Tensor::new(self.mean.as_slice(), raw.device())?.to_dtype(raw.dtype())?;
        let std = Tensor::new(self.std.as_slice(), raw.device())?.to_dtype(raw.dtype())?;
        Ok(raw.broadcast_sub(&mean)?.broadcast_div(&std)?)
    }
}

/// Which actions condition a rollout (docs/protocol.md §3.2): the demo's own, none, random or
/// another demo's; the gap between them measures how much the predictor uses actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionCondition {
    /// The demo's own actions.
    Gt,
    /// No action: raw zeros (no motion, gripper 0) normalised, or zeros in normalised space.
    Zero(ZeroMode),
    /// Raw uniform in [−1, 1] per dimension, the gripper dimension ±1, seeded, normalised.
    Random {
        /// Seed of the random actions' stream (`named` uses `--seed` + 1).
        seed: u64,
    },
    /// Another trajectory's actions: a seeded derangement of the batch.
    Shuffled {
        /// Seed of the derangement's stream (`named` uses `--seed` + 2).
        seed: u64,
    },
}

impl ActionCondition {
    /// The conditions' names, as `ljepa rollout --condition` and the Python package take them.
    pub const NAMES: [&'static str; 4] = ["gt", "zero", "random", "shuffled"];

    /// The condition a name gives, with the seeds `ljepa rollout` derives from its `--seed`:
    /// the random actions draw from seed + 1, the derangement from seed + 2 (the window choice
    /// takes the seed itself, so the three streams differ). None for an unknown name.
    pub fn named(name: &str, zero_mode: ZeroMode, seed: u64) -> Option<Self> {
        Some(match name {
            "gt" => Self::Gt,
            "zero" => Self::Zero(zero_mode),
            "random" => Self::Random {
                seed: seed.wrapping_add(1),
            },
            "shuffled" => Self::Shuffled {
                seed: seed.wrapping_add(2),
            },
            _ => return None,
        })
    }
}

/// What the Zero condition zeroes. `Raw` (the default): raw zeros — no motion, gripper 0 —
/// then normalised, so the model sees −mean/std. `Normalised`: zeros in normalised space, i.e.
/// the mean training action, which is what a PyTorch script zeroing the model's (already
/// normalised) input feeds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZeroMode {
    /// Raw zeros (no motion, gripper 0), then normalised: the model sees −mean/std.
    #[default]
    Raw,
    /// Zeros in normalised space: the mean training action.
    Normalised,
}

impl crate::util::Choice for ZeroMode {
    const CHOICES: &'static [(&'static str, Self)] =
        &[("raw", Self::Raw), ("normalised", Self::Normalised)];
}

/// Applies a condition to normalised stacked GT actions [B,K,A] from row `from` on (rows before
/// it stay GT). For a rollout from T_h history frames, `from = T_h - 1`: the last history frame's
/// action token is the action into the first predicted frame. `action_dim` is the raw width
/// (A = action_dim × block); `gripper` the raw index of the gripper dimension (LIBERO: 6).
pub fn condition_actions(
    gt: &Tensor,
    cond: ActionCondition,
    from: usize,
    stats: &ActionStats,
    action_dim: usize,
    gripper: Option<usize>,
) -> Result<Tensor> {
    let (b, k, a) = gt.dims3()?;
    ensure!(
        from <= k,
        "condition starts at row {from}, the actions have {k}"
    );
    ensure!(
        action_dim > 0 && a % action_dim == 0,
        "stacked action width {a} is not a multiple of action_dim {action_dim}"
    );
    if let Some(g) = gripper {
        ensure!(
            g < action_dim,
            "gripper index {g} ≥ action_dim {action_dim}"
        );
    }
    stats.check(a)?;
    let rows = k - from;
    let replaced = match cond {
        ActionCondition::Gt => return Ok(gt.clone()),
        ActionCondition::Zero(ZeroMode::Raw) => {
            stats.normalise(&Tensor::zeros((b, rows, a), gt.dtype(), gt.device())?)?
        }
        ActionCondition::Zero(ZeroMode::Normalised) => {
            Tensor::zeros((b, rows, a), gt.dtype(), gt.device())?
        }
        ActionCondition::Random { seed } => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let v: Vec<f32> = (0..b * rows * a)
                .map(|i| {
                    if Some(i % a % action_dim) == gripper {
                        if rng.random::<bool>() {
                            1.0
                        } else {
                            -1.0
                        }
                    } else {
                        rng.random_range(-1.0f32..=1.0)
                    }
                })
                .collect();
            let raw = Tensor::from_vec(v, (b, rows, a), gt.device())?.to_dtype(gt.dtype())?;
            stats.normalise(&raw)?
        }
        ActionCondition::Shuffled { seed } => {
            ensure!(
                b >= 2,
                "the shuffled condition needs at least two trajectories"
            );
            let perm = derangement(b, &mut ChaCha8Rng::seed_from_u64(seed))?;
            let idx = Tensor::from_vec(
                perm.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                b,
                gt.device(),
            )?;
            gt.index_select(&idx, 0)?.narrow(1, from, rows)?
        }
    };
    Ok(Tensor::cat(
        &[&gt.narrow(1, 0, from)?, &replaced.to_dtype(gt.dtype())?],
        1,
    )?)
}
