//! The action-sensitivity report (docs/protocol.md §3.3, the paper's Table 1 and Figure 1): roll each
//! predictor out from ground-truth history under GT, zero, random and shuffled actions, score
//! cos@k against the ground-truth slots after Hungarian matching on 1 − cos, and the persistence
//! baseline; means with 95 % bootstrap intervals over trajectories.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use super::dataset::{read_demo, Manifest};
use super::plot::{line_plot_png, Series};
use super::stats::{bootstrap_mean, Estimate};
use crate::checkpoint::{LjepaFile, KEY_SOURCE};
use crate::eval::hungarian::{linear_sum_assignment, slot_cost, SlotCost};
use crate::eval::rollout::{
    condition_actions, persistence, required_action_rows, rollout, ActionCondition, ActionStats,
    Actions, RolloutOptions,
};
use crate::models::cjepa::Cjepa;
use crate::util::{save_safetensors, sha256_file, write_bytes_atomic};

pub const CONDITIONS: [&str; 4] = ["gt", "zero", "random", "shuffled"];

#[derive(Debug, Clone)]
pub struct ReportOptions {
    pub slots: PathBuf,
    pub predictors: Vec<PathBuf>,
    pub horizons: Vec<usize>,
    pub trajectories: usize,
    pub seed: u64,
    pub out: PathBuf,
    pub stride: usize,
    pub reorder: bool,
    pub bootstrap: usize,
    pub batch: usize,
    /// Also write every rollout and target to `rollouts.safetensors` (for independent checks).
    pub dump_rollouts: bool,
    /// Show a progress bar (on a terminal) over checkpoints × conditions × trajectories.
    pub progress: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

/// A test trajectory window: history frames start .. start + T_h, targets after them.
#[derive(Debug, Clone)]
pub struct Window {
    pub task: String,
    pub demo: usize,
    pub start: usize,
}

pub struct Checkpoint {
    pub name: String,
    pub path: PathBuf,
    pub sha256: String,
    pub step: Option<u64>,
    pub model: Cjepa,
    pub config: Value,
}

fn checkpoint_step(file: &LjepaFile) -> Option<u64> {
    // fine-tuned checkpoints record their step in `ljepa.train`; exports may carry the source's
    let from = |key: &str, field: &str| -> Option<u64> {
        let v: Value = serde_json::from_str(file.metadata.get(key)?).ok()?;
        v.get(field)?.as_u64()
    };
    from("ljepa.train", "step")
        .or_else(|| from(KEY_SOURCE, "global_step"))
        .or_else(|| from(KEY_SOURCE, "step"))
}

pub fn load_checkpoints(
    paths: &[PathBuf],
    m: &Manifest,
    device: &Device,
) -> Result<Vec<Checkpoint>> {
    let mut out: Vec<Checkpoint> = vec![];
    for path in paths {
        let p = path.display();
        let file = LjepaFile::open_kind(path, crate::checkpoint::kind::CJEPA_PREDICTOR, device)?;
        let model = Cjepa::from_file(&file, device)?;
        let c = &model.cfg;
        ensure!(
            c.slot_dim == m.slot_dim && c.num_slots == m.num_slots,
            "{p}: the predictor takes {} slots of {}, but {} holds {} slots of {} (slots from another encoder?)",
            c.num_slots, c.slot_dim, m.path.display(), m.num_slots, m.slot_dim
        );
        if c.has_action() {
            ensure!(
                c.action_width() == m.action_dim,
                "{p}: the predictor's action token takes {} values ({} × {}), the slots' stacked actions have {} (another frameskip?)",
                c.action_width(), c.action_dim, c.action_block, m.action_dim
            );
        }
        if c.proprio {
            ensure!(
                c.proprio_dim == m.proprio_dim,
                "{p}: the predictor takes proprio of {} dims, the slots carry {}",
                c.proprio_dim,
                m.proprio_dim
            );
        }
        let mut name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "predictor".into());
        // a fine-tuning run folder holds `checkpoint.safetensors`: the run's name says more
        if name == "checkpoint" {
            if let Some(run) = path.parent().and_then(|p| p.file_name()) {
                name = run.to_string_lossy().into_owned();
            }
        }
        if out.iter().any(|o| o.name == name) {
            name = format!("{name}#{}", out.len() + 1);
        }
        out.push(Checkpoint {
            name,
            sha256: sha256_file(path)?,
            step: checkpoint_step(&file),
            config: file.config.clone(),
            path: path.clone(),
            model,
        });
    }
    Ok(out)
}

/// Seeded choice of test windows: every test demo long enough for `need` frames, shuffled, the
/// first `n` kept (then sorted by task and demo), each with a seeded start.
pub fn choose_windows(m: &Manifest, split: Split, need: usize, n: usize, seed: u64) -> Vec<Window> {
    let mut cands = vec![];
    for t in &m.tasks {
        let demos = match split {
            Split::Train => &t.train,
            Split::Test => &t.test,
        };
        for &d in demos {
            if let Some(&(_, frames)) = t.frames.iter().find(|(i, _)| *i == d) {
                if frames >= need {
                    cands.push((t.task.clone(), d, frames));
                }
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    cands.shuffle(&mut rng);
    cands.truncate(n);
    cands.sort();
    cands
        .into_iter()
        .map(|(task, demo, frames)| Window {
            start: rng.random_range(0..=frames - need),
            task,
            demo,
        })
        .collect()
}

/// Per-trajectory cos@k after Hungarian matching on 1 − cos: target [B,N,D], prediction [B,N,D].
pub fn matched_cosine(target: &Tensor, pred: &Tensor) -> Result<Vec<f64>> {
    let cost = slot_cost(target, pred, SlotCost::Cosine)?
        .to_dtype(DType::F64)?
        .to_vec3::<f64>()?;
    cost.iter()
        .map(|c| {
            let n = c.len();
            let flat: Vec<f64> = c.iter().flatten().copied().collect();
            let pairs = linear_sum_assignment(&flat, n, n)?;
            Ok(pairs
                .iter()
                .map(|&(i, j)| 1.0 - flat[i * n + j])
                .sum::<f64>()
                / n as f64)
        })
        .collect()
}

/// Rolls one predictor out over every window under one action condition, `chunk` windows per
/// call: [B,k,N,D]. Predictors with a shorter history see the last frames of the window.
pub fn rollout_condition(
    model: &Cjepa,
    batch: &Batch,
    t_h: usize,
    cond: ActionCondition,
    ro: &RolloutOptions,
    chunk: usize,
) -> Result<Tensor> {
    let mcfg = &model.cfg;
    let b = batch.history.dim(0)?;
    let stats = &batch.action_stats;
    let mut preds = vec![];
    for start in (0..b).step_by(chunk.max(1)) {
        let len = chunk.max(1).min(b - start);
        let th_m = mcfg.history.min(t_h);
        let hist = batch
            .history
            .narrow(0, start, len)?
            .narrow(1, t_h - th_m, th_m)?;
        let acts_all = batch.actions.narrow(0, start, len)?;
        let acts_all = acts_all.narrow(1, t_h - th_m, acts_all.dim(1)? - (t_h - th_m))?;
        let acts = if mcfg.has_action() {
            // LIBERO's raw action is xyz, rotation, gripper: the gripper (index 6) is ±1; the
            // shuffled condition draws its partner among this chunk's trajectories
            let gripper = (mcfg.action_dim == 7).then_some(6);
            Some(condition_actions(
                &acts_all,
                cond,
                th_m - 1,
                stats,
                mcfg.action_dim,
                gripper,
            )?)
        } else {
            None
        };
        let prop = batch
            .proprio
            .narrow(0, start, len)?
            .narrow(1, t_h - th_m, th_m)?;
        let out = rollout(
            model,
            &hist,
            acts.as_ref().map(Actions::Raw),
            mcfg.proprio.then_some(&prop),
            ro,
        )?;
        preds.push(out.slots);
    }
    Ok(Tensor::cat(&preds, 0)?)
}

pub struct Batch {
    pub history: Tensor,
    pub actions: Tensor,
    pub proprio: Tensor,
    pub targets: Tensor,
    pub action_stats: ActionStats,
}

/// Everything the windows need, stacked: history slots [B,T_h,N,D], normalised actions
/// [B,rows,A] and proprio [B,T_h,P] from the window start, target slots [B,K,N,D].
pub fn load_windows(
    m: &Manifest,
    windows: &[Window],
    t_h: usize,
    k: usize,
    rows: usize,
    device: &Device,
) -> Result<Batch> {
    let (mut hs, mut acts, mut props, mut tgts) = (vec![], vec![], vec![], vec![]);
    for w in windows {
        let task = m
            .tasks
            .iter()
            .find(|t| t.task == w.task)
            .expect("window from the manifest");
        let d = read_demo(m, task, w.demo, device)?;
        let avail = d.actions.dim(0)?.saturating_sub(w.start);
        ensure!(
            avail >= rows,
            "{}: demo_{} has {} action rows from frame {}, {rows} needed",
            task.output_file.display(),
            w.demo,
            avail,
            w.start
        );
        hs.push(d.slots.narrow(0, w.start, t_h)?);
        tgts.push(d.slots.narrow(0, w.start + t_h, k)?);
        acts.push(
            m.action_stats
                .normalise(&d.actions.narrow(0, w.start, rows)?)?,
        );
        props.push(
            m.proprio_stats
                .normalise(&d.proprio.narrow(0, w.start, t_h)?)?,
        );
    }
    Ok(Batch {
        history: Tensor::stack(&hs, 0)?,
        actions: Tensor::stack(&acts, 0)?,
        proprio: Tensor::stack(&props, 0)?,
        targets: Tensor::stack(&tgts, 0)?,
        action_stats: ActionStats {
            mean: m.action_stats.mean.clone(),
            std: m.action_stats.std.clone(),
        },
    })
}

fn fmt_est(e: &Estimate) -> String {
    format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi)
}

pub struct ReportOutput {
    pub json: Value,
    pub markdown: String,
}

pub fn run(opts: &ReportOptions, device: &Device) -> Result<ReportOutput> {
    ensure!(!opts.predictors.is_empty(), "give at least one --predictor");
    ensure!(
        !opts.horizons.is_empty() && opts.horizons.iter().all(|&k| k >= 1),
        "horizons must be ≥ 1"
    );
    let m = Manifest::open(&opts.slots)?;
    let cks = load_checkpoints(&opts.predictors, &m, device)?;
    let k_max = *opts.horizons.iter().max().unwrap();
    let t_h = cks.iter().map(|c| c.model.cfg.history).max().unwrap();
    let ro = RolloutOptions {
        steps: k_max,
        stride: opts.stride,
        reorder: opts.reorder,
    };
    let rows = cks
        .iter()
        .map(|c| required_action_rows(&c.model, t_h, &ro))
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
    let b = windows.len();
    let conditions = [
        ("gt", ActionCondition::Gt),
        ("zero", ActionCondition::Zero),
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
    // per checkpoint → condition → horizon → per-trajectory cos@k
    let mut values: BTreeMap<String, BTreeMap<String, BTreeMap<usize, Vec<f64>>>> = BTreeMap::new();
    let mut dumps: Vec<(String, Tensor)> = vec![("targets".into(), batch.targets.clone())];
    let pers = persistence(&batch.history, k_max)?;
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
    for ck in &cks {
        let mut per_cond = BTreeMap::new();
        for (cname, cond) in &conditions {
            bar.set_message(format!("{} {cname}", ck.name));
            let pred = rollout_condition(&ck.model, &batch, t_h, *cond, &ro, opts.batch)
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
    // aggregate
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
        let v = &values[&ck.name];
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
                "persistence": boot(&pers_vals[&k], tag + 7),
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
    let mut md = String::from("# Action sensitivity (PROTOCOL §3.3, the paper's Table 1)\n\n");
    md += &format!(
        "cos@k between predicted and ground-truth slots after Hungarian matching on 1 − cos; {} test trajectories, {} history frames, stride {}, reordering {}; mean [95 % bootstrap interval, {} resamples]. Δ = GT − Zero.\n\n",
        b, t_h, opts.stride, if opts.reorder { "on" } else { "off" }, opts.bootstrap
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
    for ck in &cks {
        md += &format!(
            "- `{}`: `{}` (sha256 {})\n",
            ck.name,
            ck.path.display(),
            &ck.sha256[..16]
        );
    }
    let json = json!({
        "report": "action_sensitivity",
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "horizons": opts.horizons, "trajectories_requested": opts.trajectories, "trajectories": b,
            "seed": opts.seed, "stride": opts.stride, "reorder": opts.reorder, "bootstrap_resamples": opts.bootstrap,
            "history_frames": t_h, "conditions": CONDITIONS,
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
        "checkpoints": cks.iter().map(|c| json!({"name": c.name, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "config": c.config})).collect::<Vec<_>>(),
        "trajectories": windows.iter().map(|w| json!({"task": w.task, "demo": w.demo, "start": w.start})).collect::<Vec<_>>(),
        "results": results,
        "per_trajectory": {"persistence": pers_vals, "checkpoints": values},
    });
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("{}: cannot create", opts.out.display()))?;
    let mut text = serde_json::to_string_pretty(&json)?;
    text.push('\n');
    write_bytes_atomic(&opts.out.join("report.json"), text.as_bytes())?;
    write_bytes_atomic(&opts.out.join("report.md"), md.as_bytes())?;
    draw_plots(
        &opts.out,
        &json,
        &cks.iter()
            .map(|c| (c.name.clone(), c.step))
            .collect::<Vec<_>>(),
        &opts.horizons,
    )?;
    if opts.dump_rollouts {
        save_safetensors(&opts.out.join("rollouts.safetensors"), &dumps, None)?;
    }
    Ok(ReportOutput { json, markdown: md })
}

fn estimate(json: &Value, ck: &str, k: usize, key: &str) -> Option<Estimate> {
    json["results"]
        .as_array()?
        .iter()
        .find(|r| r["checkpoint"] == ck && r["horizon"] == k)
        .and_then(|r| serde_json::from_value(r["estimates"][key].clone()).ok())
}

fn draw_plots(
    out: &Path,
    json: &Value,
    cks: &[(String, Option<u64>)],
    horizons: &[usize],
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
        "GT - Zero gap against horizon",
        "horizon k (predicted frames)",
        "delta cos@k (GT - Zero)",
        &by_k,
    )?;
    let steps: Vec<u64> = cks.iter().filter_map(|c| c.1).collect();
    let mut distinct = steps.clone();
    distinct.sort();
    distinct.dedup();
    if steps.len() == cks.len() && distinct.len() >= 2 {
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
            "GT - Zero gap during training",
            "training step",
            "delta cos@k (GT - Zero)",
            &by_step,
        )?;
    }
    Ok(())
}
