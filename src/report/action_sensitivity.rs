//! The action-sensitivity report (docs/protocol.md §3.3, the paper's Table 1 and Figure 1): roll each
//! predictor out from ground-truth history under GT, zero, random and shuffled actions, score
//! cos@k against the ground-truth slots after Hungarian matching on 1 − cos, and the persistence
//! baseline; means with 95 % bootstrap intervals over trajectories.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde_json::{json, Value};

use super::plot::{line_plot_png, Series};
use super::stats::{bootstrap_mean, Estimate};
use crate::data::slots::Manifest;
use crate::eval::horizons::Horizons;
use crate::eval::rollout::{
    persistence, required_action_rows, ActionCondition, RolloutOptions, ZeroMode,
};
use crate::eval::windows::{
    choose_windows, load_checkpoints, load_windows, matched_cosine, rollout_condition, Batch,
    Checkpoint, HistoryActions, Split, Window,
};
use crate::formats::REPORT_ACTION_SENSITIVITY;
use crate::io::{save_safetensors, write_bytes_atomic, write_json_atomic};
use crate::models::ops::Precision;

pub(crate) const CONDITIONS: [&str; 4] = ["gt", "zero", "random", "shuffled"];

/// The inputs and settings of the action-sensitivity report (`ljepa report`; docs/protocol.md
/// §3.3).
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// The slots folder whose test split is scored.
    pub slots: PathBuf,
    /// The predictor files (or fine-tuning run folders, each of whose checkpoints is scored).
    pub predictors: Vec<PathBuf>,
    /// The horizons k at which cos@k is reported, in column order.
    pub horizons: Horizons,
    /// Test windows scored (at least 2: the shuffled condition pairs each with another).
    pub trajectories: usize,
    /// Seed of the window choice; the random and shuffled conditions draw from seed + 1 and + 2.
    pub seed: u64,
    /// The output folder (report.json, report.md, the plots); None: nothing is written, the
    /// report is only returned (the Python package's `report` without `out`).
    pub out: Option<PathBuf>,
    /// Predicted frames appended per predictor call; None: each predictor's T_p (the public
    /// code's rollout appends every frame of a call).
    pub stride: Option<usize>,
    /// Hungarian-reorder appended frames to the window's last frame before feeding them back (the
    /// public code: yes).
    pub reorder: bool,
    /// Which action tokens a condition replaces (the history's too, by default).
    pub history_actions: HistoryActions,
    /// What the Zero condition zeroes (raw actions, the default, or normalised ones).
    pub zero_mode: ZeroMode,
    /// Bootstrap resamples of each 95 % interval.
    pub bootstrap: usize,
    /// Windows per rollout call; the numbers do not depend on it.
    pub batch: usize,
    /// Also write every rollout and target to `rollouts.safetensors` (for independent checks).
    pub dump_rollouts: bool,
    /// Show a progress bar (on a terminal) over checkpoints × conditions × trajectories.
    pub progress: bool,
    /// Precision of the predictors' matrix products (`--dtype`).
    pub precision: Precision,
}

fn fmt_est(e: &Estimate) -> String {
    format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi)
}

/// The report as returned (and, with `out`, written).
pub struct ReportOutput {
    /// `report.json`: settings, inputs with their hashes, per-trajectory and aggregated cos@k.
    pub json: Value,
    /// `report.md`: the table of means with their 95 % intervals.
    pub markdown: String,
}

/// Per checkpoint → condition → horizon → per-trajectory cos@k.
type Values = BTreeMap<String, BTreeMap<String, BTreeMap<usize, Vec<f64>>>>;

/// The slot folder, the checkpoints and the chosen test windows, loaded.
struct Loaded {
    m: Manifest,
    cks: Vec<Checkpoint>,
    windows: Vec<Window>,
    batch: Batch,
    /// Longest horizon and longest history over the checkpoints.
    k_max: usize,
    t_h: usize,
    /// The rollout options of each checkpoint (its stride).
    ros: Vec<RolloutOptions>,
}

/// The per-trajectory scores: every checkpoint and condition, and the persistence baseline.
struct Scores {
    values: Values,
    persistence: BTreeMap<usize, Vec<f64>>,
    /// `rollouts.safetensors`'s tensors (the targets and persistence always, the rollouts
    /// with `--dump-rollouts`).
    dumps: Vec<(String, Tensor)>,
}

/// Runs the report: loads the slots and the predictors, rolls every window out under every
/// condition, scores cos@k and the persistence baseline, writes the outputs when `out` is set.
pub fn run(opts: &ReportOptions, device: &Device) -> Result<ReportOutput> {
    check_options(opts)?;
    let l = load(opts, device)?;
    let s = score(opts, &l)?;
    let (results, md_rows) = aggregate(opts, &l.cks, &s);
    let md = markdown(opts, &l, &md_rows);
    let json = report_json(opts, &l, &s, results, device);
    if let Some(out) = &opts.out {
        write_outputs(out, opts, &l.cks, &json, &md, &s.dumps)?;
    }
    Ok(ReportOutput { json, markdown: md })
}

fn check_options(opts: &ReportOptions) -> Result<()> {
    ensure!(!opts.predictors.is_empty(), "give at least one --predictor");
    ensure!(
        opts.trajectories >= 2,
        "--trajectories must be at least 2 (the shuffled condition pairs every trajectory with another)"
    );
    ensure!(
        opts.bootstrap >= 1,
        "--bootstrap must be at least 1 (resamples of the 95 % interval)"
    );
    ensure!(opts.batch >= 1, "--batch must be at least 1");
    ensure!(opts.stride != Some(0), "--stride must be at least 1");
    Ok(())
}

/// Opens the slot folder and the checkpoints, chooses the test windows that are long enough
/// for every checkpoint, and loads them.
fn load(opts: &ReportOptions, device: &Device) -> Result<Loaded> {
    let m = Manifest::open(&opts.slots)?;
    let cks = load_checkpoints(&opts.predictors, &m, device, opts.precision)?;
    if let Some(s) = opts.stride {
        for c in &cks {
            c.check_stride(s)?;
        }
    }
    let k_max = opts.horizons.max();
    let t_h = cks.iter().map(|c| c.model.cfg.history).max().unwrap();
    let ros: Vec<RolloutOptions> = cks
        .iter()
        .map(|c| RolloutOptions {
            steps: k_max,
            stride: opts.stride.unwrap_or(c.model.cfg.num_preds),
            reorder: opts.reorder,
        })
        .collect();
    let rows = cks
        .iter()
        .zip(&ros)
        .map(|(c, ro)| required_action_rows(&c.model, t_h, ro))
        .max()
        .unwrap()
        .max(t_h);
    let need = (t_h + k_max).max(rows);
    let windows = choose_windows(&m, Split::Test, need, opts.trajectories, opts.seed);
    ensure!(
        windows.len() >= 2,
        "{}: only {} test trajectories have the {need} frames a rollout of {k_max} steps from {t_h} history frames needs",
        m.path.display(),
        windows.len()
    );
    if windows.len() < opts.trajectories {
        tracing::warn!(
            asked = opts.trajectories,
            found = windows.len(),
            "fewer long-enough test trajectories than asked for"
        );
    }
    let batch = load_windows(&m, &windows, t_h, k_max, rows, device)?;
    Ok(Loaded {
        m,
        cks,
        windows,
        batch,
        k_max,
        t_h,
        ros,
    })
}

/// Rolls every checkpoint out under every condition and scores cos@k at each horizon, with
/// the persistence baseline.
fn score(opts: &ReportOptions, l: &Loaded) -> Result<Scores> {
    let (batch, cks, t_h) = (&l.batch, &l.cks, l.t_h);
    let b = l.windows.len();
    let conditions = [
        ("gt", ActionCondition::Gt),
        ("zero", ActionCondition::Zero(opts.zero_mode)),
        (
            "random",
            ActionCondition::Random {
                seed: opts.seed.wrapping_add(1),
            },
        ),
        (
            "shuffled",
            ActionCondition::Shuffled {
                seed: opts.seed.wrapping_add(2),
            },
        ),
    ];
    let mut values: Values = BTreeMap::new();
    let mut dumps: Vec<(String, Tensor)> = vec![("targets".into(), batch.targets.clone())];
    let pers = persistence(&batch.history, l.k_max)?;
    let mut pers_vals = BTreeMap::new();
    for &k in &opts.horizons {
        let tgt = batch.targets.narrow(1, k - 1, 1)?.squeeze(1)?;
        pers_vals.insert(
            k,
            matched_cosine(&tgt, &pers.narrow(1, k - 1, 1)?.squeeze(1)?)?,
        );
    }
    dumps.push(("persistence".into(), pers));
    let total = (cks.len() * conditions.len() * b) as u64;
    let template = "{bar:30} {pos}/{len} trajectory rollouts  {per_sec}  ETA {eta}  {msg}";
    let (bar, _shown) = crate::progress::bar(total, template, opts.progress);
    for (ck, ro) in cks.iter().zip(&l.ros) {
        let mut per_cond = BTreeMap::new();
        for (cname, cond) in &conditions {
            bar.set_message(format!("{} {cname}", ck.name));
            let pred = rollout_condition(
                &ck.model,
                batch,
                t_h,
                *cond,
                opts.history_actions,
                ro,
                opts.batch,
            )
            .with_context(|| format!("{}: rollout failed", ck.path.display()))?;
            let mut per_k = BTreeMap::new();
            for &k in &opts.horizons {
                let tgt = batch.targets.narrow(1, k - 1, 1)?.squeeze(1)?;
                per_k.insert(
                    k,
                    matched_cosine(&tgt, &pred.narrow(1, k - 1, 1)?.squeeze(1)?)?,
                );
            }
            per_cond.insert(cname.to_string(), per_k);
            if opts.dump_rollouts {
                dumps.push((format!("{}/{}", ck.name, cname), pred));
            }
            tracing::info!(checkpoint = %ck.name, condition = cname, "rolled out");
            bar.inc(b as u64);
        }
        values.insert(ck.name.clone(), per_cond);
    }
    bar.finish_and_clear();
    Ok(Scores {
        values,
        persistence: pers_vals,
        dumps,
    })
}

/// Means with bootstrap intervals: the `results` entries of report.json and the markdown
/// table's rows.
fn aggregate(opts: &ReportOptions, cks: &[Checkpoint], s: &Scores) -> (Vec<Value>, Vec<String>) {
    let boot = |v: &[f64], tag: u64| {
        bootstrap_mean(
            v,
            opts.bootstrap,
            opts.seed.wrapping_mul(1_000_003).wrapping_add(tag),
        )
    };
    let diff = |a: &[f64], c: &[f64]| -> Vec<f64> { a.iter().zip(c).map(|(x, y)| x - y).collect() };
    let mut results = vec![];
    let mut md_rows = vec![];
    for (ci, ck) in cks.iter().enumerate() {
        let v = &s.values[&ck.name];
        let mut row = format!(
            "| {} | {} |",
            ck.name,
            ck.step.map(|s| s.to_string()).unwrap_or_else(|| "–".into())
        );
        for (hi, &k) in opts.horizons.iter().enumerate() {
            let tag = (ci as u64) << 32 | (hi as u64) << 8;
            let gt = &v["gt"][&k];
            let est = json!({
                "gt": boot(gt, tag),
                "zero": boot(&v["zero"][&k], tag + 1),
                "random": boot(&v["random"][&k], tag + 2),
                "shuffled": boot(&v["shuffled"][&k], tag + 3),
                "delta_zero": boot(&diff(gt, &v["zero"][&k]), tag + 4),
                "delta_random": boot(&diff(gt, &v["random"][&k]), tag + 5),
                "delta_shuffled": boot(&diff(gt, &v["shuffled"][&k]), tag + 6),
                "persistence": boot(&s.persistence[&k], tag + 7),
            });
            let e = |key: &str| -> Estimate { serde_json::from_value(est[key].clone()).unwrap() };
            row += &format!(
                " {} | {} | {} | {} |",
                fmt_est(&e("gt")),
                fmt_est(&e("delta_zero")),
                fmt_est(&e("delta_random")),
                fmt_est(&e("persistence"))
            );
            results.push(json!({"checkpoint": ck.name, "horizon": k, "estimates": est}));
        }
        md_rows.push(row);
    }
    (results, md_rows)
}

/// report.md: the table, the settings, and the inputs with their hashes.
fn markdown(opts: &ReportOptions, l: &Loaded, md_rows: &[String]) -> String {
    let (m, b, t_h) = (&l.m, l.windows.len(), l.t_h);
    let mut md =
        String::from("# Action sensitivity (docs/protocol.md §3.3, the paper's Table 1)\n\n");
    md += &format!(
        "cos@k between predicted and ground-truth slots after Hungarian matching on 1 − cos; {} test trajectories, {} history frames, stride {}, reordering {}, conditions replacing {}; mean [95 % bootstrap interval, {} resamples]. Δ = GT − Zero.\n\n",
        b,
        t_h,
        opts.stride.map_or("T_p".to_string(), |s| s.to_string()),
        if opts.reorder { "on" } else { "off" },
        match opts.history_actions {
            HistoryActions::Replace => "every action token (the history's too)",
            HistoryActions::Keep => "the action tokens from the last history frame on",
        },
        opts.bootstrap
    );
    md += "| checkpoint | step |";
    let mut sep = String::from("|---|---|");
    for k in &opts.horizons {
        md += &format!(" GT k={k} | Δ k={k} | GT−Rand k={k} | Pers. k={k} |");
        sep += "---|---|---|---|";
    }
    md += &format!("\n{sep}\n{}\n", md_rows.join("\n"));
    md += &format!(
        "\nSlots: `{}` (manifest sha256 {}).\n",
        m.dir.display(),
        &m.sha256[..16]
    );
    for ck in &l.cks {
        md += &format!(
            "- `{}`: `{}` (sha256 {})\n",
            ck.name,
            ck.path.display(),
            &ck.sha256[..16]
        );
    }
    md
}

/// report.json: the settings, the inputs, the estimates and every per-trajectory score.
fn report_json(
    opts: &ReportOptions,
    l: &Loaded,
    s: &Scores,
    results: Vec<Value>,
    device: &Device,
) -> Value {
    let (m, cks, windows, b, t_h) = (&l.m, &l.cks, &l.windows, l.windows.len(), l.t_h);
    let (pers_vals, values) = (&s.persistence, &s.values);
    json!({
        "report": REPORT_ACTION_SENSITIVITY,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "horizons": opts.horizons, "trajectories_requested": opts.trajectories, "trajectories": b,
            "seed": opts.seed, "stride": opts.stride.map_or(json!("t_p"), |s| json!(s)), "reorder": opts.reorder,
            "history_actions": opts.history_actions, "bootstrap_resamples": opts.bootstrap,
            "history_frames": t_h, "conditions": CONDITIONS, "zero_mode": opts.zero_mode,
            "dtype": opts.precision.name(), "matmul_kernel": opts.precision.kernel_name(device),
            "condition_seeds": {"random": opts.seed.wrapping_add(1), "shuffled": opts.seed.wrapping_add(2)},
            "metric": "cos@k, mean over slots after Hungarian matching on 1 - cos",
            "bootstrap": "percentile, SplitMix64 stream seeded with seed*1000003 + tag (see src/report/stats.rs)",
        },
        "inputs": {
            "slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256,
            "encoder_sha256": m.raw.get("encoder_sha256"), "frameskip": m.raw.get("frameskip"),
            "action_stats": {"mean": m.action_stats.mean, "std": m.action_stats.std},
            "proprio_stats": {"mean": m.proprio_stats.mean, "std": m.proprio_stats.std},
        },
        "checkpoints": cks.iter().zip(&l.ros).map(|(c, ro)| json!({"name": c.name, "run": c.run, "stride": ro.stride, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "config": c.config})).collect::<Vec<_>>(),
        "trajectories": windows.iter().map(|w| json!({"file": w.file, "task": w.task, "demo": w.demo, "start": w.start})).collect::<Vec<_>>(),
        "results": results,
        "per_trajectory": {"persistence": pers_vals, "checkpoints": values},
    })
}

/// The output folder: report.json, report.md, the plots, and the rollouts when asked.
fn write_outputs(
    out: &Path,
    opts: &ReportOptions,
    cks: &[Checkpoint],
    json: &Value,
    md: &str,
    dumps: &[(String, Tensor)],
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    crate::io::remove_dead_temps(out);
    write_json_atomic(&out.join("report.json"), json)?;
    write_bytes_atomic(&out.join("report.md"), md.as_bytes())?;
    draw_plots(
        out,
        json,
        &cks.iter()
            .map(|c| (c.name.clone(), c.step))
            .collect::<Vec<_>>(),
        opts.horizons.as_slice(),
        several_runs(cks),
    )?;
    draw_figure1(out, json, cks, opts.horizons.as_slice())?;
    if opts.dump_rollouts {
        save_safetensors(&out.join("rollouts.safetensors"), dumps, None)?;
    }
    Ok(())
}

fn estimate(json: &Value, ck: &str, k: usize, key: &str) -> Option<Estimate> {
    json["results"]
        .as_array()?
        .iter()
        .find(|r| r["checkpoint"] == ck && r["horizon"] == k)
        .and_then(|r| serde_json::from_value(r["estimates"][key].clone()).ok())
}

/// The paper's Figure 1 across methods: Δ (GT − Zero) at the largest horizon against the training
/// step, one line per fine-tuning run given as a folder (its kept checkpoints), with the 95 %
/// intervals, scored on the report's own trajectories. Drawn when a run folder was given.
fn draw_figure1(out: &Path, json: &Value, cks: &[Checkpoint], horizons: &[usize]) -> Result<()> {
    let Some(&k) = horizons.iter().max() else {
        return Ok(());
    };
    let mut runs: Vec<&str> = vec![];
    for c in cks {
        if let Some(r) = c.run.as_deref() {
            if !runs.contains(&r) {
                runs.push(r);
            }
        }
    }
    if runs.is_empty() {
        return Ok(());
    }
    let series: Vec<Series> = runs
        .iter()
        .map(|&r| Series {
            label: r.to_string(),
            points: cks
                .iter()
                .filter(|c| c.run.as_deref() == Some(r))
                .filter_map(|c| Some((c.step? as f64, estimate(json, &c.name, k, "delta_zero")?)))
                .collect(),
        })
        .collect();
    line_plot_png(
        &out.join("figure1.png"),
        &format!("Action sensitivity at k = {k} during fine-tuning"),
        "fine-tuning step (optimiser updates)",
        &format!("Δ cos@{k} = cos(GT actions) − cos(zero actions)"),
        &series,
    )
}

/// Whether the checkpoints come from two or more run folders (their steps are then not one
/// axis: figure1.png draws one line per run instead of delta_vs_step.png).
fn several_runs(cks: &[Checkpoint]) -> bool {
    let mut runs: Vec<Option<&str>> = cks.iter().map(|c| c.run.as_deref()).collect();
    runs.sort();
    runs.dedup();
    runs.len() >= 2
}

fn draw_plots(
    out: &Path,
    json: &Value,
    cks: &[(String, Option<u64>)],
    horizons: &[usize],
    several_runs: bool,
) -> Result<()> {
    let by_k: Vec<Series> = cks
        .iter()
        .map(|(n, _)| Series {
            label: n.clone(),
            points: horizons
                .iter()
                .filter_map(|&k| Some((k as f64, estimate(json, n, k, "delta_zero")?)))
                .collect(),
        })
        .collect();
    line_plot_png(
        &out.join("delta_vs_horizon.png"),
        "Action sensitivity against horizon",
        "horizon k (predicted frames)",
        "Δ cos@k = cos(GT actions) − cos(zero actions)",
        &by_k,
    )?;
    let steps: Vec<u64> = cks.iter().filter_map(|c| c.1).collect();
    let mut distinct = steps.clone();
    distinct.sort();
    distinct.dedup();
    if !several_runs && steps.len() == cks.len() && distinct.len() >= 2 {
        let by_step: Vec<Series> = horizons
            .iter()
            .map(|&k| Series {
                label: format!("k = {k}"),
                points: cks
                    .iter()
                    .filter_map(|(n, s)| {
                        Some((s.unwrap() as f64, estimate(json, n, k, "delta_zero")?))
                    })
                    .collect(),
            })
            .collect();
        line_plot_png(
            &out.join("delta_vs_step.png"),
            "Action sensitivity during training",
            "training step (optimiser updates)",
            "Δ cos@k = cos(GT actions) − cos(zero actions)",
            &by_step,
        )?;
    }
    Ok(())
}
