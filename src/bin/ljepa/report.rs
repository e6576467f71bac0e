//! `ljepa report`: the action-sensitivity table (GT / Zero / Random, the GT-Zero gap,
//! persistence) over the test split of an `ljepa extract` output, for one or more predictors.

use crate::dtype_arg::DtypeArg;
use libero_jepa::eval::rollout::ZeroMode;
use libero_jepa::eval::windows::HistoryActions;
use std::path::PathBuf;

use libero_jepa::eval::horizons::Horizons;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::report::action_sensitivity::{run as run_report, ReportOptions};

#[derive(Args, Debug, Clone)]
pub struct ReportArgs {
    /// Output folder of `ljepa extract` (holds manifest.json)
    #[arg(long)]
    pub slots: PathBuf,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder (every checkpoint it kept, `finetune --keep-every`, in step order: one line of figure1.png); repeat for several (one table row per checkpoint)
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<PathBuf>,
    /// Horizons k (predicted frames) to score: comma-separated, each ≥ 1, none twice
    #[arg(long, default_value = "1,3,5,10")]
    pub horizons: Horizons,
    /// Test trajectories to draw (seeded)
    #[arg(long, default_value_t = 100)]
    pub trajectories: usize,
    /// Seed of the trajectory/start choice, the random and shuffled actions and the bootstrap
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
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
    /// Bootstrap resamples for the 95 % intervals
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    /// Trajectories per predictor call
    #[arg(long, default_value_t = 100)]
    pub batch: usize,
    /// Also write every rollout and its targets to rollouts.safetensors
    #[arg(long)]
    pub dump_rollouts: bool,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Output folder: report.md, report.json, delta_vs_horizon.png [, delta_vs_step.png]
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &ReportArgs) -> Result<()> {
    let t0 = Instant::now();
    let opts = ReportOptions {
        slots: a.slots.clone(),
        predictors: a.predictors.clone(),
        horizons: a.horizons.clone(),
        trajectories: a.trajectories,
        seed: a.seed,
        out: Some(a.out.clone()),
        stride: a.stride,
        history_actions: HistoryActions::keeping(a.keep_history_actions),
        reorder: !a.no_reorder,
        zero_mode: a.zero_mode,
        bootstrap: a.bootstrap,
        batch: a.batch,
        dump_rollouts: a.dump_rollouts,
        progress: !a.no_progress,
        precision: a.precision.dtype,
    };
    let device = parse_device(&a.device)?;
    let out = run_report(&opts, &device)?;
    print!("{}", out.markdown);
    eprintln!(
        "report written to {} in {:.1} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
