//! The planning cost of candidate action sequences, as the public code computes it
//! (`CausalWM_AP.rollout` then `criterion`, docs/cjepa.md §2.1 and §5.3; docs/planning.md §1).
//!
//! A candidate is `H` normalised stacked action rows. Its *sequence* is what the public code's
//! `rollout` receives: with [`HistoryActions::Replace`] (the public code) the candidate itself,
//! whose first `T_h` rows overwrite the history frames' action tokens (`act_0 =
//! action_sequence[:, :n_obs]`); with [`HistoryActions::Keep`] the history's own `T_h − 1` past
//! rows followed by the candidate, whose first row becomes the last history frame's token. The
//! rest of the sequence is rolled out through the rollout engine of `eval::rollout` with the
//! public schedule: `min(T_p, remaining)` frames appended per call, each reordered to the
//! window's last frame and given the next encoded action as its action token, then **one more
//! action-free call** whose first frame is the state after the whole sequence. The cost compares
//! that frame with the goal.
//!
//! Every candidate is scored independently of the others (the predictor's inference kernels and
//! the per-candidate Hungarian matching do not depend on the batch), so `batch` changes the
//! speed only.

use crate::error::{bail, ensure, Context, Result};
use candle_core::{DType, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::eval::hungarian::{linear_sum_assignment, slot_cost, SlotCost};
use crate::eval::rollout::{rollout_chunks, Actions};
use crate::eval::windows::HistoryActions;
use crate::models::cjepa::Cjepa;
use crate::util::Choice;

/// Which predicted frame the cost reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CostFrame {
    /// The public code: the frame of the extra, action-free prediction after the last appended
    /// frame, i.e. the state after every block of the sequence.
    #[default]
    Extra,
    /// The last appended frame, whose action token carries the sequence's last block (the
    /// state one block earlier); the extra call is skipped. A LIBERO-JEPA-style alternative.
    LastAction,
}

impl Choice for CostFrame {
    const CHOICES: &'static [(&'static str, Self)] =
        &[("extra", Self::Extra), ("last-action", Self::LastAction)];
}

/// The distance between the cost frame and the goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Distance {
    /// The public code: squared-L2 Hungarian matching of the object slots to the goal slots,
    /// then the element mean of the matched squared differences over (N, D); proprio: the
    /// element mean squared error over D.
    #[default]
    Mse,
    /// Hungarian matching on 1 − cos, the mean matched 1 − cos; proprio: 1 − cos.
    Cosine,
    /// V-JEPA 2-AC's energy: the mean absolute difference over D of the object slots
    /// mean-pooled over N (no matching needed); proprio: the mean absolute difference.
    L1Pooled,
    /// V-JEPA 2-AC's L1 energy on the public matching: the slots matched as for `mse`
    /// (squared-L2 Hungarian), then the element mean of the matched absolute differences over
    /// (N, D); proprio: the mean absolute difference.
    L1Matched,
}

impl Choice for Distance {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("mse", Self::Mse),
        ("cosine", Self::Cosine),
        ("l1-pooled", Self::L1Pooled),
        ("l1-matched", Self::L1Matched),
    ];
}

/// How candidates are scored: the history actions, the cost frame, the distance, the proprio weight
/// and the reordering (the defaults are the public code's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CostOptions {
    /// Replace (the public code): the sequence's first T_h rows overwrite the history's
    /// action tokens. Keep: the history's own past rows stay, the candidate starts at the last
    /// history frame's token.
    pub history_actions: HistoryActions,
    /// Which predicted frame is compared with the goal (public: the extra, action-free prediction).
    pub cost_frame: CostFrame,
    /// How that frame is compared with the goal (public: matched squared L2).
    pub distance: Distance,
    /// Weight of the proprio term (the public code: 1).
    pub proprio_weight: f64,
    /// Hungarian-reorder appended frames to the window's last frame (the public code: yes).
    pub reorder: bool,
}

impl Default for CostOptions {
    fn default() -> Self {
        Self {
            history_actions: HistoryActions::Replace,
            cost_frame: CostFrame::Extra,
            distance: Distance::Mse,
            proprio_weight: 1.0,
            reorder: true,
        }
    }
}

/// The observed frames a plan starts from (one window, no batch axis): object slots [T_h,N,D],
/// normalised stacked actions [rows,A] (Keep needs rows ≥ T_h − 1; Replace reads none) and
/// normalised proprio [T_h,P] when the model has a proprio token.
#[derive(Debug, Clone)]
pub struct PlanHistory {
    /// Object slots [T_h,N,D] of the observed frames.
    pub slots: Tensor,
    /// Normalised stacked actions [rows,A] of the history (needed by Keep only).
    pub actions: Option<Tensor>,
    /// Normalised proprio [T_h,P]; needed when the model has a proprio token.
    pub proprio: Option<Tensor>,
}

/// The goal: object slots [N,D] and normalised proprio [P] (when the model has a proprio token).
#[derive(Debug, Clone)]
pub struct Goal {
    /// The goal's object slots [N,D], matched to the predicted slots.
    pub slots: Tensor,
    /// The goal's normalised proprio [P]; None skips the proprio term (an error for a model with a
    /// proprio token unless the proprio weight is 0).
    pub proprio: Option<Tensor>,
}

/// Per-candidate costs (f64) with their two terms.
#[derive(Debug, Clone)]
pub struct Scores {
    /// Per candidate: slot_term + proprio_weight · proprio_term.
    pub cost: Vec<f64>,
    /// Per candidate: the distance between the cost frame's object slots and the goal's.
    pub slot_term: Vec<f64>,
    /// Per candidate: the distance between the predicted proprio token and the encoded goal proprio
    /// (0 without one).
    pub proprio_term: Vec<f64>,
    /// The rolled-out sequences [K, frames, S, D] (when asked for).
    pub predicted: Option<Tensor>,
}

/// A model, a history and a goal, checked and prepared once; scores candidate batches.
pub struct PlanCost<'a> {
    /// The predictor the candidates are rolled out through.
    pub model: &'a Cjepa,
    /// How the candidates are scored.
    pub opts: CostOptions,
    history: PlanHistory,
    /// The goal's object slots as the model sees its inputs, [1,N,D].
    goal_slots: Tensor,
    /// The goal proprio through the model's proprio encoder, [1,D].
    goal_proprio: Option<Tensor>,
    horizon: usize,
    /// Per goal slot, the weight of its matched pair in the slot term (None: all 1).
    slot_weights: Option<Vec<f64>>,
}

impl<'a> PlanCost<'a> {
    /// Checks every shape against the model (errors name the tensor; callers add the file).
    pub fn new(
        model: &'a Cjepa,
        history: &PlanHistory,
        goal: &Goal,
        horizon: usize,
        opts: CostOptions,
    ) -> Result<Self> {
        let cfg = &model.cfg;
        ensure!(
            cfg.has_action(),
            "the predictor has no action token ({:?}): it cannot score action sequences",
            cfg.token_order
        );
        // future action conditioning would read action rows beyond the sequence on the extra
        // call, which the public planner never has
        ensure!(
            !cfg.fac,
            "the predictor uses future action conditioning, which the public planning rollout does not have"
        );
        ensure!(
            opts.proprio_weight.is_finite() && opts.proprio_weight >= 0.0,
            "the proprio weight {} must be finite and ≥ 0",
            opts.proprio_weight
        );
        let (n, d) = (cfg.num_slots, cfg.slot_dim);
        let sd = history.slots.dims();
        ensure!(
            sd.len() == 3 && sd[0] >= 1 && sd[1] == n && sd[2] == d,
            "history `slots` has shape {sd:?}, expected [T_h,{n},{d}] (T_h ≥ 1)"
        );
        let th = sd[0];
        ensure!(
            th <= cfg.history,
            "the history has {th} frames, the predictor's window holds {}",
            cfg.history
        );
        let a = cfg.action_width();
        let rows = match opts.history_actions {
            HistoryActions::Replace => {
                ensure!(
                    horizon >= th,
                    "with the public history-action replacement the candidate's first {th} rows overwrite the {th} history frames' action tokens: the horizon {horizon} must be ≥ {th}"
                );
                horizon
            }
            HistoryActions::Keep => th - 1 + horizon,
        };
        ensure!(horizon >= 1, "the horizon must be at least 1");
        let appended = rows - th;
        ensure!(
            opts.cost_frame == CostFrame::Extra || appended >= 1,
            "the last-action cost frame needs at least one appended frame; the horizon {horizon} with {th} history frames leaves none"
        );
        let mut history = history.clone();
        if opts.history_actions == HistoryActions::Keep && th > 1 {
            let act = history
                .actions
                .as_ref()
                .context("keeping the history's actions needs `actions` in the history")?;
            let ad = act.dims();
            ensure!(
                ad.len() == 2 && ad[0] >= th - 1 && ad[1] == a,
                "history `actions` has shape {ad:?}, expected [{},{a}] or [{th},{a}] (the last row is the planned one and is not read)",
                th - 1
            );
            history.actions = Some(act.narrow(0, 0, th - 1)?);
        } else {
            if let Some(act) = &history.actions {
                let ad = act.dims();
                ensure!(
                    ad.len() == 2 && ad[1] == a,
                    "history `actions` has shape {ad:?}, expected [T_h,{a}]"
                );
            }
            history.actions = None;
        }
        match (cfg.proprio, &history.proprio) {
            (true, Some(p)) => {
                let pd = p.dims();
                ensure!(
                    pd == [th, cfg.proprio_dim],
                    "history `proprio` has shape {pd:?}, expected [{th},{}]",
                    cfg.proprio_dim
                );
            }
            (true, None) => bail!(
                "the predictor has a proprio token: the history needs `proprio` [{th},{}]",
                cfg.proprio_dim
            ),
            (false, Some(_)) => {
                tracing::warn!(
                    "the predictor has no proprio token: the history's proprio is ignored"
                );
                history.proprio = None;
            }
            (false, None) => {}
        }
        let gd = goal.slots.dims();
        ensure!(
            gd == [n, d],
            "goal `slots` has shape {gd:?}, expected [{n},{d}] (the predictor's object slots)"
        );
        let dt = model.predictor.mask_token.dtype();
        // The goal is compared with predictor outputs, which live where the model's inputs do:
        // the public code feeds raw slots (prepare_slots is the identity there); a model trained
        // on L2-normalised slots predicts normalised ones, so its goal is normalised too.
        let goal_slots = model.prepare_slots(&goal.slots.to_dtype(dt)?.unsqueeze(0)?)?;
        let goal_proprio = match (cfg.proprio, &goal.proprio) {
            (true, Some(p)) => {
                ensure!(
                    p.dims() == [cfg.proprio_dim],
                    "goal `proprio` has shape {:?}, expected [{}]",
                    p.dims(),
                    cfg.proprio_dim
                );
                // the public cost: the goal proprio through the (trained) proprio encoder
                Some(
                    model
                        .encode_proprio_inference(&p.to_dtype(dt)?.reshape((1, 1, cfg.proprio_dim))?)?
                        .reshape((1, d))?,
                )
            }
            (true, None) if opts.proprio_weight > 0.0 => bail!(
                "the predictor has a proprio token and the cost a proprio term: the goal needs `proprio` [{}] (or set the proprio weight to 0)",
                cfg.proprio_dim
            ),
            _ => None,
        };
        let to_dt = |t: &Option<Tensor>| t.as_ref().map(|t| t.to_dtype(dt)).transpose();
        history.slots = history.slots.to_dtype(dt)?;
        history.actions = to_dt(&history.actions)?;
        history.proprio = to_dt(&history.proprio)?;
        Ok(Self {
            model,
            opts,
            history,
            goal_slots,
            goal_proprio,
            horizon,
            slot_weights: None,
        })
    }

    /// Weighs the slot term's matched pairs by their goal slot: `weights[i]` for the pair of
    /// goal slot i (the public cost: all 1, the same numbers). Not with `l1-pooled`, which
    /// matches no pairs.
    pub fn with_slot_weights(mut self, weights: Vec<f64>) -> Result<Self> {
        let n = self.model.cfg.num_slots;
        ensure!(
            weights.len() == n,
            "{} slot weights for {n} slots",
            weights.len()
        );
        ensure!(
            weights.iter().all(|w| w.is_finite() && *w >= 0.0),
            "slot weights must be finite and non-negative: {weights:?}"
        );
        ensure!(
            self.opts.distance != Distance::L1Pooled,
            "per-slot weights need matched pairs; l1-pooled pools the slots (use l1-matched)"
        );
        self.slot_weights = Some(weights);
        Ok(self)
    }

    /// Blocks H per candidate this cost takes.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// History frames T_h.
    pub fn history_frames(&self) -> usize {
        self.history.slots.dim(0).unwrap_or(0)
    }

    /// Frames of a rolled-out sequence: the sequence's rows, plus the extra prediction.
    pub fn sequence_frames(&self) -> usize {
        self.sequence_rows() + (self.opts.cost_frame == CostFrame::Extra) as usize
    }

    /// Action rows of a candidate's sequence (see the module note).
    pub fn sequence_rows(&self) -> usize {
        match self.opts.history_actions {
            HistoryActions::Replace => self.horizon,
            HistoryActions::Keep => self.history_frames() - 1 + self.horizon,
        }
    }

    /// The predictor calls of one candidate: `min(T_p, remaining)` kept and appended per call,
    /// then one more call keeping one frame (the extra, action-free prediction of the public
    /// code), which the last-action cost frame leaves out.
    pub fn schedule(&self) -> Vec<usize> {
        let tp = self.model.cfg.num_preds;
        let mut left = self.sequence_rows() - self.history_frames();
        let mut chunks = vec![];
        while left > 0 {
            let c = tp.min(left);
            chunks.push(c);
            left -= c;
        }
        if self.opts.cost_frame == CostFrame::Extra {
            chunks.push(1);
        }
        chunks
    }

    /// Scores candidates [K,H,A] (normalised), `batch` at a time (speed only).
    pub fn score(&self, candidates: &Tensor, batch: usize, keep_predicted: bool) -> Result<Scores> {
        ensure!(batch >= 1, "the scoring batch must be at least 1");
        let a = self.model.cfg.action_width();
        let cd = candidates.dims();
        ensure!(
            cd.len() == 3 && cd[0] >= 1 && cd[1] == self.horizon && cd[2] == a,
            "candidates have shape {cd:?}, expected [K,{},{a}] (K ≥ 1 sequences of {} normalised blocks of {} × {} actions)",
            self.horizon,
            self.horizon,
            self.model.cfg.action_dim,
            self.model.cfg.action_block
        );
        let k = cd[0];
        let dt = self.model.predictor.mask_token.dtype();
        let candidates = candidates.to_dtype(dt)?;
        let mut out = Scores {
            cost: Vec::with_capacity(k),
            slot_term: Vec::with_capacity(k),
            proprio_term: Vec::with_capacity(k),
            predicted: None,
        };
        let mut preds = vec![];
        for start in (0..k).step_by(batch) {
            let len = batch.min(k - start);
            let (seq, slot, prop) = self.score_chunk(&candidates.narrow(0, start, len)?)?;
            for i in 0..len {
                out.slot_term.push(slot[i]);
                out.proprio_term.push(prop[i]);
                out.cost.push(slot[i] + self.opts.proprio_weight * prop[i]);
            }
            if keep_predicted {
                preds.push(seq);
            }
        }
        if keep_predicted {
            out.predicted = Some(Tensor::cat(&preds, 0)?);
        }
        Ok(out)
    }

    fn score_chunk(&self, cands: &Tensor) -> Result<(Tensor, Vec<f64>, Vec<f64>)> {
        let cfg = &self.model.cfg;
        let k = cands.dim(0)?;
        let th = self.history_frames();
        let bcast = |t: &Tensor| -> Result<Tensor> {
            let mut shape = vec![k];
            shape.extend_from_slice(t.dims());
            Ok(t.unsqueeze(0)?.broadcast_as(shape)?.contiguous()?)
        };
        let seq = match &self.history.actions {
            Some(past) => Tensor::cat(&[&bcast(past)?, cands], 1)?,
            None => cands.clone(),
        };
        let slots = bcast(&self.history.slots)?;
        let proprio = self.history.proprio.as_ref().map(bcast).transpose()?;
        let out = rollout_chunks(
            self.model,
            &slots,
            Some(Actions::Raw(&seq)),
            proprio.as_ref(),
            &self.schedule(),
            self.opts.reorder,
        )?;
        let sequence = out.sequence;
        debug_assert_eq!(sequence.dim(1)?, self.sequence_frames());
        debug_assert!(sequence.dim(1)? > th);
        let last = sequence.narrow(1, sequence.dim(1)? - 1, 1)?.squeeze(1)?;
        let n = cfg.num_slots;
        let objects = last.narrow(1, 0, n)?;
        let slot = self.slot_distance(&objects)?;
        let prop = match (&self.goal_proprio, cfg.proprio_index()) {
            (Some(g), Some(pi)) => {
                let p = last.narrow(1, pi, 1)?.squeeze(1)?;
                vector_distance(&p, g, self.opts.distance)?
            }
            _ => vec![0.0; k],
        };
        Ok((sequence, slot, prop))
    }

    /// The slot term for predicted object slots [K,N,D].
    fn slot_distance(&self, pred: &Tensor) -> Result<Vec<f64>> {
        let (k, n, d) = pred.dims3()?;
        let goal = self.goal_slots.broadcast_as((k, n, d))?.contiguous()?;
        let kind = match self.opts.distance {
            Distance::Mse | Distance::L1Matched => SlotCost::SquaredL2,
            Distance::Cosine => SlotCost::Cosine,
            Distance::L1Pooled => {
                let pooled = |t: &Tensor| t.mean(1);
                return vector_distance(&pooled(pred)?, &pooled(&goal)?, Distance::L1Pooled);
            }
        };
        // cost[k, i, j]: goal slot i against predicted slot j (scipy's linear_sum_assignment on
        // the per-candidate matrix, as the public HungarianCost does for each of the candidates)
        let cost = slot_cost(&goal, pred, kind)?
            .to_dtype(DType::F64)?
            .to_vec3::<f64>()?;
        // l1-matched: the pairs matched on squared L2, each scored by its summed |difference|
        let l1 = match self.opts.distance {
            Distance::L1Matched => Some(
                goal.unsqueeze(2)?
                    .broadcast_sub(&pred.unsqueeze(1)?)?
                    .abs()?
                    .sum(D::Minus1)?
                    .to_dtype(DType::F64)?
                    .to_vec3::<f64>()?,
            ),
            _ => None,
        };
        let w = |r: usize| self.slot_weights.as_ref().map_or(1.0, |w| w[r]);
        cost.iter()
            .enumerate()
            .map(|(ci, c)| {
                let flat: Vec<f64> = c.iter().flatten().copied().collect();
                let pairs = linear_sum_assignment(&flat, n, n)?;
                let total: f64 = match &l1 {
                    Some(l1) => pairs.iter().map(|&(r, col)| w(r) * l1[ci][r][col]).sum(),
                    None => pairs.iter().map(|&(r, col)| w(r) * flat[r * n + col]).sum(),
                };
                // MSE and L1: the element mean over the matched (N, D) pairs; cosine: the mean
                // over N
                Ok(match kind {
                    SlotCost::SquaredL2 => total / (n * d) as f64,
                    SlotCost::Cosine => total / n as f64,
                })
            })
            .collect()
    }
}

/// Per-row distance of [K,D] against [1,D] (or [K,D]).
fn vector_distance(a: &Tensor, b: &Tensor, kind: Distance) -> Result<Vec<f64>> {
    let a = a.to_dtype(DType::F64)?;
    let b = b.to_dtype(DType::F64)?.broadcast_as(a.dims())?;
    let v = match kind {
        Distance::Mse => (&a - &b)?.sqr()?.mean(D::Minus1)?,
        Distance::L1Pooled | Distance::L1Matched => (&a - &b)?.abs()?.mean(D::Minus1)?,
        Distance::Cosine => {
            let norm = |x: &Tensor| -> candle_core::Result<Tensor> {
                x.sqr()?.sum(D::Minus1)?.sqrt()?.maximum(1e-8)
            };
            let dot = (&a * &b)?.sum(D::Minus1)?;
            (1.0 - (dot / (norm(&a)? * norm(&b)?)?)?)?
        }
    };
    Ok(v.to_vec1::<f64>()?)
}
