//! Offline planning evaluation on extracted slots (docs/protocol.md §5, docs/planning.md §3):
//! for seeded test windows, plan toward the demo's frame one sequence ahead and score, under the
//! same public cost, the planned sequence, the demo's own actions, seeded random actions and zero
//! actions; the plan's first block against the demo's (L1 in raw units, cosine of the
//! translation part); 95 % bootstrap intervals per checkpoint.
//!
//! Window layout (one window, the plan's history of `T_h` frames from frame s0): the sequence
//! rows are those of docs/planning.md §1 — with the public history-action replacement the
//! candidate's H rows start at s0 (its first T_h rows are the history frames' action tokens),
//! with `keep` the history keeps rows s0 … s0+T_h−2 and the candidate starts at s0+T_h−1. Either
//! way the goal is frame s0 + R (R = the sequence's rows): the state after the sequence's last
//! block, which the public cost's extra prediction stands for.
//!
//! Every number is a function of the inputs and options: windows, CEM noise and random actions
//! are seeded per window, the cost is batch-independent, so `--batch` changes the speed only.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde_json::{json, Value};

use super::{plan, CemOptions, CostOptions, Goal, PlanCost, PlanHistory};
use crate::data::slots::{read_demo, Manifest};
use crate::eval::rollout::{condition_actions, ActionCondition, ActionStats, ZeroMode};
use crate::eval::windows::{
    choose_windows, load_checkpoints, Checkpoint, HistoryActions, Split, Window,
};
use crate::formats::REPORT_PLAN_OFFLINE;
use crate::io::{write_bytes_atomic, write_json_atomic};
use crate::models::ops::Precision;
use crate::report::plot::{line_plot_png_with_refs, RefLine, Series};
use crate::report::stats::{bootstrap_mean, Estimate};
use crate::util::Choice;

/// The inputs and settings of the offline planning evaluation (`ljepa plan eval`; docs/protocol.md
/// §5).
#[derive(Debug, Clone)]
pub struct OfflineOptions {
    /// The slots folder whose test split gives the windows.
    pub slots: PathBuf,
    /// The predictors to plan with (each scored on the same windows).
    pub predictors: Vec<PathBuf>,
    /// Test windows (seeded choice).
    pub windows: usize,
    /// History frames of each plan (public: 1, `world.history_size`).
    pub history_frames: usize,
    /// CEM options; `width` is taken from each predictor.
    pub cem: CemOptions,
    /// How candidates are scored (the public cost by default).
    pub cost: CostOptions,
    /// Seed of the window choice; each window's CEM noise and random actions come from (seed + 1 +
    /// window) · 0x9E3779B9, the bootstrap from seed · 1000003 + tag.
    pub seed: u64,
    /// Bootstrap resamples of each 95 % interval.
    pub bootstrap: usize,
    /// Candidates per predictor call (speed only).
    pub batch: usize,
    /// Output folder: `plan.json` and `plan.md`.
    pub out: PathBuf,
    /// Show a progress bar.
    pub progress: bool,
    /// Precision of the predictors' matrix products (the cost and CEM stay f32).
    pub dtype: Precision,
}

/// The conditions scored per window, in this order.
pub const CONDITIONS: [&str; 4] = ["planned", "demo", "random", "zero"];

/// Refuses settings the evaluation cannot run with (no predictor, zero windows, history frames,
/// bootstrap or batch, or CEM sizes `CemOptions::check` refuses).
pub fn check_options(o: &OfflineOptions) -> Result<()> {
    ensure!(!o.predictors.is_empty(), "give at least one --predictor");
    ensure!(o.windows >= 1, "--windows must be at least 1");
    ensure!(o.history_frames >= 1, "--history-frames must be at least 1");
    ensure!(o.bootstrap >= 1, "--bootstrap must be at least 1");
    ensure!(o.batch >= 1, "--batch must be at least 1");
    CemOptions {
        width: 1,
        ..o.cem.clone()
    }
    .check()?;
    Ok(())
}

/// Rows of a window's sequence.
fn sequence_rows(o: &OfflineOptions) -> usize {
    match o.cost.history_actions {
        HistoryActions::Replace => o.cem.horizon,
        HistoryActions::Keep => o.history_frames - 1 + o.cem.horizon,
    }
}

/// Per-window results of one checkpoint.
#[derive(Debug, Clone, serde::Serialize)]
struct WindowResult {
    costs: BTreeMap<&'static str, f64>,
    first_l1: f64,
    first_cos: f64,
    /// cost of candidate 0 (the CEM mean) at each iteration, then of the final mean
    trace: Vec<f64>,
}

/// The evaluation as returned (and written to `out`).
pub struct OfflineOutput {
    /// `plan.json`: settings, inputs with their hashes, per-window results and per-checkpoint
    /// intervals.
    pub json: Value,
    /// `plan.md`: the per-checkpoint table.
    pub markdown: String,
}

/// Runs the evaluation: per checkpoint and window, plans with CEM toward the demo's goal frame and
/// scores the planned, demo, random and zero sequences under the same cost.
pub fn run(o: &OfflineOptions, device: &Device) -> Result<OfflineOutput> {
    check_options(o)?;
    let m = Manifest::open(&o.slots)?;
    let cks = load_checkpoints(&o.predictors, &m, device, o.dtype)?;
    let th = o.history_frames;
    let rows = sequence_rows(o);
    ensure!(
        o.cost.history_actions == HistoryActions::Keep || o.cem.horizon >= th,
        "--horizon {} is shorter than --history-frames {th}: with the public history-action replacement the candidate's first {th} blocks are the history's action tokens",
        o.cem.horizon
    );
    for c in &cks {
        ensure!(
            c.model.cfg.history >= th,
            "{}: the predictor's window holds {} frames, --history-frames is {th}",
            c.path.display(),
            c.model.cfg.history
        );
    }
    // frames s0 .. s0 + rows (the goal) must exist
    let need = rows + 1;
    let windows = choose_windows(&m, Split::Test, need, o.windows, o.seed);
    ensure!(
        !windows.is_empty(),
        "{}: no test demo has the {need} frames a window needs (history {th}, horizon {})",
        m.path.display(),
        o.cem.horizon
    );
    let stats = ActionStats {
        mean: m.action_stats.mean.clone(),
        std: m.action_stats.std.clone(),
    };
    let total = (cks.len() * windows.len()) as u64;
    let (bar, _shown) = crate::progress::bar(
        total,
        "{bar:40} {pos}/{len} (checkpoint, window) plans {eta} {msg}",
        o.progress,
    );
    let mut results: BTreeMap<String, Vec<WindowResult>> = BTreeMap::new();
    for c in &cks {
        let mut v = vec![];
        for (wi, w) in windows.iter().enumerate() {
            bar.set_message(format!("{} {} demo {}", c.name, w.task, w.demo));
            v.push(
                window(o, c, &m, &stats, w, wi, rows, device).with_context(|| {
                    format!(
                        "{}: {} demo {} from frame {}",
                        c.path.display(),
                        w.file,
                        w.demo,
                        w.start
                    )
                })?,
            );
            bar.inc(1);
        }
        results.insert(c.name.clone(), v);
    }
    bar.finish_and_clear();
    let bseed = |tag: u64| o.seed.wrapping_mul(1_000_003).wrapping_add(tag);
    let mut est: BTreeMap<String, BTreeMap<String, Estimate>> = BTreeMap::new();
    for (ci, c) in cks.iter().enumerate() {
        let r = &results[&c.name];
        let mut e = BTreeMap::new();
        let mut metrics: Vec<(String, Vec<f64>)> = CONDITIONS
            .iter()
            .map(|k| (format!("cost_{k}"), r.iter().map(|x| x.costs[k]).collect()))
            .collect();
        metrics.push((
            "first_action_l1".into(),
            r.iter().map(|x| x.first_l1).collect(),
        ));
        metrics.push((
            "first_action_cos".into(),
            r.iter().map(|x| x.first_cos).collect(),
        ));
        metrics.push((
            "plan_below_demo".into(),
            r.iter()
                .map(|x| (x.costs["planned"] < x.costs["demo"]) as u8 as f64)
                .collect(),
        ));
        for (mi, (name, vals)) in metrics.into_iter().enumerate() {
            e.insert(
                name,
                bootstrap_mean(&vals, o.bootstrap, bseed((ci * 16 + mi) as u64)),
            );
        }
        est.insert(c.name.clone(), e);
    }
    let json = report_json(o, &m, &cks, &windows, &results, &est, device);
    let md = markdown(o, &cks, &est, windows.len());
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    crate::io::remove_dead_temps(&o.out);
    write_json_atomic(&o.out.join("plan.json"), &json)?;
    write_bytes_atomic(&o.out.join("plan.md"), md.as_bytes())?;
    convergence_plot(o, &cks, &results, &est)?;
    Ok(OfflineOutput { json, markdown: md })
}

#[allow(clippy::too_many_arguments)]
fn window(
    o: &OfflineOptions,
    c: &Checkpoint,
    m: &Manifest,
    stats: &ActionStats,
    w: &Window,
    wi: usize,
    rows: usize,
    device: &Device,
) -> Result<WindowResult> {
    let cfg = &c.model.cfg;
    let th = o.history_frames;
    let h = o.cem.horizon;
    let task = m.task(&w.file)?;
    let d = read_demo(m, task, w.demo, device)?;
    let s0 = w.start;
    let acts = m.action_stats.normalise(&d.actions.narrow(0, s0, rows)?)?;
    let prop = m.proprio_stats.normalise(&d.proprio)?;
    let history = PlanHistory {
        slots: d.slots.narrow(0, s0, th)?,
        actions: Some(acts.narrow(0, 0, th.min(rows))?),
        proprio: cfg.proprio.then(|| prop.narrow(0, s0, th)).transpose()?,
    };
    let goal = Goal {
        slots: d.slots.get(s0 + rows)?,
        proprio: cfg.proprio.then(|| prop.get(s0 + rows)).transpose()?,
    };
    let cost = PlanCost::new(&c.model, &history, &goal, h, o.cost)?;
    // the demo's own candidate: the sequence's last H rows
    let demo = acts.narrow(0, rows - h, h)?.unsqueeze(0)?;
    let a_dim = cfg.action_dim;
    let gripper = (a_dim == 7).then_some(6);
    // per-window seeds, so a window's numbers do not depend on which others are evaluated
    let wseed = o.seed.wrapping_add(1 + wi as u64).wrapping_mul(0x9E37_79B9);
    let random = condition_actions(
        &demo,
        ActionCondition::Random { seed: wseed },
        0,
        stats,
        a_dim,
        gripper,
    )?;
    let zero = condition_actions(
        &demo,
        ActionCondition::Zero(ZeroMode::Raw),
        0,
        stats,
        a_dim,
        gripper,
    )?;
    let copts = CemOptions {
        width: cfg.action_width(),
        seed: wseed,
        ..o.cem.clone()
    };
    let p = plan(&cost, &copts, None, o.batch, false)?;
    let planned = Tensor::from_slice(&p.cem.mean, (1, h, copts.width), device)?;
    let all = Tensor::cat(&[&planned, &demo, &random, &zero], 0)?;
    let s = cost.score(&all, o.batch, false)?;
    let costs: BTreeMap<&'static str, f64> = CONDITIONS
        .iter()
        .copied()
        .zip(s.cost.iter().copied())
        .collect();
    // the first block in raw units
    let raw = |t: &Tensor| -> Result<Vec<f32>> {
        super::denormalise(&t.get(0)?.get(0)?.to_vec1::<f32>()?, &m.action_stats)
    };
    let (rp, rd) = (raw(&planned)?, raw(&demo)?);
    let first_l1 = rp
        .iter()
        .zip(&rd)
        .map(|(a, b)| (a - b).abs() as f64)
        .sum::<f64>()
        / rp.len() as f64;
    // translation part: the first min(3, action_dim) raw dims of every stacked step
    let tr = |v: &[f32]| -> Vec<f64> {
        v.chunks(a_dim)
            .flat_map(|s| s[..a_dim.min(3)].iter().map(|&x| x as f64))
            .collect()
    };
    let (tp, td) = (tr(&rp), tr(&rd));
    let dot: f64 = tp.iter().zip(&td).map(|(a, b)| a * b).sum();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    let first_cos = dot / (norm(&tp) * norm(&td));
    let mut trace: Vec<f64> = p.cem.iterations.iter().map(|i| i.mean_cost).collect();
    trace.push(p.cost);
    Ok(WindowResult {
        costs,
        first_l1,
        first_cos,
        trace,
    })
}

fn report_json(
    o: &OfflineOptions,
    m: &Manifest,
    cks: &[Checkpoint],
    windows: &[Window],
    results: &BTreeMap<String, Vec<WindowResult>>,
    est: &BTreeMap<String, BTreeMap<String, Estimate>>,
    device: &Device,
) -> Value {
    let rows = sequence_rows(o);
    json!({
        "report": REPORT_PLAN_OFFLINE,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "windows_requested": o.windows, "windows": windows.len(), "history_frames": o.history_frames,
            "sequence_rows": rows, "goal": "frame start + sequence_rows (the state after the sequence's last block)",
            "cem": o.cem, "cost": o.cost, "seed": o.seed, "bootstrap_resamples": o.bootstrap,
            "dtype": o.dtype.name(), "matmul_kernel": o.dtype.kernel_name(device),
            "window_seed": "(seed + 1 + window index) * 0x9E3779B9 (wrapping): the CEM noise and the random actions of that window",
            "random": "raw uniform in [-1, 1] per dim, the gripper (raw index 6 when action_dim = 7) ±1, normalised (docs/protocol.md §3.2)",
            "zero": "raw zeros, normalised",
            "first_action_l1": "mean |plan − demo| over the first block's raw stacked dims",
            "first_action_cos": "cosine of the first block's translation part (raw dims 0..min(3, action_dim) of each stacked step)",
            "bootstrap": "percentile, SplitMix64 seeded with seed*1000003 + checkpoint*16 + metric (src/report/stats.rs)",
        },
        "inputs": {"slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256, "encoder_sha256": m.raw.get("encoder_sha256")},
        "checkpoints": cks.iter().map(|c| json!({"name": c.name, "run": c.run, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "config": c.config})).collect::<Vec<_>>(),
        "windows": windows.iter().map(|w| json!({"file": w.file, "task": w.task, "demo": w.demo, "start": w.start})).collect::<Vec<_>>(),
        "estimates": est,
        "per_window": results,
    })
}

fn fmt(e: &Estimate) -> String {
    format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi)
}

fn markdown(
    o: &OfflineOptions,
    cks: &[Checkpoint],
    est: &BTreeMap<String, BTreeMap<String, Estimate>>,
    n: usize,
) -> String {
    let mut md = format!(
        "# Offline planning on extracted slots\n\n{n} test windows; CEM {} samples × {} iterations, {} elites, horizon {}, init std {}; history {} frame(s); cost {} on the {} frame, history actions {:?}. Means with 95 % bootstrap intervals.\n\n| checkpoint | planned | demo actions | random | zero | plan < demo | first-action L1 (raw) | first-action cos (translation) |\n|---|---|---|---|---|---|---|---|\n",
        o.cem.samples, o.cem.iterations, o.cem.elites, o.cem.horizon, o.cem.init_std, o.history_frames,
        o.cost.distance.name(), o.cost.cost_frame.name(), o.cost.history_actions
    );
    for c in cks {
        let e = &est[&c.name];
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.name,
            fmt(&e["cost_planned"]),
            fmt(&e["cost_demo"]),
            fmt(&e["cost_random"]),
            fmt(&e["cost_zero"]),
            fmt(&e["plan_below_demo"]),
            fmt(&e["first_action_l1"]),
            fmt(&e["first_action_cos"]),
        ));
    }
    md
}

/// plan_convergence.png: the cost of the CEM mean against the iteration (the last point is the
/// returned plan), one line per checkpoint with intervals over windows; the demo actions' mean
/// cost of each checkpoint as a dashed reference line.
fn convergence_plot(
    o: &OfflineOptions,
    cks: &[Checkpoint],
    results: &BTreeMap<String, Vec<WindowResult>>,
    est: &BTreeMap<String, BTreeMap<String, Estimate>>,
) -> Result<()> {
    let series: Vec<Series> = cks
        .iter()
        .enumerate()
        .map(|(ci, c)| {
            let r = &results[&c.name];
            let len = r[0].trace.len();
            Series {
                label: c.name.clone(),
                points: (0..len)
                    .map(|i| {
                        let v: Vec<f64> = r.iter().map(|x| x.trace[i]).collect();
                        let seed = o
                            .seed
                            .wrapping_mul(7_919)
                            .wrapping_add((ci * 1000 + i) as u64);
                        (i as f64, bootstrap_mean(&v, o.bootstrap, seed))
                    })
                    .collect(),
            }
        })
        .collect();
    let refs: Vec<RefLine> = cks
        .iter()
        .map(|c| {
            let y = est[&c.name]["cost_demo"].mean;
            RefLine {
                label: Some(format!("{}: demo actions ({y:.3})", c.name)),
                y,
            }
        })
        .collect();
    line_plot_png_with_refs(
        &o.out.join("plan_convergence.png"),
        "Planning cost of the CEM mean",
        "CEM iteration (last: the returned plan)",
        "planning cost",
        &series,
        &refs,
    )
}
