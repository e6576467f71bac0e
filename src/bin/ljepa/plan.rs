//! `ljepa plan`: CEM planning in slot space (docs/planning.md), and its subcommands `score` (the
//! public planning cost of given candidates), `eval` (offline on extracted slots) and
//! `closed-loop` (in the synthetic world).

use crate::dtype_arg::DtypeArg;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Tensor;
use clap::{Args, Subcommand};
use serde_json::json;

use libero_jepa::data::slots::Manifest;
use libero_jepa::device::parse_device;
use libero_jepa::formats::{kind, metadata};
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::planning::{
    self, denormalise, read_candidates, read_goal, read_history, CostOptions, PlanCost,
};

use crate::plan_args::{CemArgs, CostArgs, ExecArgs};
use libero_jepa::io::{save_safetensors, sha256_file};

#[derive(Args, Debug, Clone)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct PlanArgs {
    #[command(subcommand)]
    pub command: Option<PlanCommand>,
    #[command(flatten)]
    pub run: PlanRunArgs,
}

#[derive(Subcommand, Debug, Clone)]
pub enum PlanCommand {
    /// The public planning cost of given candidate action sequences
    #[command(allow_negative_numbers = true)]
    Score(ScoreArgs),
    /// Offline evaluation on extracted slots: planned vs demo, random and zero actions
    #[command(allow_negative_numbers = true)]
    Eval(crate::plan_eval::EvalArgs),
    /// Closed loop in the synthetic world: render, encode, plan, act
    #[command(allow_negative_numbers = true)]
    // boxed: its flags make it ten times the size of the other variants
    ClosedLoop(Box<crate::plan_eval::ClosedLoopArgs>),
    /// Join closed-loop reports of runs that differ only in their seeds into one report
    Combine(CombineArgs),
    /// Join closed-loop reports of runs over the same episodes with different rows (rungs run apart) into one report
    Join(JoinArgs),
    /// A closed-loop report's checkpoint rows grouped into recipes (one row per fine-tuning seed): success and differences with two-level intervals
    Recipes(RecipesArgs),
}

#[derive(Args, Debug, Clone)]
pub struct RecipesArgs {
    /// The closed-loop report (closed_loop.json, or the folder holding it)
    #[arg(long)]
    pub report: PathBuf,
    /// A recipe and its rows, one per fine-tuning seed, by their names in the report (e.g. `v6b=v6b-s0,v6b-s1,v6b-s2`; a single checkpoint is a recipe of one row); repeat for each, in table order
    #[arg(long = "recipe", value_name = "NAME=ROW[,ROW...]", value_parser = crate::study::parse_recipe, required = true)]
    pub recipes: Vec<libero_jepa::report::study::Recipe>,
    /// A pair of recipes whose difference in success a − b is estimated; repeat for several
    #[arg(long = "compare", value_name = "A:B", value_parser = crate::study::parse_pair)]
    pub comparisons: Vec<(String, String)>,
    /// Bootstrap resamples of every interval
    #[arg(long, default_value_t = 2000)]
    pub resamples: usize,
    /// Seed of the resampling streams
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: closed_loop_recipes.json, closed_loop_recipes.md (the report's own folder is fine)
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct CombineArgs {
    /// A closed-loop report (closed_loop.json, or the folder holding it); two or more, in the order their seeds are to be listed [required]
    #[arg(long = "report", required = true)]
    pub reports: Vec<PathBuf>,
    /// Output folder: closed_loop.md, closed_loop.json, closed_loop_success.png (not one of the reports' folders)
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct JoinArgs {
    /// A closed-loop report (closed_loop.json, or the folder holding it); two or more over the same episodes, each adding rows [required]
    #[arg(long = "report", required = true)]
    pub reports: Vec<PathBuf>,
    /// Output folder: closed_loop.md, closed_loop.json, closed_loop_success.png (not one of the reports' folders)
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct ScoreArgs {
    /// Exported or fine-tuned predictor
    #[arg(long)]
    pub predictor: PathBuf,
    /// `slots` [T_h,N,D], `actions` [T_h,A] and `proprio` [T_h,P] (normalised)
    #[arg(long)]
    pub history: PathBuf,
    /// `slots` [N,D] and `proprio` [P] (normalised)
    #[arg(long)]
    pub goal: PathBuf,
    /// `actions` [K,H,A]: K candidate sequences of H normalised blocks
    #[arg(long)]
    pub candidates: PathBuf,
    #[command(flatten)]
    pub cost: CostArgs,
    /// Candidates per predictor call (speed only)
    #[arg(long, default_value_t = 300)]
    pub batch: usize,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Output safetensors: `cost` [K], `slot_cost` [K], `proprio_cost` [K], `predicted` [K,frames,S,D]
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct PlanRunArgs {
    /// Exported or fine-tuned predictor [required]
    #[arg(long)]
    pub predictor: Option<PathBuf>,
    /// `slots` [T_h,N,D], `actions` [T_h,A] and `proprio` [T_h,P] (normalised) [required]
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// `slots` [N,D] and `proprio` [P] (normalised) [required]
    #[arg(long)]
    pub goal: Option<PathBuf>,
    /// Output folder of `ljepa extract` whose action statistics give the plan in raw units
    #[arg(long)]
    pub slots: Option<PathBuf>,
    #[command(flatten)]
    pub cem: CemArgs,
    #[command(flatten)]
    pub cost: CostArgs,
    #[command(flatten)]
    pub exec: ExecArgs,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// Output safetensors: `plan` [H,A] (normalised), `plan_raw` [H,A] (with --slots), `std` [H,A], per-iteration costs [required]
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: &PlanArgs) -> Result<()> {
    match (&a.command, &a.run) {
        (Some(PlanCommand::Score(s)), _) => score(s),
        (Some(PlanCommand::Eval(e)), _) => crate::plan_eval::run_eval(e),
        (Some(PlanCommand::ClosedLoop(c)), _) => crate::plan_eval::run_closed_loop(c),
        (Some(PlanCommand::Recipes(r)), _) => {
            let out = planning::ladder::recipes(&planning::ladder::RecipeOptions {
                report: r.report.clone(),
                recipes: r.recipes.clone(),
                comparisons: r.comparisons.clone(),
                resamples: r.resamples,
                seed: r.seed,
                out: r.out.clone(),
            })?;
            print!("{}", out.markdown);
            Ok(())
        }
        (Some(PlanCommand::Combine(c)), _) => {
            let out = planning::ladder::combine(&c.reports, &c.out)?;
            print!("{}", out.markdown);
            eprintln!("combined closed-loop report written to {}", c.out.display());
            Ok(())
        }
        (Some(PlanCommand::Join(j)), _) => {
            let out = planning::ladder::join(&j.reports, &j.out)?;
            print!("{}", out.markdown);
            eprintln!("joined closed-loop report written to {}", j.out.display());
            Ok(())
        }
        (None, r) => run_cem(r),
    }
}

fn file_record(path: &Path) -> Result<serde_json::Value> {
    Ok(json!({"file": path.display().to_string(), "sha256": sha256_file(path)?}))
}

/// The model and the prepared cost, every input error naming its file.
fn load_cost<'a>(
    model: &'a Cjepa,
    predictor: &Path,
    history: &Path,
    goal: &Path,
    horizon: usize,
    opts: CostOptions,
) -> Result<PlanCost<'a>> {
    let dev = model.device();
    let h = read_history(history, dev)?;
    let g = read_goal(goal, dev)?;
    PlanCost::new(model, &h, &g, horizon, opts).with_context(|| {
        format!(
            "{} / {} do not fit the predictor {}",
            history.display(),
            goal.display(),
            predictor.display()
        )
    })
}

fn score(a: &ScoreArgs) -> Result<()> {
    anyhow::ensure!(a.batch >= 1, "--batch must be at least 1");
    let device = parse_device(&a.device)?;
    let mut model = Cjepa::load(&a.predictor, &device)?;
    model.set_precision(a.precision.dtype);
    let cands = read_candidates(&a.candidates, &device)?;
    anyhow::ensure!(
        cands.rank() == 3 && cands.dim(0)? >= 1 && cands.dim(1)? >= 1,
        "{}: `actions` has shape {:?}, expected [K,H,{}] with K, H ≥ 1",
        a.candidates.display(),
        cands.dims(),
        model.cfg.action_width()
    );
    let horizon = cands.dim(1)?;
    let opts = a.cost.options();
    let cost = load_cost(&model, &a.predictor, &a.history, &a.goal, horizon, opts)?;
    let t0 = Instant::now();
    let s = cost
        .score(&cands, a.batch, true)
        .with_context(|| format!("{}: cannot be scored", a.candidates.display()))?;
    tracing::info!(
        candidates = s.cost.len(),
        seconds = t0.elapsed().as_secs_f64(),
        "scored"
    );
    let k = s.cost.len();
    let vec = |v: &[f64]| {
        Tensor::from_vec(
            v.iter().map(|&x| x as f32).collect::<Vec<_>>(),
            k,
            &candle_core::Device::Cpu,
        )
    };
    let predicted = s
        .predicted
        .expect("asked for")
        .to_device(&candle_core::Device::Cpu)?;
    let config = json!({
        "predictor": model.cfg, "predictor_file": file_record(&a.predictor)?,
        "history_file": file_record(&a.history)?, "goal_file": file_record(&a.goal)?,
        "candidates_file": file_record(&a.candidates)?, "cost": opts,
        "history_frames": cost.history_frames(), "horizon": horizon,
        "schedule": cost.schedule(), "sequence_frames": cost.sequence_frames(),
        "dtype": a.precision.dtype.name(), "matmul_kernel": a.precision.dtype.kernel_name(&device),
    });
    save_safetensors(
        &a.out,
        &[
            ("cost".to_string(), vec(&s.cost)?),
            ("slot_cost".to_string(), vec(&s.slot_term)?),
            ("proprio_cost".to_string(), vec(&s.proprio_term)?),
            ("predicted".to_string(), predicted.clone()),
        ],
        Some(metadata(kind::PLAN_SCORE, &config)),
    )?;
    eprintln!(
        "wrote {}: cost [{k}], predicted {:?}",
        a.out.display(),
        predicted.dims()
    );
    Ok(())
}

/// A missing required option of `ljepa plan` is a usage error (exit 2), as clap's own are; clap
/// cannot require them itself because `plan`'s subcommands do not take them.
fn required<'a>(v: &'a Option<PathBuf>, flag: &str) -> &'a Path {
    match v {
        Some(p) => p,
        None => {
            eprintln!("error: the following required argument was not provided: {flag} <{}>\n\nFor more information, try 'ljepa plan --help'.", flag.trim_start_matches('-').to_uppercase());
            std::process::exit(2);
        }
    }
}

fn run_cem(r: &PlanRunArgs) -> Result<()> {
    let a = PlanRun {
        predictor: required(&r.predictor, "--predictor"),
        history: required(&r.history, "--history"),
        goal: required(&r.goal, "--goal"),
        out: required(&r.out, "--out"),
        r,
    };
    run_plan(&a)
}

struct PlanRun<'a> {
    predictor: &'a Path,
    history: &'a Path,
    goal: &'a Path,
    out: &'a Path,
    r: &'a PlanRunArgs,
}

fn run_plan(f: &PlanRun) -> Result<()> {
    let a = f.r;
    anyhow::ensure!(a.exec.batch >= 1, "--batch must be at least 1");
    a.cem.check()?;
    let device = parse_device(&a.exec.device)?;
    let mut model = Cjepa::load(f.predictor, &device)?;
    model.set_precision(a.precision.dtype);
    let manifest = a.slots.as_deref().map(Manifest::open).transpose()?;
    if let Some(m) = &manifest {
        m.check_predictor(&model.cfg, f.predictor)?;
    }
    let opts = a.cost.options();
    let cost = load_cost(&model, f.predictor, f.history, f.goal, a.cem.horizon, opts)?;
    let copts = a.cem.options(model.cfg.action_width());
    let t0 = Instant::now();
    let p = planning::plan(&cost, &copts, None, a.exec.batch, !a.exec.no_progress)?;
    let secs = t0.elapsed().as_secs_f64();
    let (h, w) = (copts.horizon, copts.width);
    let cpu = candle_core::Device::Cpu;
    let mut tensors = vec![
        (
            "plan".to_string(),
            Tensor::from_slice(&p.cem.mean, (h, w), &cpu)?,
        ),
        (
            "std".to_string(),
            Tensor::from_slice(&p.cem.std, (h, w), &cpu)?,
        ),
    ];
    for (name, f) in [
        (
            "iteration_mean_cost",
            (|i: &planning::CemIteration| i.mean_cost) as fn(&planning::CemIteration) -> f64,
        ),
        ("iteration_best_cost", |i| i.best_cost),
        ("iteration_elite_cost", |i| i.elite_cost),
    ] {
        let v: Vec<f32> = p.cem.iterations.iter().map(|i| f(i) as f32).collect();
        tensors.push((
            name.to_string(),
            Tensor::from_vec(v, copts.iterations, &cpu)?,
        ));
    }
    if let Some(m) = &manifest {
        let raw = denormalise(&p.cem.mean, &m.action_stats)?;
        tensors.push(("plan_raw".to_string(), Tensor::from_vec(raw, (h, w), &cpu)?));
    }
    let config = json!({
        "predictor": model.cfg, "predictor_file": file_record(f.predictor)?,
        "history_file": file_record(f.history)?, "goal_file": file_record(f.goal)?,
        "slots_manifest": manifest.as_ref().map(|m| json!({"file": m.path.display().to_string(), "sha256": m.sha256})),
        "cem": copts, "cost": opts, "schedule": cost.schedule(),
        "dtype": a.precision.dtype.name(), "matmul_kernel": a.precision.dtype.kernel_name(&device),
        "plan_cost": p.cost, "plan_slot_cost": p.slot_term, "plan_proprio_cost": p.proprio_term,
    });
    save_safetensors(f.out, &tensors, Some(metadata(kind::PLAN, &config)))?;
    tracing::info!(seconds = secs, cost = p.cost, "planned");
    eprintln!(
        "wrote {}: plan [{h},{w}], cost of the plan {:.6} (candidate 0 at the first iteration {:.6}), {secs:.1} s",
        f.out.display(),
        p.cost,
        p.cem.iterations[0].mean_cost
    );
    Ok(())
}
