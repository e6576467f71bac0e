//! `ljepa plan eval` (offline, on extracted slots) and `ljepa plan closed-loop` (in the
//! synthetic world): thin layers over `planning::offline` and `planning::closed_loop`.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::planning::offline::{self, OfflineOptions};

use crate::plan_args::{CemArgs, CostArgs, ExecArgs};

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
    #[command(flatten)]
    pub exec: ExecArgs,
    #[command(flatten)]
    pub precision: DtypeArg,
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
        batch: a.exec.batch,
        out: a.out.clone(),
        progress: !a.exec.no_progress,
        dtype: a.precision.dtype,
    };
    offline::check_options(&o)?;
    let device = parse_device(&a.exec.device)?;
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

#[derive(Args, Debug, Clone)]
pub struct ClosedLoopArgs {
    /// The slot encoder (the demo encoder, or the one the slots were extracted with)
    #[arg(long)]
    pub encoder: PathBuf,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder; repeat to compare checkpoints
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<PathBuf>,
    /// Output folder of `ljepa extract` the predictors were trained on (action and proprio statistics)
    #[arg(long)]
    pub slots: PathBuf,
    /// Episodes (each a seeded task and initial scene)
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Tasks the episodes cycle through (synth's task indices 0..tasks)
    #[arg(long, default_value_t = 5)]
    pub tasks: usize,
    /// Steps of the scripted demo whose final frame is the goal
    #[arg(long, default_value_t = 80)]
    pub demo_steps: usize,
    /// Environment steps per episode
    #[arg(long, default_value_t = 80)]
    pub budget: usize,
    /// Success radius around the goal position of the task's object (m)
    #[arg(long, default_value_t = 0.03)]
    pub tolerance: f64,
    /// Rendered image side (the synth data's)
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// Blocks executed per plan before replanning [default: the horizon, as the public code]
    #[arg(long)]
    pub receding: Option<usize>,
    /// The episode drawn as closed_loop_episode.png
    #[arg(long, default_value_t = 0)]
    pub strip_episode: usize,
    /// Plan each time toward the demo's frame one horizon ahead of the current step (a subgoal
    /// the horizon can reach) instead of its final frame; success is still the final position
    #[arg(long)]
    pub subgoals: bool,
    #[command(flatten)]
    pub cem: CemArgs,
    #[command(flatten)]
    pub cost: CostArgs,
    /// Bootstrap resamples for the 95 % intervals
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    #[command(flatten)]
    pub exec: ExecArgs,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// Output folder: closed_loop.md, closed_loop.json, closed_loop_episode.png
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_closed_loop(a: &ClosedLoopArgs) -> Result<()> {
    use libero_jepa::planning::closed_loop::{self, ClosedLoopOptions};
    let o = ClosedLoopOptions {
        encoder: a.encoder.clone(),
        predictors: a.predictors.clone(),
        slots: a.slots.clone(),
        episodes: a.episodes,
        tasks: a.tasks,
        demo_steps: a.demo_steps,
        budget: a.budget,
        tolerance: a.tolerance,
        image_size: a.image_size,
        receding: a.receding.unwrap_or(a.cem.horizon),
        cem: a.cem.options(1),
        cost: a.cost.options(),
        seed: a.cem.seed,
        bootstrap: a.bootstrap,
        batch: a.exec.batch,
        out: a.out.clone(),
        progress: !a.exec.no_progress,
        strip_episode: a.strip_episode,
        dtype: a.precision.dtype,
        subgoals: a.subgoals,
    };
    closed_loop::check_options(&o)?;
    let device = parse_device(&a.exec.device)?;
    let t0 = Instant::now();
    let out = closed_loop::run(&o, &device)?;
    print!("{}", out.markdown);
    eprintln!(
        "closed-loop report written to {} in {:.1} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
