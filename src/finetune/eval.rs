//! Evaluation during fine-tuning: the GT-Zero gap (the paper's Figure 1) on a fixed held-out
//! batch of test-split windows, chosen once from the run's seed with the report's own window
//! choice and scored with the report's own metric (cos@k after Hungarian matching on 1 − cos,
//! rollouts with stride T_p, conditions replacing every action token, and reordering, as
//! `ljepa report` runs by default; each is an option).

use std::path::Path;

use crate::error::{ensure, Result};
use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::data::slots::Manifest;
use crate::eval::rollout::{required_action_rows, ActionCondition, RolloutOptions, ZeroMode};
use crate::eval::windows::{
    choose_windows, load_windows, matched_cosine, rollout_condition, Batch, HistoryActions, Split,
};
use crate::models::cjepa::Cjepa;
use crate::report::plot::{line_plot_png, Series};
use crate::report::stats::{bootstrap_mean, Estimate};

pub(crate) struct EvalSet {
    batch: Batch,
    pub trajectories: usize,
    pub horizon: usize,
    opts: RolloutOptions,
    zero_mode: ZeroMode,
    history_actions: HistoryActions,
}

/// What the evaluation runs: the horizon, how many windows from which seed, and the rollout's
/// settings (stride, None = T_p; the Zero condition; which action tokens a condition replaces).
#[derive(Debug, Clone)]
pub(crate) struct EvalSpec {
    pub horizon: usize,
    pub trajectories: usize,
    pub seed: u64,
    pub stride: Option<usize>,
    pub zero_mode: ZeroMode,
    pub history_actions: HistoryActions,
}

/// One evaluation during fine-tuning: the GT-Zero gap of cos@k on the run's fixed test windows (a
/// line of `eval.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalResult {
    /// Rollout length k of cos@k.
    pub horizon: usize,
    /// Test windows scored (at most `eval_trajectories`).
    pub trajectories: usize,
    /// Mean cos@k under the ground-truth actions.
    pub gt_cos: f64,
    /// Mean cos@k under the Zero condition (no action).
    pub zero_cos: f64,
    /// GT − Zero, mean over trajectories with a 95 % bootstrap interval.
    pub delta: Estimate,
}

impl EvalSet {
    /// Up to `spec.trajectories` test windows long enough for a `spec.horizon`-step rollout
    /// from the model's T_h history frames, chosen with `spec.seed`.
    pub fn new(m: &Manifest, model: &Cjepa, spec: &EvalSpec, device: &Device) -> Result<Self> {
        let (horizon, n, seed) = (spec.horizon, spec.trajectories, spec.seed);
        let th = model.cfg.history;
        let stride = spec.stride.unwrap_or(model.cfg.num_preds);
        ensure!(
            (1..=model.cfg.num_preds).contains(&stride),
            "--eval-stride {stride} must be in 1..={} (the predictor's T_p)",
            model.cfg.num_preds
        );
        let opts = RolloutOptions {
            steps: horizon,
            stride,
            reorder: true,
        };
        let rows = required_action_rows(model, th, &opts).max(th);
        let need = (th + horizon).max(rows);
        let windows = choose_windows(m, Split::Test, need, n, seed);
        ensure!(
            windows.len() >= 2,
            "{}: only {} test trajectories have the {need} frames a {horizon}-step evaluation rollout needs (lower --eval-horizon, or extract longer demos)",
            m.path.display(),
            windows.len()
        );
        let batch = load_windows(m, &windows, th, horizon, rows, device)?;
        Ok(Self {
            trajectories: windows.len(),
            batch,
            horizon,
            opts,
            zero_mode: spec.zero_mode,
            history_actions: spec.history_actions,
        })
    }

    /// GT and Zero rollouts of `model` (eval numerics: no dropout, no masking).
    pub fn evaluate(&self, model: &Cjepa, bootstrap_seed: u64) -> Result<EvalResult> {
        let c = &model.cfg;
        let th = c.history;
        let k = self.horizon;
        let tgt = self.batch.targets.narrow(1, k - 1, 1)?.squeeze(1)?;
        let mut cos = vec![];
        for cond in [ActionCondition::Gt, ActionCondition::Zero(self.zero_mode)] {
            let b = self.batch.history.dim(0)?;
            let pred = rollout_condition(
                model,
                &self.batch,
                th,
                cond,
                self.history_actions,
                &self.opts,
                b,
            )?;
            cos.push(matched_cosine(
                &tgt,
                &pred.narrow(1, k - 1, 1)?.squeeze(1)?,
            )?);
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let diff: Vec<f64> = cos[0].iter().zip(&cos[1]).map(|(a, b)| a - b).collect();
        Ok(EvalResult {
            horizon: k,
            trajectories: self.trajectories,
            gt_cos: mean(&cos[0]),
            zero_cos: mean(&cos[1]),
            delta: bootstrap_mean(&diff, 1000, bootstrap_seed),
        })
    }
}

/// The Figure 1 curve of one run: Δ (GT − Zero) at horizon k against the training step.
pub(crate) fn plot_delta(path: &Path, label: &str, points: &[(u64, EvalResult)]) -> Result<()> {
    let k = points.first().map(|p| p.1.horizon).unwrap_or(10);
    line_plot_png(
        path,
        &format!("Action sensitivity at k = {k} during fine-tuning"),
        "fine-tuning step (optimiser updates)",
        &format!("Δ cos@{k} = cos(GT actions) − cos(zero actions)"),
        &[Series {
            label: label.to_string(),
            points: points.iter().map(|(s, r)| (*s as f64, r.delta)).collect(),
        }],
    )
}
