//! Planning in slot space (docs/protocol.md §5, docs/planning.md): the public planning cost of
//! candidate action sequences (`cost`), CEM over them (`cem`), the offline evaluation on
//! extracted slots (`offline`) and the closed loop in the synthetic world (`closed_loop`).

pub mod cem;
pub mod closed_loop;
pub mod cost;
pub mod ladder;
pub mod offline;

use std::path::Path;

use crate::error::{Context, Result};
use candle_core::{Device, Tensor};

pub use cem::{cem, cem_bounded, shift_warm_start, CemIteration, CemOptions, CemResult};
pub use cost::{CostFrame, CostOptions, Distance, Goal, PlanCost, PlanHistory, Scores};

use crate::io::read_input_tensors;

/// `--history`: `slots` [T_h,N,D], and `actions` [T_h,A] and `proprio` [T_h,P] (normalised)
/// when the model has those tokens.
pub fn read_history(path: &Path, device: &Device) -> Result<PlanHistory> {
    let mut t = read_input_tensors(path, &["slots", "actions", "proprio"], device)?;
    Ok(PlanHistory {
        slots: t
            .remove("slots")
            .with_context(|| format!("{}: no `slots` tensor [T_h,N,D]", path.display()))?,
        actions: t.remove("actions"),
        proprio: t.remove("proprio"),
    })
}

/// `--goal`: `slots` [N,D] and (with a proprio token) `proprio` [P], normalised.
pub fn read_goal(path: &Path, device: &Device) -> Result<Goal> {
    let mut t = read_input_tensors(path, &["slots", "proprio"], device)?;
    Ok(Goal {
        slots: t
            .remove("slots")
            .with_context(|| format!("{}: no `slots` tensor [N,D]", path.display()))?,
        proprio: t.remove("proprio"),
    })
}

/// `--candidates`: `actions` [K,H,A], normalised.
pub fn read_candidates(path: &Path, device: &Device) -> Result<Tensor> {
    let mut t = read_input_tensors(path, &["actions"], device)?;
    t.remove("actions")
        .with_context(|| format!("{}: no `actions` tensor [K,H,A]", path.display()))
}

/// A CEM plan with the cost of its final mean.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The CEM run: the plan (its final mean), the final std and the per-iteration record.
    pub cem: CemResult,
    /// The planning cost of the returned plan (the final mean), scored once more after CEM:
    /// the public planner does not score it, so this changes nothing about the plan.
    pub cost: f64,
    /// The slot part of `cost`.
    pub slot_term: f64,
    /// The proprio part of `cost`, before its weight.
    pub proprio_term: f64,
}

/// Runs CEM over `cost`'s candidates (all of an iteration scored together, `batch` per
/// predictor call), with an optional warm start; `progress` shows a bar over the iterations.
pub fn plan(
    cost: &PlanCost,
    opts: &CemOptions,
    init_mean: Option<&[f32]>,
    batch: usize,
    progress: bool,
) -> Result<Plan> {
    crate::error::ensure!(
        opts.horizon == cost.horizon() && opts.width == cost.model.cfg.action_width(),
        "the CEM shape {} × {} differs from the cost's {} × {}",
        opts.horizon,
        opts.width,
        cost.horizon(),
        cost.model.cfg.action_width()
    );
    let device = cost.model.device().clone();
    let (bar, _shown) = crate::progress::bar(
        opts.iterations as u64,
        "{bar:40} {pos}/{len} CEM iterations {eta} {msg}",
        progress,
    );
    let shape = (opts.samples, opts.horizon, opts.width);
    let res = cem(opts, init_mean, |c| {
        let t = Tensor::from_slice(c, shape, &device)?;
        let s = cost.score(&t, batch, false)?;
        bar.inc(1);
        bar.set_message(format!(
            "best {:.4}",
            s.cost.iter().copied().fold(f64::INFINITY, f64::min)
        ));
        Ok(s.cost)
    })?;
    bar.finish_and_clear();
    let t = Tensor::from_slice(&res.mean, (1, opts.horizon, opts.width), &device)?;
    let s = cost.score(&t, 1, false)?;
    Ok(Plan {
        cost: s.cost[0],
        slot_term: s.slot_term[0],
        proprio_term: s.proprio_term[0],
        cem: res,
    })
}

/// Normalised stacked action rows back to raw units: value · std + mean per stacked dimension.
pub fn denormalise(norm: &[f32], stats: &crate::data::slots::Stats) -> Result<Vec<f32>> {
    let w = stats.mean.len();
    crate::error::ensure!(
        w > 0 && norm.len().is_multiple_of(w),
        "{} plan values are not rows of the statistics' {w} dims",
        norm.len()
    );
    Ok(norm
        .iter()
        .enumerate()
        .map(|(i, v)| v * stats.std[i % w] + stats.mean[i % w])
        .collect())
}
