//! `ljepa figures`: the paper's Figure 2, qualitative rollouts of one test trajectory
//! (docs/figures.md): the frames, the ground-truth slots' masks, each predictor's rolled-out
//! slots decoded into masks, and persistence, at each horizon, as one PNG grid.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;

use libero_jepa::eval::horizons::Horizons;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use libero_jepa::device::parse_device;
use libero_jepa::eval::rollout::ZeroMode;
use libero_jepa::eval::windows::{HistoryActions, Split};
use libero_jepa::report::figures::{run as run_figures, Condition, FiguresOptions};

#[derive(Args, Debug, Clone)]
#[command(mut_arg("dtype", |a| a.help("Precision of the predictors' matrix products: f32, or bf16 inputs with f32 accumulation (docs/kernels.md §8); the encoder's SlotMixer decoder, which draws the masks, stays f32")))]
pub struct FiguresArgs {
    /// Output folder of `ljepa extract` (holds manifest.json)
    #[arg(long)]
    pub slots: PathBuf,
    /// The exported encoder the slots were extracted with, with its SlotMixer decoder
    #[arg(long)]
    pub encoder: PathBuf,
    /// Exported or fine-tuned predictor, or a fine-tuning run folder (every checkpoint it kept); repeat for several (one row each)
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<PathBuf>,
    /// The LIBERO data folder given to `extract` (the frames are read from its files)
    #[arg(long)]
    pub data: PathBuf,
    /// Which trajectory: entry N (0-based) of the seeded list `report` scores with the same --slots, --predictor, --horizons, --seed and --trajectories (report.json's `trajectories[N]`)
    #[arg(long)]
    pub trajectory: usize,
    /// Size of that list (report's --trajectories)
    #[arg(long, default_value_t = 100)]
    pub trajectories: usize,
    /// Which demos the list is drawn from
    #[arg(long, value_parser = crate::choice::<Split>(), default_value = "test")]
    pub split: Split,
    /// Horizons k (predicted frames), one column each: comma-separated, each ≥ 1, none twice
    #[arg(long, default_value = "1,3,5,10")]
    pub horizons: Horizons,
    /// Seed of the trajectory/start choice (and of the random and shuffled actions), as report's
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Predicted frames appended per predictor call, 1..=T_p [default: T_p, every frame of a call, as the public code's rollout]
    #[arg(long)]
    pub stride: Option<usize>,
    /// With --condition other than gt: keep the history's own action tokens (only the last history frame's and the appended frames' take the condition's)
    #[arg(long)]
    pub keep_history_actions: bool,
    /// Do not Hungarian-reorder predicted slots before appending them
    #[arg(long)]
    pub no_reorder: bool,
    /// Actions the predictors are rolled out under
    #[arg(long, value_parser = crate::choice::<Condition>(), default_value = "gt")]
    pub condition: Condition,
    /// The zero condition: raw zero actions, normalised (raw), or zeros in normalised space (normalised)
    #[arg(long, value_parser = crate::choice::<ZeroMode>(), default_value = "raw")]
    pub zero_mode: ZeroMode,
    /// Side of a grid cell in pixels [default: the encoder's input size]
    #[arg(long)]
    pub cell_size: Option<usize>,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Output folder: figure2.png, figures.json, figure2_masks.safetensors
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &FiguresArgs) -> Result<()> {
    let device = parse_device(&a.device)?;
    let t0 = Instant::now();
    let out = run_figures(
        &FiguresOptions {
            slots: a.slots.clone(),
            encoder: a.encoder.clone(),
            predictors: a.predictors.clone(),
            data: a.data.clone(),
            trajectory: a.trajectory,
            trajectories: a.trajectories,
            split: a.split,
            horizons: a.horizons.clone(),
            seed: a.seed,
            stride: a.stride,
            history_actions: HistoryActions::keeping(a.keep_history_actions),
            reorder: !a.no_reorder,
            condition: a.condition,
            zero_mode: a.zero_mode,
            cell_size: a.cell_size,
            out: a.out.clone(),
            precision: a.precision.dtype,
            progress: !a.no_progress,
        },
        &device,
    )?;
    eprintln!(
        "wrote {} ({} × {} px) and figures.json in {:.1} s",
        out.png.display(),
        out.size.0,
        out.size.1,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
