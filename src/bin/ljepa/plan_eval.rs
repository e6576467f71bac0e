//! `ljepa plan eval` (offline, on extracted slots) and `ljepa plan closed-loop` (in the
//! synthetic world): thin layers over `planning::offline` and `planning::closed_loop`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::planning::offline::{self, OfflineOptions};

use crate::plan::{CemArgs, CostArgs};

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Output folder of `ljepa extract` (holds manifest.json)
    #[arg(long)]
    pub slots: PathBuf,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder; repeat to compare checkpoints
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<PathBuf>,
    /// Test windows to plan from (seeded choice)
    #[arg(long, default_value_t = 20)]
    pub windows: usize,
    /// History frames of each plan (public: 1)
    #[arg(long, default_value_t = 1)]
    pub history_frames: usize,
    #[command(flatten)]
    pub cem: CemArgs,
    #[command(flatten)]
    pub cost: CostArgs,
    /// Bootstrap resamples for the 95 % intervals
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    /// Candidates per predictor call (speed only)
    #[arg(long, default_value_t = 300)]
    pub batch: usize,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Output folder: plan.md, plan.json, plan_convergence.png
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_eval(a: &EvalArgs) -> Result<()> {
    let o = OfflineOptions {
        slots: a.slots.clone(),
        predictors: a.predictors.clone(),
        windows: a.windows,
        history_frames: a.history_frames,
        cem: a.cem.options(1),
        cost: a.cost.options(),
        seed: a.cem.seed,
        bootstrap: a.bootstrap,
        batch: a.batch,
        out: a.out.clone(),
        progress: !a.no_progress,
    };
    offline::check_options(&o)?;
    let device = parse_device(&a.device)?;
    let t0 = Instant::now();
    let out = offline::run(&o, &device)?;
    print!("{}", out.markdown);
    eprintln!(
        "plan evaluation written to {} in {:.1} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
