//! The horizon sweep (docs/protocol.md §3.4, the paper's Figure 3): for each test trajectory and
//! observed fraction f, the first `round(f T)` frames are ground truth and the rest is rolled
//! out by the predictor under the ground-truth actions (the rollout engine of
//! docs/protocol.md §3.1, its defaults as `report`'s); the mixed trajectory, resampled to the
//! head's frames, goes to the frozen task-match head; accuracy per (checkpoint, f) with 95 %
//! bootstrap intervals, beside the ground-truth-slot upper bound and chance (25 %).
//!
//! The rollout starts from the last T_h observed frames (T_h: the predictor's history), so every
//! trajectory needs `round(f T) ≥ T_h` at the smallest fraction; a shorter one is an error naming
//! it (rather than a silently smaller set, which would make the fractions incomparable).
//! Results do not depend on `--batch`: the rollouts and the head are batch-invariant, and
//! nothing is drawn per chunk.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use super::benchmark::{
    instruction_pool, is_correct, resample, resample_slots, trajectories, Trajectory, CHOICES,
};
use super::head::TaskHead;
use super::train::fixed_choices;
use crate::data::slots::{read_demo, Manifest};
use crate::eval::rollout::{required_action_rows, ActionCondition, RolloutOptions};
use crate::eval::windows::{
    load_checkpoints, load_windows, rollout_condition, Checkpoint, HistoryActions, Split, Window,
};
use crate::formats::REPORT_HORIZON_SWEEP;
use crate::io::{save_safetensors, write_bytes_atomic, write_json_atomic};
use crate::models::ops::Precision;
use crate::report::plot::{line_plot_png_with_refs, RefLine, Series};
use crate::report::stats::{bootstrap_mean, Estimate};

/// The inputs and settings of the horizon sweep (`ljepa sweep`; docs/protocol.md §3.4).
#[derive(Debug, Clone)]
pub struct SweepOptions {
    /// The slots folder whose test split is swept.
    pub slots: PathBuf,
    /// The frozen task-match head (an `aloe_head` file trained by `ljepa aloe train`).
    pub aloe: PathBuf,
    /// The predictors that roll out the unobserved frames.
    pub predictors: Vec<PathBuf>,
    /// Observed fractions, each in (0, 1).
    pub fractions: Vec<f64>,
    /// Most test trajectories, a seeded choice (all of them when the split has fewer).
    pub trajectories: usize,
    /// Seed of the trajectory choice; each trajectory's four choices draw from seed + 1, the
    /// bootstrap from seed · 1000003 + tag.
    pub seed: u64,
    /// Bootstrap resamples of each 95 % interval.
    pub bootstrap: usize,
    /// Predicted frames appended per call; None: each predictor's T_p.
    pub stride: Option<usize>,
    /// Which action tokens the ground-truth condition replaces, as in `report`.
    pub history_actions: HistoryActions,
    /// Hungarian-reorder appended frames before feeding them back, as in `report`.
    pub reorder: bool,
    /// Trajectories per predictor call and per head forward (speed only).
    pub batch: usize,
    /// Output folder: `sweep.json`, `sweep.md`, `figure3.png` (and `sweep_inputs.safetensors` with
    /// `dump`).
    pub out: PathBuf,
    /// Also write every head input to `sweep_inputs.safetensors` (for independent checks).
    pub dump: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Precision of the predictors' matrix products (`--dtype`); the head runs in f32 either way
    /// (it has no bf16 path).
    pub precision: Precision,
}

/// The sweep as returned (and written to `out`).
pub struct SweepOutput {
    /// `sweep.json`: settings, inputs with their hashes, accuracy per (checkpoint, fraction) with
    /// intervals, the ground-truth bound and chance.
    pub json: Value,
    /// `sweep.md`: the accuracy table.
    pub markdown: String,
}

/// Observed frames of a `t`-frame trajectory at fraction `f` (round half away from zero).
pub(crate) fn observed_frames(t: usize, f: f64) -> usize {
    ((f * t as f64).round() as usize).min(t)
}

/// Refuses settings the sweep cannot run with (no predictor, fractions outside (0, 1) or repeated,
/// zero trajectories, bootstrap, batch or stride); messages name the flags.
pub fn check_options(o: &SweepOptions) -> Result<()> {
    ensure!(!o.predictors.is_empty(), "give at least one --predictor");
    ensure!(
        !o.fractions.is_empty(),
        "--fractions must list at least one fraction"
    );
    for &f in &o.fractions {
        ensure!(
            f.is_finite() && f > 0.0 && f < 1.0,
            "--fractions: {f} is not inside (0, 1) (the observed share of each trajectory)"
        );
    }
    let mut sorted = o.fractions.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    sorted.dedup();
    ensure!(
        sorted.len() == o.fractions.len(),
        "--fractions lists a fraction twice"
    );
    ensure!(o.trajectories >= 1, "--trajectories must be at least 1");
    ensure!(
        o.bootstrap >= 1,
        "--bootstrap must be at least 1 (resamples of the 95 % interval)"
    );
    ensure!(o.batch >= 1, "--batch must be at least 1");
    ensure!(o.stride != Some(0), "--stride must be at least 1");
    Ok(())
}

/// The seeded test trajectories: every test demo, shuffled, the first `n` kept, then in
/// manifest order.
fn choose(m: &Manifest, n: usize, seed: u64) -> Result<Vec<Trajectory>> {
    let all = trajectories(m, Split::Test)?;
    ensure!(
        !all.is_empty(),
        "{}: the test split has no trajectories",
        m.path.display()
    );
    let mut order: Vec<usize> = (0..all.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    order.truncate(n);
    order.sort();
    Ok(order.into_iter().map(|i| all[i].clone()).collect())
}

/// Runs the sweep: rolls each chosen trajectory out from each observed fraction, scores the head's
/// accuracy on the mixed trajectories and on the ground truth, and writes the outputs.
pub fn run(o: &SweepOptions, device: &Device) -> Result<SweepOutput> {
    check_options(o)?;
    let m = Manifest::open(&o.slots)?;
    let head = TaskHead::load(&o.aloe, device)?;
    head.check_slots(&m)?;
    let cks = load_checkpoints(&o.predictors, &m, device, o.precision)?;
    for c in &cks {
        if let Some(s) = o.stride {
            c.check_stride(s)?;
        }
        ensure!(
            head.model.cfg.slot_l2norm || !c.model.cfg.slot_l2norm,
            "{}: predicts L2-normalised slots, but the head {} reads raw slots (train it with --slot-l2norm)",
            c.path.display(),
            o.aloe.display()
        );
    }
    let pool = instruction_pool(&m)?;
    let trajs = choose(&m, o.trajectories, o.seed)?;
    let choices = fixed_choices(&trajs, &pool, o.seed.wrapping_add(1))?;
    // every question fits the head before anything runs
    for ch in &choices {
        for t in &ch.texts {
            head.vocab
                .encode(t, head.model.cfg.choice_len)
                .with_context(|| format!("{}", o.aloe.display()))?;
        }
    }
    let min_f = o.fractions.iter().copied().fold(f64::MAX, f64::min);
    for c in &cks {
        let t_h = c.model.cfg.history;
        for t in &trajs {
            let seen = observed_frames(t.frames, min_f);
            ensure!(
                seen >= t_h,
                "{} demo {}: {} frames, so fraction {min_f} observes {seen}, fewer than the {t_h} history frames {} needs; raise the smallest fraction or leave such trajectories out",
                t.file,
                t.demo,
                t.frames,
                c.path.display()
            );
        }
    }
    let frames = head.model.cfg.frames;
    let gt: Vec<Tensor> = trajs
        .iter()
        .map(|t| Ok(read_demo(&m, m.task(&t.file)?, t.demo, device)?.slots))
        .collect::<Result<_>>()?;

    let total = (cks.len() * o.fractions.len() + 1) as u64;
    let (bar, _shown) = crate::progress::bar(
        total,
        "{bar:40} {pos}/{len} (checkpoint, fraction) {eta} {msg}",
        o.progress,
    );
    let mut dumps: Vec<(String, Tensor)> = vec![];
    // the ground-truth bound: whole trajectories
    let full: Vec<Tensor> = gt
        .iter()
        .map(|s| resample_slots(s, frames))
        .collect::<Result<_>>()?;
    let full = Tensor::stack(&full, 0)?;
    let gt_logits = head.logits(&full, &choices, o.batch)?;
    if o.dump {
        dumps.push(("gt".to_string(), full));
    }
    bar.inc(1);
    let mut logits: BTreeMap<String, BTreeMap<String, Vec<Vec<f32>>>> = BTreeMap::new();
    for c in &cks {
        let mut by_f = BTreeMap::new();
        for &f in &o.fractions {
            bar.set_message(format!("{} f = {f}", c.name));
            let mixed = mixed_trajectories(o, c, &m, &trajs, &gt, f, device)?;
            let inputs: Vec<Tensor> = mixed
                .iter()
                .map(|s| resample_slots(s, frames))
                .collect::<Result<_>>()?;
            let inputs = Tensor::stack(&inputs, 0)?;
            by_f.insert(fkey(f), head.logits(&inputs, &choices, o.batch)?);
            if o.dump {
                dumps.push((format!("{}/{}", c.name, fkey(f)), inputs));
            }
            bar.inc(1);
        }
        logits.insert(c.name.clone(), by_f);
    }
    bar.finish_and_clear();

    let correct = |l: &[Vec<f32>]| -> Vec<f64> {
        l.iter()
            .zip(&choices)
            .map(|(l, c)| if is_correct(l, c.answer) { 1.0 } else { 0.0 })
            .collect()
    };
    let bseed = |tag: u64| o.seed.wrapping_mul(1_000_003).wrapping_add(tag);
    let gt_est = bootstrap_mean(&correct(&gt_logits), o.bootstrap, bseed(0));
    let mut results = vec![];
    let mut est: BTreeMap<(String, String), Estimate> = BTreeMap::new();
    for (ci, c) in cks.iter().enumerate() {
        for (fi, &f) in o.fractions.iter().enumerate() {
            let v = correct(&logits[&c.name][&fkey(f)]);
            let e = bootstrap_mean(
                &v,
                o.bootstrap,
                bseed(1 + (ci * o.fractions.len() + fi) as u64),
            );
            est.insert((c.name.clone(), fkey(f)), e);
            results.push(json!({"checkpoint": c.name, "fraction": f, "predicted_percent": predicted_percent(f), "accuracy": e}));
        }
    }
    let json = sweep_json(
        o, &m, &head, &cks, &trajs, &choices, &gt_logits, &logits, gt_est, results,
    );
    let md = markdown(o, &cks, &est, gt_est, trajs.len());
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    crate::io::remove_dead_temps(&o.out);
    write_json_atomic(&o.out.join("sweep.json"), &json)?;
    write_bytes_atomic(&o.out.join("sweep.md"), md.as_bytes())?;
    figure3(o, &cks, &est, gt_est)?;
    if o.dump {
        save_safetensors(&o.out.join("sweep_inputs.safetensors"), &dumps, None)?;
    }
    Ok(SweepOutput { json, markdown: md })
}

/// `0.9` → "0.9": the fraction as its shortest decimal, the key of every map.
fn fkey(f: f64) -> String {
    format!("{f}")
}

/// The x axis of Figure 3: the share of each trajectory that is predicted, in percent.
fn predicted_percent(f: f64) -> f64 {
    ((1.0 - f) * 1000.0).round() / 10.0
}

/// Every trajectory's ground-truth frames `0..round(f T)` followed by the predictor's rollout
/// of the rest under the ground-truth actions: [T,N,D] each. Trajectories with the same number
/// of frames to predict are rolled out together.
fn mixed_trajectories(
    o: &SweepOptions,
    c: &Checkpoint,
    m: &Manifest,
    trajs: &[Trajectory],
    gt: &[Tensor],
    f: f64,
    device: &Device,
) -> Result<Vec<Tensor>> {
    let t_h = c.model.cfg.history;
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, t) in trajs.iter().enumerate() {
        groups
            .entry(t.frames - observed_frames(t.frames, f))
            .or_default()
            .push(i);
    }
    let mut out: Vec<Option<Tensor>> = vec![None; trajs.len()];
    for (k, ids) in groups {
        if k == 0 {
            for i in ids {
                out[i] = Some(gt[i].clone());
            }
            continue;
        }
        let ro = RolloutOptions {
            steps: k,
            stride: o.stride.unwrap_or(c.model.cfg.num_preds),
            reorder: o.reorder,
        };
        let windows: Vec<Window> = ids
            .iter()
            .map(|&i| Window {
                file: trajs[i].file.clone(),
                task: trajs[i].task.clone(),
                demo: trajs[i].demo,
                start: observed_frames(trajs[i].frames, f) - t_h,
            })
            .collect();
        let rows = required_action_rows(&c.model, t_h, &ro);
        // without FAC the rollout reads the actions up to the trajectory's last frame; with FAC
        // every call also reads T_p future action rows, which run past the end of a demo
        for (w, &i) in windows.iter().zip(&ids) {
            let avail = trajs[i].frames - w.start;
            ensure!(
                rows <= avail,
                "{}: predicting the last {k} frames of {} demo {} from frame {} needs {rows} action rows (future action conditioning reads T_p rows ahead), the demo has {avail}",
                c.path.display(),
                w.file,
                w.demo,
                w.start
            );
        }
        let batch = load_windows(m, &windows, t_h, k, rows, device)?;
        let pred = rollout_condition(
            &c.model,
            &batch,
            t_h,
            ActionCondition::Gt,
            o.history_actions,
            &ro,
            o.batch,
        )?;
        for (j, &i) in ids.iter().enumerate() {
            let seen = observed_frames(trajs[i].frames, f);
            out[i] = Some(Tensor::cat(
                &[
                    gt[i].narrow(0, 0, seen)?,
                    pred.get(j)?.to_dtype(gt[i].dtype())?,
                ],
                0,
            )?);
        }
    }
    Ok(out
        .into_iter()
        .map(|t| t.expect("every trajectory is in one group"))
        .collect())
}

#[allow(clippy::too_many_arguments)]
fn sweep_json(
    o: &SweepOptions,
    m: &Manifest,
    head: &TaskHead,
    cks: &[Checkpoint],
    trajs: &[Trajectory],
    choices: &[super::benchmark::Choices],
    gt_logits: &[Vec<f32>],
    logits: &BTreeMap<String, BTreeMap<String, Vec<Vec<f32>>>>,
    gt_est: Estimate,
    results: Vec<Value>,
) -> Value {
    let frames = head.model.cfg.frames;
    json!({
        "report": REPORT_HORIZON_SWEEP,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "fractions": o.fractions, "trajectories_requested": o.trajectories, "trajectories": trajs.len(),
            "seed": o.seed, "choice_seed": o.seed.wrapping_add(1), "bootstrap_resamples": o.bootstrap,
            "stride": o.stride.map_or(json!("t_p"), |s| json!(s)), "reorder": o.reorder,
            "history_actions": o.history_actions, "condition": "gt", "choices": CHOICES,
            "dtype": o.precision.name(), "matmul_kernel": o.precision.kernel_name(cks.first().map_or(&Device::Cpu, |c| c.model.device())), "head_dtype": "f32",
            "observed_frames": "round(f * T), half away from zero; the rollout starts from the last T_h of them",
            "resampling": "frames round(n (T - 1) / (F - 1)), n < F (src/task_match/benchmark.rs)",
            "answer": "arg-max logit; a tie with a distractor counts as wrong",
            "bootstrap": "percentile, SplitMix64 stream seeded with seed*1000003 + tag: 0 for the ground-truth bound, 1 + checkpoint*fractions + fraction (src/report/stats.rs)",
            "chance": 1.0 / CHOICES as f64,
        },
        "inputs": {
            "slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256,
            "encoder_sha256": m.raw.get("encoder_sha256"),
            "head": {"file": head.path.display().to_string(), "sha256": head.sha256, "config": head.model.cfg, "task_match": head.spec},
        },
        "checkpoints": cks.iter().map(|c| json!({"name": c.name, "run": c.run, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "history": c.model.cfg.history, "stride": o.stride.unwrap_or(c.model.cfg.num_preds)})).collect::<Vec<_>>(),
        "trajectories": trajs.iter().zip(choices).map(|(t, ch)| json!({
            "file": t.file, "task": t.task, "demo": t.demo, "frames": t.frames, "instruction": t.instruction,
            "choices": ch.texts, "answer": ch.answer,
            "observed": o.fractions.iter().map(|&f| (fkey(f), observed_frames(t.frames, f))).collect::<BTreeMap<_, _>>(),
            "resampled_frames": resample(t.frames, frames),
        })).collect::<Vec<_>>(),
        "ground_truth": gt_est,
        "results": results,
        "logits": {"ground_truth": gt_logits, "checkpoints": logits},
    })
}

fn pct(e: &Estimate) -> String {
    format!(
        "{:.1} [{:.1}, {:.1}]",
        100.0 * e.mean,
        100.0 * e.lo,
        100.0 * e.hi
    )
}

fn markdown(
    o: &SweepOptions,
    cks: &[Checkpoint],
    est: &BTreeMap<(String, String), Estimate>,
    gt: Estimate,
    n: usize,
) -> String {
    let mut fr = o.fractions.clone();
    fr.sort_by(|a, b| b.total_cmp(a));
    let mut md = format!(
        "# Task-match accuracy against the share of the trajectory predicted (Figure 3)\n\n{n} test trajectories, 4 choices each; accuracy in % with 95 % bootstrap intervals. Ground-truth slots: {}; chance: 25.0.\n\n| checkpoint |",
        pct(&gt)
    );
    for &f in &fr {
        md.push_str(&format!(" {}% predicted |", predicted_percent(f)));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(fr.len()));
    md.push('\n');
    for c in cks {
        md.push_str(&format!("| {} |", c.name));
        for &f in &fr {
            md.push_str(&format!(" {} |", pct(&est[&(c.name.clone(), fkey(f))])));
        }
        md.push('\n');
    }
    md.push_str(&format!(
        "| ground-truth slots |{}\n",
        format!(" {} |", pct(&gt)).repeat(fr.len())
    ));
    md.push_str(&format!("| chance |{}\n", " 25.0 |".repeat(fr.len())));
    md
}

/// figure3.png: accuracy against % predicted, one line per checkpoint with its intervals, the
/// ground-truth bound and chance as dashed reference lines.
fn figure3(
    o: &SweepOptions,
    cks: &[Checkpoint],
    est: &BTreeMap<(String, String), Estimate>,
    gt: Estimate,
) -> Result<()> {
    let scale = |e: &Estimate| Estimate {
        mean: 100.0 * e.mean,
        lo: 100.0 * e.lo,
        hi: 100.0 * e.hi,
        n: e.n,
    };
    let series: Vec<Series> = cks
        .iter()
        .map(|c| {
            let mut points: Vec<(f64, Estimate)> = o
                .fractions
                .iter()
                .map(|&f| {
                    (
                        predicted_percent(f),
                        scale(&est[&(c.name.clone(), fkey(f))]),
                    )
                })
                .collect();
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
            Series {
                label: c.name.clone(),
                points,
            }
        })
        .collect();
    let refs = [
        RefLine {
            label: Some(format!("ground-truth slots ({:.1} %)", 100.0 * gt.mean)),
            y: 100.0 * gt.mean,
        },
        RefLine {
            label: Some("chance (25.0 %)".to_string()),
            y: 25.0,
        },
    ];
    line_plot_png_with_refs(
        &o.out.join("figure3.png"),
        "Task-match accuracy against prediction horizon",
        "trajectory predicted (% of its frames)",
        "task-match accuracy (% of test trajectories)",
        &series,
        &refs,
    )
}
