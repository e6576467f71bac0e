//! `ljepa extract`: LIBERO task files → slot files + manifest (see `data::extract`).

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use clap::Args;

use libero_jepa::data::extract::{report, run as run_job, ExtractOptions, Shard, SplitRole};
use libero_jepa::data::libero::Flip;
use libero_jepa::device::parse_device;

#[derive(Args, Debug, Clone)]
pub struct ExtractArgs {
    /// Exported VideoSAUR encoder (export/export_videosaur.py)
    #[arg(long)]
    pub encoder: PathBuf,
    /// Folder of task files (`*.hdf5` in it or in its subfolders, e.g. libero_10/ and libero_90/)
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder: one slot file per task file (same relative path) and manifest.json
    #[arg(long)]
    pub out: PathBuf,
    /// Keep raw frames 0, K, 2K, …; each kept frame gets the K raw actions after it (7K values)
    #[arg(long, default_value_t = 4)]
    pub frameskip: usize,
    /// Frames per backbone batch
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Handle only shard I of N (0-based), e.g. --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT
    #[arg(long, default_value = "0/1")]
    pub shard: Shard,
    /// Redo task files whose output already exists
    #[arg(long)]
    pub force: bool,
    /// Seed of the slot initialisation (each demo's noise derives from it, the file and the demo)
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How stored (upside-down) frames are turned upright
    #[arg(long, value_parser = crate::choice::<Flip>(), default_value = "vertical")]
    pub flip: Flip,
    /// 0: kept frame f gets actions[f..f+K]; 1: actions[f+1..=f+K] (the ones between obs[f] and obs[f+K] in released files) [default: by file variant, 1 for released files, 0 for OpenVLA re-renders]
    #[arg(long)]
    pub action_offset: Option<usize>,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// Which split the demos go to: both (per task, the last 10 % of the demos are test), train (every demo; a study's fine-tuning set) or test (every demo; a study's test set, whose normalisation statistics are then its own); recorded in manifest.json when not both
    #[arg(long, value_parser = crate::choice::<SplitRole>(), default_value = "both")]
    pub split_role: SplitRole,
    /// Take the normalisation statistics of actions and proprio from this slots folder's manifest (a study's test set takes its fine-tuning set's, so that every model sees its training normalisation) [default: this folder's training demos, or its test demos for --split-role test]
    #[arg(long, value_name = "SLOTS_DIR")]
    pub stats_from: Option<PathBuf>,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Sleep this long after every demo (the kill-and-resume test needs a slow run)
    #[arg(long, default_value_t = 0, hide = true)]
    pub pause_per_demo_ms: u64,
}

pub fn run(a: &ExtractArgs) -> Result<()> {
    let opts = ExtractOptions {
        encoder: a.encoder.clone(),
        data: a.data.clone(),
        out: a.out.clone(),
        frameskip: a.frameskip,
        batch: a.batch,
        device: parse_device(&a.device)?,
        shard: a.shard,
        force: a.force,
        seed: a.seed,
        flip: a.flip,
        action_offset: a.action_offset,
        pause_per_demo: Duration::from_millis(a.pause_per_demo_ms),
        progress: !a.no_progress,
        precision: a.precision.dtype,
        split_role: a.split_role,
        stats_from: a.stats_from.clone(),
    };
    let summary = run_job(&opts)?;
    Ok(report(&summary)?)
}
