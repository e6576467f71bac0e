//! `ljepa rollout`: predicted slot trajectories for a split of an `ljepa extract` output, under
//! one action condition (docs/protocol.md §3.1–3.2), written with their ground truth.

use crate::dtype_arg::DtypeArg;
use libero_jepa::eval::rollout::ZeroMode;
use std::path::PathBuf;

use anyhow::{bail, ensure, Result};
use clap::{Args, ValueEnum};
use serde_json::json;

use libero_jepa::data::slots::Manifest;
use libero_jepa::device::parse_device;
use libero_jepa::eval::rollout::{
    persistence, required_action_rows, ActionCondition, RolloutOptions,
};
use libero_jepa::eval::windows::{
    choose_windows, load_checkpoints, load_windows, rollout_condition_with, HistoryActions, Split,
};
use libero_jepa::formats::{kind, metadata};
use libero_jepa::io::save_safetensors;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Condition {
    Gt,
    Zero,
    Random,
    Shuffled,
}

#[derive(Args, Debug, Clone)]
pub struct RolloutArgs {
    /// Output folder of `ljepa extract` (holds manifest.json)
    #[arg(long)]
    pub slots: PathBuf,
    /// Exported or fine-tuned predictor
    #[arg(long)]
    pub predictor: PathBuf,
    /// Which demos to roll out
    #[arg(long, value_parser = crate::choice::<Split>(), default_value = "test")]
    pub split: Split,
    /// Action condition of the predicted steps
    #[arg(long, value_enum, default_value = "gt")]
    pub condition: Condition,
    /// Frames to predict (the rollout horizon k)
    #[arg(long, default_value_t = 10)]
    pub predict_frames: usize,
    /// Predicted frames appended per predictor call, 1..=T_p [default: T_p, every frame of a call, as the public code's rollout]
    #[arg(long)]
    pub stride: Option<usize>,
    /// Conditions keep the history's own action tokens (only the last history frame's and the appended frames' take the condition's) [default: replace them all, as the public code's rollout]
    #[arg(long)]
    pub keep_history_actions: bool,
    /// Do not Hungarian-reorder predicted slots before appending them
    #[arg(long)]
    pub no_reorder: bool,
    /// The Zero condition: raw zero actions, normalised (raw), or zeros in normalised space, the mean action (normalised)
    #[arg(long, value_parser = crate::choice::<ZeroMode>(), default_value = "raw")]
    pub zero_mode: ZeroMode,
    /// At most this many trajectories (seeded choice; default: every long-enough demo)
    #[arg(long)]
    pub trajectories: Option<usize>,
    /// Seed of the window choice and of the random/shuffled actions
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trajectories per predictor call
    #[arg(long, default_value_t = 100)]
    pub batch: usize,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Output safetensors: pred, targets, history, persistence [B,…]
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &RolloutArgs) -> Result<()> {
    ensure!(a.predict_frames >= 1, "--predict-frames must be at least 1");
    ensure!(a.batch >= 1, "--batch must be at least 1");
    ensure!(a.stride != Some(0), "--stride must be at least 1");
    match (a.trajectories, a.condition) {
        (Some(0), _) => bail!("--trajectories must be at least 1"),
        (Some(1), Condition::Shuffled) => bail!(
            "--trajectories must be at least 2 for --condition shuffled (it pairs every trajectory with another)"
        ),
        _ => {}
    }
    ensure!(
        !a.predictor.is_dir(),
        "--predictor {} is a folder: rollout takes one checkpoint file (e.g. {})",
        a.predictor.display(),
        a.predictor.join("checkpoint.safetensors").display()
    );
    let device = parse_device(&a.device)?;
    let m = Manifest::open(&a.slots)?;
    let ck = load_checkpoints(
        std::slice::from_ref(&a.predictor),
        &m,
        &device,
        a.precision.dtype,
    )?
    .remove(0);
    let t_h = ck.model.cfg.history;
    let stride = a.stride.unwrap_or(ck.model.cfg.num_preds);
    ck.check_stride(stride)?;
    let history_actions = HistoryActions::keeping(a.keep_history_actions);
    let ro = RolloutOptions {
        steps: a.predict_frames,
        stride,
        reorder: !a.no_reorder,
    };
    let rows = required_action_rows(&ck.model, t_h, &ro).max(t_h);
    let need = (t_h + a.predict_frames).max(rows);
    let windows = choose_windows(
        &m,
        a.split,
        need,
        a.trajectories.unwrap_or(usize::MAX),
        a.seed,
    );
    ensure!(
        !windows.is_empty(),
        "{}: no {:?} demo has the {need} frames this rollout needs",
        m.path.display(),
        a.split
    );
    ensure!(
        a.condition != Condition::Shuffled || windows.len() >= 2,
        "the shuffled condition needs at least two trajectories"
    );
    let batch = load_windows(&m, &windows, t_h, a.predict_frames, rows, &device)?;
    let name = format!("{:?}", a.condition).to_lowercase();
    let cond = ActionCondition::named(&name, a.zero_mode, a.seed)
        .ok_or_else(|| anyhow::anyhow!("--condition {name}: unknown"))?;
    let (bar, _shown) = libero_jepa::progress::bar(
        windows.len() as u64,
        "{bar:40} {pos}/{len} trajectories {elapsed} eta {eta}",
        !a.no_progress,
    );
    let pred = rollout_condition_with(
        &ck.model,
        &batch,
        t_h,
        cond,
        history_actions,
        &ro,
        a.batch,
        &mut |n| bar.inc(n as u64),
    )?;
    bar.finish_and_clear();
    let config = json!({
        "slots_dir": a.slots.display().to_string(), "manifest_sha256": m.sha256,
        "predictor": a.predictor.display().to_string(), "predictor_sha256": ck.sha256, "predictor_config": ck.config,
        "split": a.split, "condition": format!("{:?}", a.condition).to_lowercase(), "steps": a.predict_frames, "stride": stride, "history_actions": history_actions,
        "reorder": !a.no_reorder, "zero_mode": a.zero_mode, "seed": a.seed, "history_frames": t_h,
        "dtype": a.precision.dtype.name(), "matmul_kernel": a.precision.dtype.kernel_name(&device),
        "trajectories": windows.iter().map(|w| json!({"file": w.file, "task": w.task, "demo": w.demo, "start": w.start})).collect::<Vec<_>>(),
    });
    let meta = metadata(kind::ROLLOUT, &config);
    let tensors = vec![
        ("pred".to_string(), pred),
        ("targets".to_string(), batch.targets.clone()),
        ("history".to_string(), batch.history.clone()),
        (
            "persistence".to_string(),
            persistence(&batch.history, a.predict_frames)?,
        ),
    ];
    save_safetensors(&a.out, &tensors, Some(meta))?;
    eprintln!(
        "wrote {}: {} trajectories x {} predicted frames ({:?} actions)",
        a.out.display(),
        windows.len(),
        a.predict_frames,
        a.condition
    );
    Ok(())
}
