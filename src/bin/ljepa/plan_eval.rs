//! `ljepa plan eval` (offline, on extracted slots) and `ljepa plan closed-loop` (in the
//! synthetic world): thin layers over `planning::offline` and `planning::closed_loop`.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::planning::closed_loop::Protocol;
use libero_jepa::planning::offline::{self, OfflineOptions};
use libero_jepa::planning::CemOptions;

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
    /// How episodes are drawn: dataset (the public evaluate-from-dataset protocol: a start and a goal goal-offset steps later in a held-out expert demo) or expert-final (a demo's start, the scripted expert's final frame as the goal; episodes solved at the start are counted, not redrawn)
    #[arg(long, value_parser = crate::choice::<Protocol>(), default_value = "dataset")]
    pub protocol: Protocol,
    /// The slot encoder (the demo encoder, or the one the slots were extracted with); needed with --predictor
    #[arg(long)]
    pub encoder: Option<PathBuf>,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder: one world-model row each (rung c); repeat to compare checkpoints
    #[arg(long = "predictor")]
    pub predictors: Vec<PathBuf>,
    /// Output folder of `ljepa extract` the predictors were trained on (action and proprio statistics, the action block)
    #[arg(long)]
    pub slots: PathBuf,
    /// Episodes per seed
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Evaluation seeds, comma-separated; each draws its own episodes (public: 0,1,2)
    #[arg(long, alias = "seed", value_delimiter = ',', default_value = "0,1,2")]
    pub seeds: Vec<u64>,
    /// Tasks the episodes cycle through (synth's task indices 0..tasks)
    #[arg(long, default_value_t = 5)]
    pub tasks: usize,
    /// dataset: steps from the start state to the goal state in the demo (public: 25)
    #[arg(long, default_value_t = 25)]
    pub goal_offset: usize,
    /// dataset: the held-out demos' shortest length in steps (as `synth --min-steps` in `just demo`)
    #[arg(long, default_value_t = 64)]
    pub demo_min_steps: usize,
    /// dataset: the held-out demos' longest length in steps
    #[arg(long, default_value_t = 88)]
    pub demo_max_steps: usize,
    /// expert-final: steps of the scripted demo whose final frame is the goal
    #[arg(long, default_value_t = 80)]
    pub demo_steps: usize,
    /// Environment steps per episode (public eval_budget: 50)
    #[arg(long, alias = "budget", default_value_t = 50)]
    pub eval_budget: usize,
    /// Success radius around the goal position of the task's object (m)
    #[arg(long, default_value_t = 0.03)]
    pub tolerance: f64,
    /// Rendered image side (the synth data's)
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// Blocks executed per plan before replanning [default: the horizon, as the public code]
    #[arg(long)]
    pub receding: Option<usize>,
    /// The episode (index over all seeds' episodes) drawn as closed_loop_episode.png
    #[arg(long, default_value_t = 0)]
    pub strip_episode: usize,
    /// Candidates per CEM iteration of the world model
    #[arg(long, default_value_t = 300)]
    pub samples: usize,
    /// CEM iterations of the world model
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    /// Elites kept per iteration (their mean and unbiased std are the next distribution)
    #[arg(long, default_value_t = 30)]
    pub elites: usize,
    /// Blocks per plan (each block is one stacked action row)
    #[arg(long, default_value_t = 5)]
    pub horizon: usize,
    /// The initial standard deviation (the public code's "var_scale", used as a std)
    #[arg(long, default_value_t = 1.0)]
    pub init_std: f64,
    /// Candidates per CEM iteration of the true-state rung [default: --samples]
    #[arg(long)]
    pub sim_samples: Option<usize>,
    /// CEM iterations of the true-state rung [default: --iterations]
    #[arg(long)]
    pub sim_iterations: Option<usize>,
    /// Elites of the true-state rung [default: --elites]
    #[arg(long)]
    pub sim_elites: Option<usize>,
    /// Run rung (b): CEM on the simulator, its rendered futures encoded by --encoder and scored with the slot cost (no proprio term); slow, hence off by default
    #[arg(long)]
    pub slot_sim: bool,
    /// Candidates per CEM iteration of rung (b)
    #[arg(long, default_value_t = 32)]
    pub slot_sim_samples: usize,
    /// CEM iterations of rung (b)
    #[arg(long, default_value_t = 4)]
    pub slot_sim_iterations: usize,
    /// Elites of rung (b)
    #[arg(long, default_value_t = 6)]
    pub slot_sim_elites: usize,
    /// Leave out the true-state rung (CEM on copies of the simulator, the object's distance to its goal as the cost)
    #[arg(long)]
    pub no_true_state: bool,
    /// Sample and clip CEM's candidates within the action space [-1, 1] in normalised units [default: unbounded, as the public code]
    #[arg(long)]
    pub action_bounds: bool,
    /// One action per block, repeated for the block's steps: 7 values per block instead of 7 × block [default: every step, as the public code]
    #[arg(long)]
    pub block_action: bool,
    /// Weight of the object slots' matched pairs in the slot cost (with --gripper-weight; the gripper's slot found from the decoder's masks at the goal) [default: every slot 1, as the public code]
    #[arg(long, requires = "gripper_weight")]
    pub object_weight: Option<f64>,
    /// Weight of the gripper's slot in the slot cost: the goal slot whose decoder mask covers the gripper's rendered position [default: as the object slots]
    #[arg(long)]
    pub gripper_weight: Option<f64>,
    #[command(flatten)]
    pub cost: CostArgs,
    /// Bootstrap resamples for the 95 % intervals (final distances, paired differences)
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    #[command(flatten)]
    pub exec: ExecArgs,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// Output folder: closed_loop.md, closed_loop.json, closed_loop_success.png, closed_loop_episode.png
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_closed_loop(a: &ClosedLoopArgs) -> Result<()> {
    use libero_jepa::planning::closed_loop::{self, ClosedLoopOptions};
    let cem = CemOptions {
        samples: a.samples,
        iterations: a.iterations,
        elites: a.elites,
        horizon: a.horizon,
        width: 1,
        init_std: a.init_std,
        seed: 0,
    };
    let o = ClosedLoopOptions {
        protocol: a.protocol,
        encoder: a.encoder.clone(),
        predictors: a.predictors.clone(),
        slots: a.slots.clone(),
        episodes: a.episodes,
        seeds: a.seeds.clone(),
        tasks: a.tasks,
        goal_offset: a.goal_offset,
        demo_min_steps: a.demo_min_steps,
        demo_max_steps: a.demo_max_steps,
        demo_steps: a.demo_steps,
        budget: a.eval_budget,
        tolerance: a.tolerance,
        image_size: a.image_size,
        receding: a.receding.unwrap_or(a.horizon),
        true_state: (!a.no_true_state).then(|| CemOptions {
            samples: a.sim_samples.unwrap_or(a.samples),
            iterations: a.sim_iterations.unwrap_or(a.iterations),
            elites: a.sim_elites.unwrap_or(a.elites),
            ..cem.clone()
        }),
        slot_sim: a.slot_sim.then(|| CemOptions {
            samples: a.slot_sim_samples,
            iterations: a.slot_sim_iterations,
            elites: a.slot_sim_elites,
            ..cem.clone()
        }),
        cem,
        action_bounds: a.action_bounds,
        block_action: a.block_action,
        slot_weights: a.gripper_weight.map(|g| closed_loop::SlotWeights {
            object: a.object_weight.unwrap_or(1.0),
            gripper: g,
        }),
        cost: a.cost.options(),
        bootstrap: a.bootstrap,
        batch: a.exec.batch,
        out: a.out.clone(),
        progress: !a.exec.no_progress,
        strip_episode: a.strip_episode,
        dtype: a.precision.dtype,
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
