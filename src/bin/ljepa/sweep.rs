//! `ljepa sweep`: the horizon sweep (the paper's Figure 3) — task-match accuracy of a frozen
//! ALOE head on test trajectories whose last (1 − f) is predicted, for each observed fraction f.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::eval::windows::HistoryActions;
use libero_jepa::task_match::sweep::{check_options, run as run_sweep, SweepOptions};

#[derive(Args, Debug, Clone)]
#[command(mut_arg("dtype", |a| a.help("Precision of the predictors' matrix products: f32, or bf16 inputs with f32 accumulation (docs/kernels.md §8); the ALOE head has no bf16 path and reads the mixed trajectories in f32 either way")))]
pub struct SweepArgs {
    /// Output folder of `ljepa extract` (holds manifest.json)
    #[arg(long)]
    pub slots: PathBuf,
    /// The task-match head (head.safetensors of `ljepa aloe train`)
    #[arg(long)]
    pub aloe: PathBuf,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder (every checkpoint it kept); repeat for several (one line of figure3.png each)
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<PathBuf>,
    /// Observed fractions f, each in (0, 1): the first f of each trajectory is ground truth, the rest predicted
    #[arg(long, value_delimiter = ',', default_value = "0.9,0.8,0.7,0.6,0.5")]
    pub fractions: Vec<f64>,
    /// Test trajectories to draw (seeded)
    #[arg(long, default_value_t = 100)]
    pub trajectories: usize,
    /// Seed of the trajectory choice, the distractors and the bootstrap
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Bootstrap resamples for the 95 % intervals
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    /// Predicted frames appended per predictor call, 1..=T_p [default: T_p, as the public code's rollout]
    #[arg(long)]
    pub stride: Option<usize>,
    /// The rollout keeps the history's own action tokens (the same here: the condition is the ground truth)
    #[arg(long)]
    pub keep_history_actions: bool,
    /// Do not Hungarian-reorder predicted slots before appending them
    #[arg(long)]
    pub no_reorder: bool,
    /// Trajectories per predictor call and per head forward (speed only)
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Also write every head input to sweep_inputs.safetensors
    #[arg(long)]
    pub dump: bool,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Output folder: sweep.md, sweep.json, figure3.png
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &SweepArgs) -> Result<()> {
    let opts = SweepOptions {
        slots: a.slots.clone(),
        aloe: a.aloe.clone(),
        predictors: a.predictors.clone(),
        fractions: a.fractions.clone(),
        trajectories: a.trajectories,
        seed: a.seed,
        bootstrap: a.bootstrap,
        stride: a.stride,
        history_actions: HistoryActions::keeping(a.keep_history_actions),
        reorder: !a.no_reorder,
        batch: a.batch,
        out: a.out.clone(),
        dump: a.dump,
        progress: !a.no_progress,
        precision: a.precision.dtype,
    };
    check_options(&opts)?;
    let device = parse_device(&a.device)?;
    let t0 = Instant::now();
    let out = run_sweep(&opts, &device)?;
    print!("{}", out.markdown);
    eprintln!(
        "sweep written to {} in {:.1} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
