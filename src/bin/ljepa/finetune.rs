//! `ljepa finetune`: fine-tunes an exported (or fine-tuned) C-JEPA predictor on the slots of
//! `ljepa extract` with docs/protocol.md §4's losses; presets reproduce the paper's variants.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::{Args, ValueEnum};

use libero_jepa::device::parse_device;
use libero_jepa::eval::rollout::ZeroMode;
use libero_jepa::finetune::config::{FinetuneConfig, Overrides, Preset};
use libero_jepa::finetune::loss::PredLoss;
use libero_jepa::finetune::run::{run as run_finetune, RunInputs};
use libero_jepa::models::cjepa::MaskingMode;
use libero_jepa::models::ops::Precision;
use libero_jepa::train::schedule::ScheduleKind;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MaskModeArg {
    /// A fresh set of masked slots per batch, from the run's seeded stream
    Random,
    /// C-JEPA's numpy RandomState(42) set, the same every step
    Fixed,
}

#[derive(Args, Debug, Clone)]
pub struct FinetuneArgs {
    /// Predictor to start from (an export, or a fine-tuning checkpoint: its live weights)
    #[arg(long)]
    pub init: PathBuf,
    /// Output folder of `ljepa extract` (manifest.json, per-task HDF5)
    #[arg(long)]
    pub slots: PathBuf,
    /// Run folder: checkpoint.safetensors, metrics.jsonl, eval.jsonl, delta_vs_step.png
    #[arg(long)]
    pub out: PathBuf,
    /// The paper's variants: oc-jepa, v6b (H-MSE), v6d (FAC), v6e (contrastive), v6f (inverse dynamics); and v6b-lr5, the ablation (v6b with v6e's 5× action-encoder lr, no contrastive term); options given here override it
    #[arg(long, value_parser = crate::choice::<Preset>())]
    pub preset: Option<Preset>,
    /// Future-slot loss: hmse (Hungarian-matched, Σ over D) or mse (element mean) [default: hmse]
    #[arg(long, value_parser = crate::choice::<PredLoss>())]
    pub pred_loss: Option<PredLoss>,
    /// Weight λ of the contrastive action loss (0: off) [default: 0; v6e: 0.1]
    #[arg(long, value_name = "λ")]
    pub contrastive: Option<f64>,
    /// Margin m of the contrastive hinge [default: 0.5]
    #[arg(long)]
    pub margin: Option<f64>,
    /// Weight λ of the inverse-dynamics loss (0: off) [default: 0; v6f: 0.05]
    #[arg(long, value_name = "λ")]
    pub inverse_dynamics: Option<f64>,
    /// Hidden width of the inverse-dynamics MLP [default: 256]
    #[arg(long)]
    pub inv_hidden: Option<usize>,
    /// Future action conditioning: future action tokens carry the encoded actions
    #[arg(long)]
    pub fac: bool,
    /// Masked object slots per batch (0: none, OC-JEPA) [default: the init file's; presets: 3]
    #[arg(long, value_name = "k")]
    pub mask: Option<usize>,
    /// How the masked slots are chosen [default: the init file's; presets: random]
    #[arg(long, value_enum)]
    pub mask_mode: Option<MaskModeArg>,
    /// Base learning rate (predictor, proprio encoder, inverse-dynamics head) [default: 2e-4]
    #[arg(long)]
    pub lr: Option<f64>,
    /// Learning rate of the action encoder's group [default: 1e-3; presets other than v6e: 2e-4]
    #[arg(long)]
    pub action_lr: Option<f64>,
    /// AdamW decoupled weight decay [default: 0.01]
    #[arg(long)]
    pub weight_decay: Option<f64>,
    /// Optimiser steps [default: 1000]
    #[arg(long)]
    pub steps: Option<u64>,
    /// Windows per batch [default: 64]
    #[arg(long)]
    pub batch: Option<usize>,
    /// Seed of the data order, masking, derangements, dropout and new heads [default: 0]
    #[arg(long)]
    pub seed: Option<u64>,
    /// EMA decay of the weights (0: no EMA) [default: 0.996]
    #[arg(long)]
    pub ema: Option<f64>,
    /// Learning-rate schedule [default: cosine]
    #[arg(long, value_parser = crate::choice::<ScheduleKind>())]
    pub schedule: Option<ScheduleKind>,
    /// Linear warmup steps [default: 0]
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Clip the global gradient norm to this value [default: no clipping]
    #[arg(long)]
    pub clip: Option<f64>,
    /// Evaluate (GT-Zero gap) and checkpoint every E steps, and at the end [default: 100]
    #[arg(long, value_name = "E")]
    pub eval_every: Option<u64>,
    /// Rollout horizon k of the evaluation [default: 10]
    #[arg(long)]
    pub eval_horizon: Option<usize>,
    /// Held-out test windows in the evaluation batch [default: 32]
    #[arg(long)]
    pub eval_trajectories: Option<usize>,
    /// Seed of the evaluation windows (fixed across runs, so runs compare on the same batch) [default: 0]
    #[arg(long)]
    pub eval_seed: Option<u64>,
    /// Evaluate the EMA weights instead of the live ones
    #[arg(long)]
    pub eval_ema: bool,
    /// The evaluation's Zero condition: raw zero actions, normalised (raw), or zeros in normalised space, the mean action (normalised) [default: raw]
    #[arg(long, value_parser = crate::choice::<ZeroMode>())]
    pub eval_zero_mode: Option<ZeroMode>,
    /// Predicted frames appended per call in the evaluation's rollouts, 1..=T_p [default: T_p]
    #[arg(long)]
    pub eval_stride: Option<usize>,
    /// The evaluation's Zero condition keeps the history's own action tokens [default: it replaces them all]
    #[arg(long)]
    pub eval_keep_history_actions: bool,
    /// Also keep the checkpoint of every K-th step, as `checkpoint-step-<step>.safetensors` (the latest is still `checkpoint.safetensors`) [default: none]
    #[arg(long, value_name = "K")]
    pub keep_every: Option<u64>,
    /// Continue the run in --out from its checkpoint
    #[arg(long)]
    pub resume: bool,
    /// Print the resolved settings and exit
    #[arg(long)]
    pub dry_run: bool,
    /// Precision of the predictor's matrix products, forward and backward: f32, or bf16 inputs with f32 accumulation, f32 master weights and optimiser state (mixed precision; AMX tiles or AVX512-BF16 where the CPU has them) [default: f32]
    #[arg(long)]
    pub dtype: Option<Precision>,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
    /// Test hook: after this step, create OUT/.waiting and block until killed
    #[arg(long, hide = true)]
    pub wait_at_step: Option<u64>,
}

impl FinetuneArgs {
    pub fn overrides(&self) -> Overrides {
        Overrides {
            preset: self.preset,
            pred_loss: self.pred_loss,
            contrastive: self.contrastive,
            margin: self.margin,
            inverse_dynamics: self.inverse_dynamics,
            inv_hidden: self.inv_hidden,
            fac: self.fac,
            mask: self.mask,
            mask_mode: self.mask_mode.map(|m| match m {
                MaskModeArg::Random => MaskingMode::Random,
                MaskModeArg::Fixed => MaskingMode::Fixed,
            }),
            lr: self.lr,
            action_lr: self.action_lr,
            weight_decay: self.weight_decay,
            steps: self.steps,
            batch: self.batch,
            seed: self.seed,
            ema: self.ema,
            schedule: self.schedule,
            warmup: self.warmup,
            clip: self.clip,
            eval_every: self.eval_every,
            eval_horizon: self.eval_horizon,
            eval_trajectories: self.eval_trajectories,
            eval_seed: self.eval_seed,
            eval_ema: self.eval_ema,
            eval_zero_mode: self.eval_zero_mode,
            keep_every: self.keep_every,
            eval_stride: self.eval_stride,
            eval_keep_history_actions: self.eval_keep_history_actions,
            dtype: self.dtype,
        }
    }
}

pub fn run(a: &FinetuneArgs) -> Result<()> {
    let device = parse_device(&a.device)?;
    let file = libero_jepa::io::LjepaFile::open_kind(
        &a.init,
        libero_jepa::formats::kind::CJEPA_PREDICTOR,
        &device,
    )?;
    let base: libero_jepa::models::cjepa::CjepaConfig = file.parse_config()?;
    drop(file);
    let cfg = FinetuneConfig::resolve(
        &a.overrides(),
        (base.masking.k, base.masking.mode),
        base.fac,
    );
    libero_jepa::finetune::run::check_settings(&cfg)?;
    if a.dry_run {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let t0 = Instant::now();
    let evals = run_finetune(
        &RunInputs {
            init: a.init.clone(),
            slots: a.slots.clone(),
            out: a.out.clone(),
            resume: a.resume,
            wait_at_step: a.wait_at_step,
            progress: !a.no_progress,
            on_step: None,
        },
        &cfg,
        &device,
    )?;
    if let Some((step, r)) = evals.last() {
        println!(
            "{}: step {step}; GT cos@{k} {:.4}, Δ (GT − Zero) {:+.4} [{:+.4}, {:+.4}]",
            a.out.join("checkpoint.safetensors").display(),
            r.gt_cos,
            r.delta.mean,
            r.delta.lo,
            r.delta.hi,
            k = r.horizon
        );
    }
    eprintln!("finetune finished in {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
