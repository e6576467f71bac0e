//! The training loop, independent of the model: the model is a set of named `Var`s and a loss
//! closure. It owns the optimiser, schedule, clipping, EMA, RNG, metrics and checkpoints, and
//! resumes exactly: everything a step reads is either in the checkpoint (weights, EMA, moments,
//! step counts, RNG position) or recomputed from it (learning rates from the step, data order
//! from (seed, epoch), see [`super::rng::epoch_batch`]).
//!
//! One step `s` (0-based; the checkpoint and metrics count `s + 1` steps done):
//! 1. each group's lr = schedule factor(s) × its base lr;
//! 2. `loss_fn` computes the total loss (and named terms), drawing randomness from the run's RNG;
//! 3. backward; the global gradient norm is computed, and the gradients clipped if asked;
//! 4. AdamW step, then EMA update;
//! 5. one metrics line; every `ckpt_every` steps and at the end, the checkpoint (after the
//!    metrics line, so a checkpoint at step S always has its S lines before it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};

use super::checkpoint::{self as ckpt, LoopSettings, TrainCheckpoint, TrainMeta};
use super::ema::Ema;
use super::metrics::{MetricsWriter, StepRecord};
use super::optim::{AdamW, ParamGroup};
use super::rng::TrainRng;
use super::schedule::Schedule;
use crate::formats::TRAIN_META_VERSION;

pub(crate) const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
pub(crate) const METRICS_FILE: &str = "metrics.jsonl";
/// Name of the training RNG stream in `ljepa.train.rng`.
pub(crate) const RNG_TRAIN: &str = "train";

/// The settings of a `Trainer`: the run folder, the loop's options, and what the checkpoint
/// records.
#[derive(Debug, Clone)]
pub struct TrainerConfig {
    /// Run folder: `checkpoint.safetensors` and `metrics.jsonl` live there.
    pub run_dir: PathBuf,
    /// Optimiser steps of the whole run.
    pub total_steps: u64,
    /// Seed of the training stream (`rng` of the loss closure).
    pub seed: u64,
    /// The learning-rate schedule, applied to every group's base lr.
    pub schedule: Schedule,
    /// Max global gradient norm (`--clip`); `None`: no clipping.
    pub clip: Option<f64>,
    /// EMA decay (`--ema`) and the weights it covers; `None`: no EMA.
    pub ema: Option<(f64, Vec<String>)>,
    /// Checkpoint every this many steps (and always at the end).
    pub ckpt_every: u64,
    /// Also keep the checkpoint of every this many steps, as `checkpoint-step-<step>.safetensors`
    /// beside the latest (0: keep none).
    pub keep_every: u64,
    /// `ljepa.kind` of the checkpoint (the model's export kind).
    pub kind: String,
    /// `ljepa.config`: the model configuration, as the model's export writes it.
    pub model_config: serde_json::Value,
    /// `ljepa.source` of the checkpoint: where the initial model came from.
    pub source: Option<serde_json::Value>,
    /// Every training option; a resume refuses a checkpoint whose options differ.
    pub train_config: serde_json::Value,
    /// Normalisation statistics of the training data, recorded (and matched on resume).
    pub data_stats: serde_json::Value,
    /// SHA-256 of every input file, by role; a resume refuses different inputs.
    pub inputs: BTreeMap<String, String>,
    /// Continue from `run_dir/checkpoint.safetensors` when it exists.
    pub resume: bool,
}

/// `RUN/checkpoint-step-<step, 8 digits>.safetensors`: a kept checkpoint (`--keep-every`), named
/// so that the files sort in step order.
pub(crate) fn kept_checkpoint_path(run_dir: &Path, step: u64) -> PathBuf {
    run_dir.join(format!("{KEPT_CHECKPOINT_PREFIX}{step:08}.safetensors"))
}

/// The file-name prefix of a kept checkpoint.
pub(crate) const KEPT_CHECKPOINT_PREFIX: &str = "checkpoint-step-";

/// What the loss closure returns.
pub struct StepLoss {
    /// The scalar that is differentiated.
    pub total: Tensor,
    /// Named terms to log (their values only; `total` is logged as well).
    pub terms: Vec<(String, f64)>,
    /// Anything else to record in this step's metrics line.
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// What the loss closure sees.
pub struct StepCtx<'a> {
    /// 0-based index of this step.
    pub step: u64,
    /// The live weights by name; the closure builds its forward from them.
    pub vars: &'a BTreeMap<String, Var>,
    /// The training stream, for the step's random draws (masks, derangements, dropout),
    /// checkpointed with the run.
    pub rng: &'a mut TrainRng,
}

/// The training loop: AdamW, schedule, clipping, EMA, RNG, metrics and checkpoints around a
/// caller's loss closure, resumable bit for bit (module docs).
pub struct Trainer {
    cfg: TrainerConfig,
    vars: BTreeMap<String, Var>,
    opt: AdamW,
    base_lr: BTreeMap<String, f64>,
    ema: Option<Ema>,
    rng: TrainRng,
    step: u64,
    /// Always `Some` once `new` returns (opened after a possible restore, which sets the step).
    metrics: Option<MetricsWriter>,
}

impl Trainer {
    /// Sets up a run over `vars` (name → Var, initialised by the caller) and `groups` (base lrs
    /// in `ParamGroup::lr`). With `cfg.resume` and a checkpoint in the run folder, restores it;
    /// without `resume`, refuses a run folder that already holds a checkpoint.
    pub fn new(
        cfg: TrainerConfig,
        vars: BTreeMap<String, Var>,
        groups: Vec<ParamGroup>,
    ) -> Result<Self> {
        if cfg.ckpt_every == 0 {
            bail!("checkpoint interval must be > 0 steps");
        }
        if cfg.schedule.total_steps != cfg.total_steps {
            bail!(
                "the schedule covers {} steps but the run has {}",
                cfg.schedule.total_steps,
                cfg.total_steps
            );
        }
        let base_lr = groups.iter().map(|g| (g.name.clone(), g.lr)).collect();
        let opt = AdamW::new(groups, &vars)?;
        let ema = match &cfg.ema {
            Some((d, names)) => Some(Ema::new(*d, &vars, names)?),
            None => None,
        };
        std::fs::create_dir_all(&cfg.run_dir)
            .with_context(|| format!("{}: cannot create the run folder", cfg.run_dir.display()))?;
        let ck_path = cfg.run_dir.join(CHECKPOINT_FILE);
        let metrics_path = cfg.run_dir.join(METRICS_FILE);
        let exists = ck_path.exists();
        if exists && !cfg.resume {
            bail!(
                "{}: the run folder already holds a checkpoint; pass --resume to continue it, or choose another folder",
                ck_path.display()
            );
        }
        let mut t = Self {
            rng: TrainRng::from_seed(cfg.seed),
            metrics: None,
            cfg,
            vars,
            opt,
            base_lr,
            ema,
            step: 0,
        };
        if exists {
            t.restore(&ck_path)?;
            t.metrics = Some(MetricsWriter::resume(&metrics_path, t.step)?);
            tracing::info!(
                "{}: resumed at step {} of {}",
                ck_path.display(),
                t.step,
                t.cfg.total_steps
            );
        } else {
            if t.cfg.resume {
                tracing::warn!(
                    "{}: no checkpoint to resume from; starting from step 0",
                    ck_path.display()
                );
            }
            t.metrics = Some(MetricsWriter::create(&metrics_path)?);
        }
        Ok(t)
    }

    /// Optimiser steps done so far (restored on resume).
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The live weights by name.
    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// The optimiser, with its groups and state.
    pub fn optimizer(&self) -> &AdamW {
        &self.opt
    }

    /// The EMA of the configured weights; None without one.
    pub fn ema(&self) -> Option<&Ema> {
        self.ema.as_ref()
    }

    pub(crate) fn checkpoint_path(&self) -> PathBuf {
        self.cfg.run_dir.join(CHECKPOINT_FILE)
    }

    /// Where `--keep-every` keeps the checkpoint of `step`.
    pub(crate) fn kept_checkpoint_path(&self, step: u64) -> PathBuf {
        kept_checkpoint_path(&self.cfg.run_dir, step)
    }

    /// Runs the remaining steps. `after_step(steps_done)` is called after each step's metrics
    /// line and checkpoint (e.g. for evaluation hooks).
    pub fn run(
        &mut self,
        mut loss_fn: impl FnMut(&mut StepCtx) -> Result<StepLoss>,
        mut after_step: impl FnMut(u64) -> Result<()>,
    ) -> Result<()> {
        while self.step < self.cfg.total_steps {
            let s = self.step;
            let mut lr = BTreeMap::new();
            for (g, base) in &self.base_lr {
                let v = self.cfg.schedule.lr(*base, s);
                self.opt.set_lr(g, v)?;
                lr.insert(g.clone(), v);
            }
            let out = loss_fn(&mut StepCtx {
                step: s,
                vars: &self.vars,
                rng: &mut self.rng,
            })
            .with_context(|| format!("step {}: loss", s + 1))?;
            let total = out
                .total
                .to_dtype(candle_core::DType::F32)?
                .to_scalar::<f32>()
                .with_context(|| format!("step {}: the total loss must be a scalar", s + 1))?
                as f64;
            if !total.is_finite() {
                bail!("step {}: the loss is {total}", s + 1);
            }
            let mut grads = out.total.backward()?;
            let grad_norm = match self.cfg.clip {
                Some(c) => self.opt.clip_grad_norm(&mut grads, c)?,
                None => self.opt.grad_norm(&grads)?,
            };
            // A gradient this large squares past f32's range in AdamW's second moment: that
            // moment turns infinite, the parameter's update is 0 from then on (m / √∞), and the
            // run goes on looking healthy while part of the model is frozen. Stop before the
            // update instead, with the last checkpoint intact.
            // (Clipped gradients cannot get there.)
            if !grad_norm.is_finite()
                || (self.cfg.clip.is_none() && grad_norm >= (f32::MAX as f64).sqrt())
            {
                bail!(
                    "step {}: the gradient norm is {grad_norm:.3e}, beyond what AdamW's float32 \
                     second moment can hold: the run is diverging (lower --lr, or set --clip); \
                     the last checkpoint in {} is intact",
                    s + 1,
                    self.cfg.run_dir.display()
                );
            }
            self.opt.step(&grads)?;
            if let Some(e) = &mut self.ema {
                e.update(&self.vars)?;
            }
            self.step = s + 1;
            let mut loss: BTreeMap<String, f64> = out.terms.into_iter().collect();
            loss.insert("total".into(), total);
            let metrics = self.metrics.as_mut().expect("opened by Trainer::new");
            metrics.write(&StepRecord {
                step: self.step,
                loss,
                lr,
                grad_norm: Some(grad_norm),
                extra: out.extra,
            })?;
            // the kept checkpoint goes first: once the latest checkpoint says step S, the kept
            // one of S exists (a resume from S would never write it); a run killed between the
            // two redoes the step and writes the same bytes again
            if self.cfg.keep_every > 0 && self.step.is_multiple_of(self.cfg.keep_every) {
                self.save(&self.kept_checkpoint_path(self.step))?;
            }
            if self.step.is_multiple_of(self.cfg.ckpt_every) || self.step == self.cfg.total_steps {
                self.save(&self.checkpoint_path())?;
            }
            after_step(self.step)?;
        }
        Ok(())
    }

    /// Writes the full training state to `path` (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let weights = self
            .vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_detached_tensor()))
            .collect();
        let (optim, optim_meta) = self.opt.export_state();
        let ck = TrainCheckpoint {
            kind: self.cfg.kind.clone(),
            config: self.cfg.model_config.clone(),
            source: self.cfg.source.clone(),
            weights,
            ema: self
                .ema
                .as_ref()
                .map(|e| e.tensors().clone())
                .unwrap_or_default(),
            optim: optim.into_iter().collect(),
            meta: TrainMeta {
                version: TRAIN_META_VERSION,
                step: self.step,
                total_steps: self.cfg.total_steps,
                seed: self.cfg.seed,
                rng: [(RNG_TRAIN.to_string(), self.rng.state())].into(),
                optim: optim_meta,
                ema: self.ema.as_ref().map(|e| e.meta()),
                data_stats: self.cfg.data_stats.clone(),
                inputs: self.cfg.inputs.clone(),
                train_config: self.cfg.train_config.clone(),
                loop_settings: self.loop_settings(),
            },
        };
        ckpt::write(path, &ck)?;
        tracing::info!("{}: checkpoint at step {}", path.display(), self.step);
        Ok(())
    }

    fn loop_settings(&self) -> LoopSettings {
        LoopSettings {
            schedule: self.cfg.schedule,
            clip: self.cfg.clip,
            base_lr: self.base_lr.clone(),
        }
    }

    fn restore(&mut self, path: &Path) -> Result<()> {
        let p = path.display().to_string();
        let device = self
            .vars
            .values()
            .next()
            .map(|v| v.device().clone())
            .unwrap_or(Device::Cpu);
        let ck = ckpt::read(path, &self.cfg.kind, &device)?;
        let m = &ck.meta;
        let same = |what: &str, a: &serde_json::Value, b: &serde_json::Value| -> Result<()> {
            if a != b {
                bail!("{p}: the checkpoint's {what} differs from this run's:\n  checkpoint: {a}\n  this run:   {b}\nresume with the same options, or start a new run folder");
            }
            Ok(())
        };
        same("model configuration", &ck.config, &self.cfg.model_config)?;
        same("training options", &m.train_config, &self.cfg.train_config)?;
        same("data statistics", &m.data_stats, &self.cfg.data_stats)?;
        same(
            "input files",
            &serde_json::to_value(&m.inputs)?,
            &serde_json::to_value(&self.cfg.inputs)?,
        )?;
        same(
            "schedule, clipping and base learning rates",
            &serde_json::to_value(&m.loop_settings)?,
            &serde_json::to_value(self.loop_settings())?,
        )?;
        if m.total_steps != self.cfg.total_steps || m.seed != self.cfg.seed {
            bail!(
                "{p}: the checkpoint is of a {}-step run with seed {}, this run has {} steps and seed {}",
                m.total_steps,
                m.seed,
                self.cfg.total_steps,
                self.cfg.seed
            );
        }
        for (n, v) in &self.vars {
            let t = ck
                .weights
                .get(n)
                .with_context(|| format!("{p}: weight `{n}` is missing"))?;
            if t.dims() != v.dims() {
                bail!(
                    "{p}: weight `{n}` has shape {:?}, the model's is {:?}",
                    t.dims(),
                    v.dims()
                );
            }
            v.set(&t.to_dtype(v.dtype())?)?;
        }
        if let Some(extra) = ck.weights.keys().find(|k| !self.vars.contains_key(*k)) {
            bail!("{p}: weight `{extra}` is not part of this model");
        }
        match (&mut self.ema, &m.ema) {
            (Some(e), Some(em)) => e.import(
                &ck.ema
                    .iter()
                    .map(|(n, t)| (format!("{}{n}", super::ema::EMA_PREFIX), t.clone()))
                    .collect(),
                em,
                &p,
            )?,
            (None, None) => {}
            (Some(_), None) => bail!("{p}: holds no EMA, but this run keeps one"),
            (None, Some(_)) => bail!("{p}: holds an EMA, but this run keeps none"),
        }
        for (saved, here) in m.optim.groups.iter().zip(self.opt.groups()) {
            let settings = |g: &ParamGroup| (g.weight_decay, g.betas, g.eps);
            if saved.name == here.name && settings(saved) != settings(here) {
                bail!(
                    "{p}: group `{}` was trained with (weight decay, betas, eps) = {:?}, this run has {:?}",
                    saved.name,
                    settings(saved),
                    settings(here)
                );
            }
        }
        self.opt.import_state(&ck.optim, &m.optim, &p)?;
        let rs = m
            .rng
            .get(RNG_TRAIN)
            .with_context(|| format!("{p}: no `{RNG_TRAIN}` RNG state"))?;
        self.rng = TrainRng::from_state(rs).with_context(|| format!("{p}: bad RNG state"))?;
        self.step = m.step;
        Ok(())
    }
}
