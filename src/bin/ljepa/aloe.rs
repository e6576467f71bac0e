//! `ljepa aloe train`: trains the ALOE task-match head (SlotFormer's architecture) on the
//! ground-truth slots of an `ljepa extract` output's training split (docs/protocol.md §1.3).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};

use libero_jepa::device::parse_device;
use libero_jepa::task_match::benchmark::DEFAULT_QUESTION;
use libero_jepa::task_match::train::{
    check_settings, run as run_train, AloeTrainConfig, AloeTrainInputs, HeadShape,
};
use libero_jepa::train::schedule::ScheduleKind;

#[derive(Args, Debug, Clone)]
pub struct AloeArgs {
    #[command(subcommand)]
    pub command: AloeCommand,
}

#[derive(Subcommand, Debug, Clone)]
pub enum AloeCommand {
    /// Train the task-match head on ground-truth slots (training split), evaluated on the test split
    #[command(allow_negative_numbers = true)]
    Train(AloeTrainArgs),
}

#[derive(Args, Debug, Clone)]
pub struct AloeTrainArgs {
    /// Output folder of `ljepa extract` (manifest.json, per-task HDF5)
    #[arg(long)]
    pub slots: PathBuf,
    /// Run folder: head.safetensors, checkpoint.safetensors, metrics.jsonl, eval.jsonl, config.json
    #[arg(long)]
    pub out: PathBuf,
    /// Start from an exported ALOE head (export/export_aloe.py); its shape is kept [default: a fresh head from --seed]
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Continue the run in --out from its checkpoint
    #[arg(long)]
    pub resume: bool,
    /// Optimiser steps
    #[arg(long, default_value_t = 2000)]
    pub steps: u64,
    /// Training trajectories per step (four sequences each: the answer and three distractors)
    #[arg(long, default_value_t = 24)]
    pub batch: usize,
    /// Learning rate (SlotFormer's ALOE)
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Decoupled weight decay (0: Adam, as SlotFormer)
    #[arg(long, default_value_t = 0.0)]
    pub weight_decay: f64,
    /// Learning-rate schedule (warmup-cosine: SlotFormer's, from lr/100 up and back down to lr/100)
    #[arg(long, value_parser = crate::choice::<ScheduleKind>(), default_value = "warmup-cosine")]
    pub schedule: ScheduleKind,
    /// Warm-up steps [default: 10 % of --steps]
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Clip the global gradient norm to this value [default: no clipping]
    #[arg(long)]
    pub clip: Option<f64>,
    /// Keep an EMA of the weights with this decay; the head file and evaluations then use it [default: none]
    #[arg(long)]
    pub ema: Option<f64>,
    /// Seed of the data order, the choices, dropout and a fresh head's weights
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate on the test split, checkpoint and write head.safetensors every E steps, and at the end
    #[arg(long, value_name = "E", default_value_t = 200)]
    pub eval_every: u64,
    /// Seed of the test split's choices
    #[arg(long, default_value_t = 0)]
    pub eval_seed: u64,
    /// Also keep the checkpoint of every K-th step [default: none]
    #[arg(long, value_name = "K")]
    pub keep_every: Option<u64>,
    /// The question of every sequence
    #[arg(long, default_value = DEFAULT_QUESTION)]
    pub question: String,
    /// Frames every trajectory is resampled to [fresh head; default: 16]
    #[arg(long)]
    pub frames: Option<usize>,
    /// Transformer layers [fresh head; default: 12, SlotFormer's]
    #[arg(long)]
    pub layers: Option<usize>,
    /// Attention heads [fresh head; default: 8]
    #[arg(long)]
    pub heads: Option<usize>,
    /// Per-head token width minus the two flag dims: d_model = (input_dim + 2) × heads [fresh head; default: 16]
    #[arg(long)]
    pub input_dim: Option<usize>,
    /// Feed-forward width [fresh head; default: 512]
    #[arg(long)]
    pub ffn_dim: Option<usize>,
    /// Hidden width of the multiple-choice MLP [fresh head; default: 128]
    #[arg(long)]
    pub cls_mlp_dim: Option<usize>,
    /// Dropout [fresh head; default: 0.1]
    #[arg(long)]
    pub dropout: Option<f64>,
    /// The head reads raw slots instead of L2-normalised ones [fresh head]
    #[arg(long)]
    pub raw_slots: bool,
    /// Trajectories per forward in the evaluations (speed only)
    #[arg(long, default_value_t = 32)]
    pub eval_batch: usize,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
}

impl AloeTrainArgs {
    fn shape(&self) -> Result<Option<HeadShape>> {
        let given = self.frames.is_some()
            || self.layers.is_some()
            || self.heads.is_some()
            || self.input_dim.is_some()
            || self.ffn_dim.is_some()
            || self.cls_mlp_dim.is_some()
            || self.dropout.is_some()
            || self.raw_slots;
        if self.init.is_some() {
            anyhow::ensure!(
                !given,
                "--init takes the head's shape from the file; leave out --frames, --layers, --heads, --input-dim, --ffn-dim, --cls-mlp-dim, --dropout and --raw-slots"
            );
            return Ok(None);
        }
        let d = HeadShape::default();
        Ok(Some(HeadShape {
            frames: self.frames.unwrap_or(d.frames),
            input_dim: self.input_dim.unwrap_or(d.input_dim),
            heads: self.heads.unwrap_or(d.heads),
            layers: self.layers.unwrap_or(d.layers),
            ffn_dim: self.ffn_dim.unwrap_or(d.ffn_dim),
            cls_mlp_dim: self.cls_mlp_dim.unwrap_or(d.cls_mlp_dim),
            dropout: self.dropout.unwrap_or(d.dropout),
            slot_l2norm: !self.raw_slots,
        }))
    }
}

pub fn run(a: &AloeArgs) -> Result<()> {
    match &a.command {
        AloeCommand::Train(t) => train(t),
    }
}

fn train(a: &AloeTrainArgs) -> Result<()> {
    let c = AloeTrainConfig {
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        weight_decay: a.weight_decay,
        schedule: a.schedule,
        warmup: a.warmup,
        clip: a.clip,
        ema: a.ema,
        seed: a.seed,
        eval_every: a.eval_every,
        eval_seed: a.eval_seed,
        keep_every: a.keep_every.unwrap_or(0),
        question: a.question.clone(),
        head: a.shape()?,
    };
    // every option is checked before a file is read or written
    check_settings(&c)?;
    let device = parse_device(&a.device)?;
    let t0 = Instant::now();
    let evals = run_train(
        &AloeTrainInputs {
            slots: a.slots.clone(),
            out: a.out.clone(),
            init: a.init.clone(),
            resume: a.resume,
            progress: !a.no_progress,
            eval_batch: a.eval_batch,
        },
        &c,
        &device,
    )?;
    if let Some((step, e)) = evals.last() {
        println!(
            "step {step}: test task-match accuracy {:.1} % over {} trajectories (chance 25 %), loss {:.4}",
            100.0 * e.accuracy,
            e.n,
            e.loss
        );
    }
    eprintln!(
        "head written to {} in {:.1} s",
        a.out
            .join(libero_jepa::task_match::train::HEAD_FILE)
            .display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
