//! The evaluation's inputs and glue, shared by `report`, `rollout` and the fine-tuning
//! evaluation: the predictors to score (checked against the slots folder), the seeded choice of
//! trajectory windows, their stacked tensors, the rollout of every window under one action
//! condition, and the matched-cosine metric.
//!
//! Results never depend on batching: a condition's actions (random draws, shuffled partners)
//! are drawn once for the whole window set from its seed, before the set is cut into chunks of
//! `--batch` windows, and every window's rollout is a function of its own rows only.

use std::path::{Path, PathBuf};

use crate::error::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use super::hungarian::{linear_sum_assignment, slot_cost, SlotCost};
use super::rollout::{
    condition_actions, rollout, ActionCondition, ActionStats, Actions, RolloutOptions,
};
use crate::data::slots::{read_demo, Manifest};
use crate::formats::{kind, KEY_SOURCE, KEY_TRAIN};
use crate::io::sha256_file;
use crate::io::LjepaFile;
use crate::models::cjepa::Cjepa;
use crate::models::ops::Precision;
use crate::train::trainer::{kept_checkpoint_path, CHECKPOINT_FILE, KEPT_CHECKPOINT_PREFIX};

/// Which demos of the slots folder's split the windows are drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// The training demos.
    Train,
    /// The held-out test demos (what `report` scores).
    Test,
}

impl crate::util::Choice for Split {
    const CHOICES: &'static [(&'static str, Self)] =
        &[("train", Self::Train), ("test", Self::Test)];
}

/// A trajectory window: history frames start .. start + T_h, targets after them. `file` (the
/// task's output file relative to the slots folder) identifies the task; `task` is its name.
#[derive(Debug, Clone)]
pub struct Window {
    /// The task's output file, relative to the slots folder; identifies the task.
    pub file: String,
    /// The task's name, for tables and figures.
    pub task: String,
    /// The demo's number: `data/demo_<i>` of the task's slot file.
    pub demo: usize,
    /// First history frame (in the slots' frame index).
    pub start: usize,
}

/// One predictor to score: the loaded model with where it came from, as a report lists it.
pub struct Checkpoint {
    /// Its label in tables: the file stem, the run folder's name for `checkpoint.safetensors`,
    /// `run@step` for a run's checkpoints, with `#i` appended when two would clash.
    pub name: String,
    /// The fine-tuning run folder it was taken from, when `--predictor` named a folder.
    pub run: Option<String>,
    /// The file the predictor was loaded from.
    pub path: PathBuf,
    /// SHA-256 of that file, recorded in reports.
    pub sha256: String,
    /// Training step, from `ljepa.train` (fine-tuned) or the source's `global_step`/`step`; None
    /// when the file says none.
    pub step: Option<u64>,
    /// The predictor, at the evaluation's precision, checked against the slots folder.
    pub model: Cjepa,
    /// The file's `ljepa.config` as stored, for the report's records.
    pub config: Value,
}

impl Checkpoint {
    /// `--stride` (predicted frames appended per call) fits this predictor's T_p.
    pub fn check_stride(&self, stride: usize) -> Result<()> {
        ensure!(
            stride <= self.model.cfg.num_preds,
            "--stride {stride} exceeds the {} frames {} predicts per call (T_p)",
            self.model.cfg.num_preds,
            self.path.display()
        );
        Ok(())
    }
}

fn checkpoint_step(file: &LjepaFile) -> Option<u64> {
    // fine-tuned checkpoints record their step in `ljepa.train`; exports may carry the source's
    let from = |key: &str, field: &str| -> Option<u64> {
        let v: Value = serde_json::from_str(file.metadata.get(key)?).ok()?;
        v.get(field)?.as_u64()
    };
    from(KEY_TRAIN, "step")
        .or_else(|| from(KEY_SOURCE, "global_step"))
        .or_else(|| from(KEY_SOURCE, "step"))
}

/// The checkpoints of a fine-tuning run folder, in step order: every kept one
/// (`checkpoint-step-*.safetensors`, `finetune --keep-every`), and the latest
/// (`checkpoint.safetensors`) when it is not also kept.
pub(crate) fn run_checkpoints(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).with_context(|| format!("{}: cannot read", dir.display()))?;
    let mut kept: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with(KEPT_CHECKPOINT_PREFIX) && n.ends_with(".safetensors")
            })
        })
        .collect();
    kept.sort();
    let latest = dir.join(CHECKPOINT_FILE);
    if latest.exists() {
        // the latest is also kept when its step's kept file exists (the trainer writes both)
        let (meta, _) = crate::io::read_header(&latest)?;
        let step = meta
            .get(KEY_TRAIN)
            .and_then(|t| serde_json::from_str::<Value>(t).ok())
            .and_then(|v| v.get("step")?.as_u64());
        if step.is_none_or(|s| !kept.contains(&kept_checkpoint_path(dir, s))) {
            kept.push(latest);
        }
    }
    ensure!(
        !kept.is_empty(),
        "{}: a folder, but no fine-tuning checkpoint in it (checkpoint.safetensors or checkpoint-step-*.safetensors)",
        dir.display()
    );
    Ok(kept)
}

/// Loads every `--predictor`: a file, or a run folder (all its checkpoints, in step order, each
/// named `<run>@<step>` and grouped by run for the Figure 1 plot).
pub fn load_checkpoints(
    paths: &[PathBuf],
    m: &Manifest,
    device: &Device,
    precision: Precision,
) -> Result<Vec<Checkpoint>> {
    let mut files: Vec<(PathBuf, Option<String>)> = vec![];
    for p in paths {
        if p.is_dir() {
            let run = p
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "run".into());
            files.extend(
                run_checkpoints(p)?
                    .into_iter()
                    .map(|f| (f, Some(run.clone()))),
            );
        } else {
            files.push((p.clone(), None));
        }
    }
    let mut out: Vec<Checkpoint> = vec![];
    for (path, run) in &files {
        let path = &path;
        let file = LjepaFile::open_kind(path, kind::CJEPA_PREDICTOR, device)?;
        let mut model = Cjepa::from_file(&file, device)?;
        model.set_precision(precision);
        m.check_predictor(&model.cfg, path)?;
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
        let step = checkpoint_step(&file);
        if let Some(run) = run {
            name = format!("{run}@{}", step.map_or("?".to_string(), |s| s.to_string()));
        }
        if out.iter().any(|o| o.name == name) {
            name = format!("{name}#{}", out.len() + 1);
        }
        out.push(Checkpoint {
            name,
            run: run.clone(),
            sha256: sha256_file(path)?,
            step,
            config: file.config.clone(),
            path: path.to_path_buf(),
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
                    cands.push((t.task.clone(), t.file.clone(), d, frames));
                }
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    cands.shuffle(&mut rng);
    cands.truncate(n);
    // by task name first, so a folder without duplicate names keeps its historical order
    cands.sort();
    cands
        .into_iter()
        .map(|(task, file, demo, frames)| Window {
            start: rng.random_range(0..=frames - need),
            file,
            task,
            demo,
        })
        .collect()
}

/// Per-trajectory cos@k after Hungarian matching on 1 − cos: target [B,N,D], prediction [B,N,D].
pub(crate) fn matched_cosine(target: &Tensor, pred: &Tensor) -> Result<Vec<f64>> {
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

/// Which action tokens of a window a condition replaces. `Replace` (the default, as the public
/// code does): all of them, the history's included. `Keep`: the history keeps the demo's own
/// actions; only the last history frame's token (the action into the first predicted frame) and
/// the appended frames' tokens take the condition's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HistoryActions {
    /// Every action token takes the condition's actions, the history's included (the public code).
    #[default]
    Replace,
    /// The history keeps the demo's actions; only the last history frame's token and the appended
    /// frames' tokens take the condition's.
    Keep,
}

impl HistoryActions {
    /// `Keep` when `keep` (a `--keep-history-actions` flag), else the default.
    pub fn keeping(keep: bool) -> Self {
        if keep {
            Self::Keep
        } else {
            Self::Replace
        }
    }
}

/// The normalised action rows of every window under `cond`, as the model's window sees them
/// (the last `min(T_h(model), t_h)` history frames on): [B,rows,A]. Drawn once for the whole
/// window set, so a window's actions do not depend on how the set is later cut into chunks.
pub(crate) fn condition_rows(
    model: &Cjepa,
    batch: &Batch,
    t_h: usize,
    cond: ActionCondition,
    scope: HistoryActions,
) -> Result<Option<Tensor>> {
    let mcfg = &model.cfg;
    if !mcfg.has_action() {
        return Ok(None);
    }
    let th_m = mcfg.history.min(t_h);
    let rows = batch.actions.dim(1)? - (t_h - th_m);
    let acts = batch.actions.narrow(1, t_h - th_m, rows)?;
    // LIBERO's raw action is xyz, rotation, gripper: the gripper (index 6) is ±1
    let gripper = (mcfg.action_dim == 7).then_some(6);
    // Replace: every action token of the window, the history's included (the public planning
    // rollout overwrites the history's action tokens with the candidate sequence, and the
    // training negative deranges every row); Keep: the history's own actions up to the last
    // history frame, whose token is the action into the first predicted frame
    let from = match scope {
        HistoryActions::Replace => 0,
        HistoryActions::Keep => th_m - 1,
    };
    Ok(Some(condition_actions(
        &acts,
        cond,
        from,
        &batch.action_stats,
        mcfg.action_dim,
        gripper,
    )?))
}

/// Rolls one predictor out over every window under one action condition, `chunk` windows per
/// call: [B,k,N,D]. Predictors with a shorter history see the last frames of the window.
/// `chunk` changes the speed only (see the module's note).
pub fn rollout_condition(
    model: &Cjepa,
    batch: &Batch,
    t_h: usize,
    cond: ActionCondition,
    scope: HistoryActions,
    ro: &RolloutOptions,
    chunk: usize,
) -> Result<Tensor> {
    rollout_condition_with(model, batch, t_h, cond, scope, ro, chunk, &mut |_| {})
}

/// [`rollout_condition`], calling `done(n)` after each predictor chunk of `n` windows (a progress
/// bar; it sees counts only, so it changes nothing else).
#[allow(clippy::too_many_arguments)]
pub fn rollout_condition_with(
    model: &Cjepa,
    batch: &Batch,
    t_h: usize,
    cond: ActionCondition,
    scope: HistoryActions,
    ro: &RolloutOptions,
    chunk: usize,
    done: &mut dyn FnMut(usize),
) -> Result<Tensor> {
    ensure!(chunk >= 1, "the rollout batch must be at least 1");
    let mcfg = &model.cfg;
    let b = batch.history.dim(0)?;
    let th_m = mcfg.history.min(t_h);
    let acts = condition_rows(model, batch, t_h, cond, scope)?;
    let mut preds = vec![];
    for start in (0..b).step_by(chunk) {
        let len = chunk.min(b - start);
        let hist = batch
            .history
            .narrow(0, start, len)?
            .narrow(1, t_h - th_m, th_m)?;
        let acts = acts.as_ref().map(|a| a.narrow(0, start, len)).transpose()?;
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
        done(len);
    }
    Ok(Tensor::cat(&preds, 0)?)
}

/// The stacked tensors of a set of windows (see [`load_windows`]).
pub struct Batch {
    /// History object slots [B,T_h,N,D].
    pub history: Tensor,
    /// Normalised stacked actions [B,rows,A] from the window start.
    pub actions: Tensor,
    /// Normalised proprio [B,T_h,P] from the window start.
    pub proprio: Tensor,
    /// Target object slots [B,K,N,D], the K frames after the history.
    pub targets: Tensor,
    /// The training split's action statistics, to normalise a condition's raw actions.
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
        let task = m.task(&w.file)?;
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
