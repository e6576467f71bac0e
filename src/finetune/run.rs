//! One fine-tuning run: checks the inputs, builds the trainable model over `Var`s, and drives
//! the generic resumable [`Trainer`] with the losses of [`super::loss`], evaluating the GT-Zero
//! gap every `eval_every` steps.
//!
//! Run folder: `checkpoint.safetensors` (the training checkpoint, readable by `predict`,
//! `report` and rollouts as an exported predictor), `metrics.jsonl` (one line per step: every
//! loss term, the learning rates, the gradient norm), `eval.jsonl` (one line per evaluation,
//! in the same record format, the numbers under `extra.eval`), `delta_vs_step.png` (Δ against
//! step, the paper's Figure 1 curve) and `config.json` (the resolved settings).
//!
//! Every random draw of a step (masked slots, the contrastive derangement, dropout) comes from
//! the trainer's checkpointed stream in a fixed order, and the data order from (seed, epoch),
//! so a resumed run reproduces an uninterrupted one bit for bit.
//!
//! [`run`]'s steps, in order, each a function here: `check_settings`, `check_inputs`,
//! `initial_vars`, `param_groups`, `trainer_config`, `write_config`, the `EvalLog`, `train_loop`
//! (whose every step is [`step_losses`]) and `plot`. The file is over 600 lines because these
//! steps stay together, in the order a run takes them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use serde_json::json;

use super::config::FinetuneConfig;
use super::data::Windows;
use super::eval::{plot_delta, EvalResult, EvalSet, EvalSpec};
use super::loss::{build, Batch, Draws, FinetuneModel, InverseDynamics, Losses, INV_PREFIX};
use crate::data::slots::Manifest;
use crate::formats::kind;
use crate::io::LjepaFile;
use crate::io::{sha256_file, write_bytes_atomic, write_json_atomic};
use crate::models::cjepa::{
    draw_keep_mask, expected_tensor_names, fixed_mask_indices, Cjepa, CjepaConfig, DropoutSource,
    MaskingConfig, MaskingMode,
};
use crate::train::metrics::{read_evals, MetricsWriter, StepRecord};
use crate::train::optim::ParamGroup;
use crate::train::rng::{epoch_batch, TrainRng};
use crate::train::schedule::Schedule;
use crate::train::trainer::{StepCtx, StepLoss, Trainer, TrainerConfig};

pub(crate) const EVAL_FILE: &str = "eval.jsonl";
pub(crate) const PLOT_FILE: &str = "delta_vs_step.png";
pub(crate) const CONFIG_FILE: &str = "config.json";

/// Where a fine-tuning run reads from and writes to, and how it reports; the settings are a
/// separate `FinetuneConfig`.
pub struct RunInputs {
    /// The `cjepa_predictor` file the run starts from (`--init`).
    pub init: PathBuf,
    /// The slots folder whose training split the run trains on and whose test split it evaluates
    /// on.
    pub slots: PathBuf,
    /// The run folder: checkpoints, `config.json`, `eval.jsonl` and the delta-vs-step plot.
    pub out: PathBuf,
    /// Continue from the run folder's checkpoint (its settings must match), reproducing an
    /// uninterrupted run bit for bit.
    pub resume: bool,
    /// Test hook: after this step (its checkpoint and evaluation), mark OUT/.waiting and block.
    pub wait_at_step: Option<u64>,
    /// Show a progress bar over the steps.
    pub progress: bool,
    /// Called after every optimiser step (and its evaluation, on an evaluation step) with where
    /// the run stands; an error it returns stops the run there, as a kill would (the last
    /// checkpoint stays, `resume` continues from it). The Python package's progress callback.
    pub on_step: Option<StepObserver>,
}

/// [`RunInputs::on_step`]'s callback.
pub type StepObserver = std::sync::Arc<dyn Fn(&StepProgress) -> Result<()> + Send + Sync>;

/// What [`RunInputs::on_step`] is told after a step.
#[derive(Debug, Clone)]
pub struct StepProgress {
    /// Optimiser steps done, this one included.
    pub step: u64,
    /// The run's total steps.
    pub steps: u64,
    /// The evaluation made at this step, on an evaluation step.
    pub eval: Option<EvalResult>,
}

/// Dropout keep masks from the trainer's stream.
struct RngDropout<'a>(&'a mut TrainRng);

impl DropoutSource for RngDropout<'_> {
    fn keep_mask(
        &mut self,
        shape: &[usize],
        p: f64,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        Tensor::from_vec(self.keep_mask_values(shape, p)?, shape, device)
    }

    fn keep_mask_values(&mut self, shape: &[usize], p: f64) -> candle_core::Result<Vec<u8>> {
        Ok(draw_keep_mask(self.0.inner(), shape.iter().product(), p))
    }
}

/// The model configuration the run trains: the init file's, with the run's masking and FAC.
pub fn training_model_config(
    base: &CjepaConfig,
    c: &FinetuneConfig,
    what: &str,
) -> Result<CjepaConfig> {
    let mut cfg = base.clone();
    ensure!(
        c.mask_k <= cfg.num_slots,
        "--mask {} exceeds the predictor's {} object slots",
        c.mask_k,
        cfg.num_slots
    );
    let fixed_indices = match c.mask_mode {
        MaskingMode::Fixed => Some(fixed_mask_indices(cfg.num_slots, c.mask_k).with_context(
            || {
                format!(
                    "no C-JEPA fixed mask for {} slots (k = {}); use --mask-mode random",
                    cfg.num_slots, c.mask_k
                )
            },
        )?),
        MaskingMode::Random => None,
    };
    cfg.masking = MaskingConfig {
        k: c.mask_k,
        mode: c.mask_mode,
        fixed_indices,
    };
    if c.fac {
        ensure!(
            cfg.has_action(),
            "{what}: --fac needs a predictor with an action token (its layout is {:?})",
            cfg.token_order
        );
        cfg.fac = true;
    } else if cfg.fac {
        bail!("{what}: the predictor was exported with future action conditioning; keep --fac (or a FAC preset)");
    }
    if c.loss.contrastive > 0.0 || c.loss.inverse_dynamics > 0.0 {
        ensure!(
            cfg.has_action(),
            "{what}: the contrastive and inverse-dynamics losses need an action token; the predictor's layout is {:?}",
            cfg.token_order
        );
    }
    cfg.validate()
        .with_context(|| format!("{what}: the training configuration is inconsistent"))?;
    Ok(cfg)
}

/// Every option on its own, before any input is read or any file written (a bad value must
/// not surface later from inside candle, or after the run folder exists).
pub fn check_settings(c: &FinetuneConfig) -> Result<()> {
    ensure!(c.steps > 0, "--steps must be > 0");
    ensure!(c.batch >= 1, "--batch must be at least 1");
    ensure!(
        c.eval_trajectories >= 2,
        "--eval-trajectories must be at least 2 (the evaluation's bootstrap interval needs two)"
    );
    ensure!(
        c.loss.inv_hidden >= 1,
        "--inv-hidden must be at least 1 (the inverse-dynamics MLP's hidden width)"
    );
    for (name, v) in [
        ("--lr", c.lr),
        ("--action-lr", c.action_lr),
        ("--weight-decay", c.weight_decay),
        ("--margin", c.loss.margin),
        ("--contrastive", c.loss.contrastive),
        ("--inverse-dynamics", c.loss.inverse_dynamics),
    ] {
        ensure!(v.is_finite(), "{name} {v} is not a finite number");
    }
    ensure!(c.weight_decay >= 0.0, "--weight-decay must be >= 0");
    if let Some(clip) = c.clip {
        ensure!(
            clip.is_finite() && clip > 0.0,
            "--clip {clip} must be a positive number"
        );
    }
    if c.schedule != crate::train::schedule::ScheduleKind::Constant {
        ensure!(
            c.warmup < c.steps,
            "--warmup {} must be shorter than --steps {} for a cosine schedule",
            c.warmup,
            c.steps
        );
    }
    ensure!(c.eval_every > 0, "--eval-every must be > 0");
    ensure!(c.eval_horizon > 0, "--eval-horizon must be > 0");
    ensure!(
        c.batch >= 2 || c.loss.contrastive == 0.0,
        "--batch must be >= 2 for the contrastive loss (its negative deranges the batch)"
    );
    ensure!(
        c.lr > 0.0 && c.action_lr > 0.0,
        "learning rates must be > 0"
    );
    ensure!(c.loss.margin > 0.0, "--margin must be > 0");
    ensure!(
        c.loss.contrastive >= 0.0 && c.loss.inverse_dynamics >= 0.0,
        "loss weights must be >= 0"
    );
    ensure!(
        !c.eval_ema || c.ema.is_some(),
        "--eval-ema needs an EMA (--ema 0 turns it off)"
    );
    if let Some(e) = c.ema {
        ensure!((0.0..1.0).contains(&e), "--ema {e} must lie in [0, 1)");
    }
    Ok(())
}

/// Initial Var values: the init file's predictor and encoder tensors (its live weights when it
/// is itself a training checkpoint), and the inverse-dynamics head (from the init file when it
/// has one, else fresh from the seed).
pub fn initial_vars(
    file: &LjepaFile,
    cfg: &CjepaConfig,
    c: &FinetuneConfig,
    device: &Device,
) -> Result<BTreeMap<String, Var>> {
    let p = file.path.display();
    let mut vars = BTreeMap::new();
    for name in expected_tensor_names(cfg) {
        let t = file
            .tensors
            .get(&name)
            .with_context(|| format!("{p}: tensor `{name}` is missing"))?;
        vars.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
    }
    if c.loss.inverse_dynamics > 0.0 {
        let shapes = InverseDynamics::shapes(cfg.slot_dim, c.loss.inv_hidden, cfg.action_width());
        let have = shapes.iter().all(|(n, _)| file.tensors.contains_key(n));
        let init = if have {
            let mut v = vec![];
            for (n, s) in shapes {
                let t = file.tensors[&n].clone();
                ensure!(
                    t.dims() == s.as_slice(),
                    "{p}: `{n}` has shape {:?}, the inverse-dynamics head with --inv-hidden {} needs {s:?}",
                    t.dims(),
                    c.loss.inv_hidden
                );
                v.push((n, t));
            }
            v
        } else {
            InverseDynamics::init_tensors(
                c.seed,
                cfg.slot_dim,
                c.loss.inv_hidden,
                cfg.action_width(),
                device,
            )?
        };
        for (n, t) in init {
            vars.insert(n, Var::from_tensor(&t)?);
        }
    } else if file.tensors.keys().any(|k| k.starts_with(INV_PREFIX)) {
        tracing::warn!("{p}: its inverse-dynamics head is not trained in this run and is left out of the checkpoint");
    }
    Ok(vars)
}

/// The inputs of a run, each read and checked before the first step.
struct Checked {
    /// The init file's path, as given (error messages, the checkpoint's `source`).
    ip: String,
    file: LjepaFile,
    cfg: CjepaConfig,
    m: Manifest,
    windows: Windows,
}

/// Runs (or resumes) a fine-tuning run; returns the evaluations of the run, by step.
pub fn run(inp: &RunInputs, c: &FinetuneConfig, device: &Device) -> Result<Vec<(u64, EvalResult)>> {
    check_settings(c)?;
    let checked = check_inputs(inp, c, device)?;
    let vars = initial_vars(&checked.file, &checked.cfg, c, device)?;
    let tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let mut ft = build(tensors, &checked.cfg, &c.loss, DType::F32, device)?;
    ft.model.set_precision(c.dtype);
    let eval_set = EvalSet::new(
        &checked.m,
        &ft.model,
        &EvalSpec {
            horizon: c.eval_horizon,
            trajectories: c.eval_trajectories,
            seed: c.eval_seed,
            stride: c.eval_stride,
            zero_mode: c.eval_zero_mode,
            history_actions: c.eval_history_actions,
        },
        device,
    )?;
    let names: Vec<String> = vars.keys().cloned().collect();
    let groups = param_groups(&names, c);
    let tcfg = trainer_config(inp, c, &checked, names)?;
    let mut trainer = Trainer::new(tcfg, vars, groups)?;
    crate::io::remove_dead_temps(&inp.out);
    write_config(&inp.out, c, &checked.cfg)?;

    let mut eval_log = EvalLog::open(
        &inp.out,
        trainer.step(),
        eval_set,
        &ft.model,
        &checked.cfg,
        c,
        device,
    )?;
    let start = trainer.step();
    let done = read_evals::<EvalResult>(&eval_log.path)?;
    if start == 0 || (eval_log.is_eval_step(start) && done.last().map(|d| d.0) != Some(start)) {
        // the kill came between the checkpoint and its evaluation, or this is step 0
        eval_log.evaluate(start, trainer.ema().map(|e| e.tensors()))?;
    }
    train_loop(&mut trainer, &ft, &checked, &mut eval_log, inp, c, device)?;
    let evals = read_evals::<EvalResult>(&eval_log.path)?;
    plot(inp, c, &evals)?;
    Ok(evals)
}

/// The init file (as a predictor, through the loader's own checks), the training model
/// configuration, the slot folder and its training windows.
fn check_inputs(inp: &RunInputs, c: &FinetuneConfig, device: &Device) -> Result<Checked> {
    let ip = inp.init.display().to_string();
    let file = LjepaFile::open_kind(&inp.init, kind::CJEPA_PREDICTOR, device)?;
    // the loader's own layout checks (unknown tensors, inconsistent config), with its errors
    Cjepa::from_file(&file, device)?;
    let base: CjepaConfig = file.parse_config()?;
    let cfg = training_model_config(&base, c, &ip)?;
    let m = Manifest::open(&inp.slots)?;
    m.check_predictor(&cfg, &inp.init)?;
    let frames = cfg.total_frames();
    let windows = Windows::load(&m, frames, device)?;
    ensure!(
        c.batch <= windows.len(),
        "--batch {} exceeds the {} training windows of {frames} frames in {}",
        c.batch,
        windows.len(),
        m.path.display()
    );
    tracing::info!(
        windows = windows.len(),
        demos = windows.train_demos,
        "training windows of {frames} frames (stride 1) from the training split"
    );
    Ok(Checked {
        ip,
        file,
        cfg,
        m,
        windows,
    })
}

/// The optimiser groups: the predictor, and the action encoder at its own learning rate.
pub fn param_groups(names: &[String], c: &FinetuneConfig) -> Vec<ParamGroup> {
    let (action, rest): (Vec<String>, Vec<String>) = names
        .iter()
        .cloned()
        .partition(|n| n.starts_with("action_encoder."));
    let mut groups =
        vec![ParamGroup::new("predictor", c.lr, rest).with_weight_decay(c.weight_decay)];
    if !action.is_empty() {
        groups.push(
            ParamGroup::new("action_encoder", c.action_lr, action)
                .with_weight_decay(c.weight_decay),
        );
    }
    groups
}

/// The trainer's settings, with what a resume checks for equality (inputs, data statistics,
/// every training option).
fn trainer_config(
    inp: &RunInputs,
    c: &FinetuneConfig,
    checked: &Checked,
    names: Vec<String>,
) -> Result<TrainerConfig> {
    let Checked {
        ip,
        file,
        cfg,
        m,
        windows,
    } = checked;
    let frames = cfg.total_frames();
    let mut inputs = BTreeMap::new();
    inputs.insert("init".to_string(), sha256_file(&inp.init)?);
    inputs.insert("manifest".to_string(), m.sha256.clone());
    if let Some(e) = m.raw.get("encoder_sha256").and_then(|v| v.as_str()) {
        inputs.insert("encoder".to_string(), e.to_string());
    }
    // no paths here: a resume checks these for equality, and moving the slot folder is fine
    // (its manifest's hash is among the inputs)
    let data_stats = json!({
        "stats": m.raw.get("stats"),
        "std_floor": crate::data::slots::STD_FLOOR,
        "num_slots": m.num_slots, "slot_dim": m.slot_dim,
        "action_dim": m.action_dim, "proprio_dim": m.proprio_dim,
        "frameskip": m.raw.get("frameskip"),
        "train_windows": windows.len(), "window_frames": frames,
    });
    let train_config = serde_json::to_value(c)?;
    Ok(TrainerConfig {
        run_dir: inp.out.clone(),
        total_steps: c.steps,
        seed: c.seed,
        schedule: Schedule::new(c.schedule, c.steps, c.warmup)?,
        clip: c.clip,
        ema: c.ema.map(|d| (d, names)),
        ckpt_every: c.eval_every,
        keep_every: c.keep_every,
        kind: kind::CJEPA_PREDICTOR.to_string(),
        model_config: serde_json::to_value(cfg)?,
        source: Some(json!({
            "finetune": {"init": ip, "init_sha256": inputs["init"], "preset": c.preset},
            "init_source": file.source,
        })),
        train_config,
        data_stats,
        inputs,
        resume: inp.resume,
    })
}

/// `config.json`: the resolved settings and the trained model's configuration.
fn write_config(out: &Path, c: &FinetuneConfig, cfg: &CjepaConfig) -> Result<()> {
    write_json_atomic(
        &out.join(CONFIG_FILE),
        &json!({"finetune": c, "model": cfg}),
    )
}

/// One step's losses on the batch `b`, with the step's draws from `rng` in a fixed order: the
/// masked slots, the contrastive derangement, then dropout inside the forwards. Returns the
/// losses and the masked slots. (The benchmark's step, benches/common, calls it too.)
pub fn step_losses(
    ft: &FinetuneModel,
    b: &Batch,
    cfg: &CjepaConfig,
    c: &FinetuneConfig,
    rng: &mut TrainRng,
) -> Result<(Losses, Vec<usize>)> {
    let masked = match c.mask_mode {
        MaskingMode::Random => rng.subset(cfg.num_slots, c.mask_k)?,
        MaskingMode::Fixed => cfg.fixed_mask().unwrap_or_default(),
    };
    let perm = if c.loss.contrastive > 0.0 {
        Some(rng.derangement(c.batch)?)
    } else {
        None
    };
    let mut drop = RngDropout(rng);
    let l = ft.losses(
        b,
        Draws {
            masked: masked.clone(),
            perm,
            dropout: (cfg.dropout > 0.0).then_some(&mut drop as &mut dyn DropoutSource),
        },
    )?;
    Ok((l, masked))
}

/// The evaluation log, `eval.jsonl`, and what an evaluation needs.
struct EvalLog<'a> {
    path: PathBuf,
    log: MetricsWriter,
    set: EvalSet,
    /// The live weights' model (shares the trained `Var`s).
    live: &'a Cjepa,
    cfg: &'a CjepaConfig,
    c: &'a FinetuneConfig,
    device: &'a Device,
    bootstrap_seed: u64,
}

impl<'a> EvalLog<'a> {
    /// Opens the log, cut back to the checkpoint's step on resume, as the metrics are.
    fn open(
        out: &Path,
        start: u64,
        set: EvalSet,
        live: &'a Cjepa,
        cfg: &'a CjepaConfig,
        c: &'a FinetuneConfig,
        device: &'a Device,
    ) -> Result<Self> {
        let path = out.join(EVAL_FILE);
        let log = if start > 0 {
            MetricsWriter::resume(&path, start)?
        } else {
            MetricsWriter::create(&path)?
        };
        Ok(Self {
            path,
            log,
            set,
            live,
            cfg,
            c,
            device,
            bootstrap_seed: c.eval_seed.wrapping_mul(1_000_003),
        })
    }

    fn is_eval_step(&self, s: u64) -> bool {
        s.is_multiple_of(self.c.eval_every) || s == self.c.steps
    }

    /// The EMA weights' model when the run evaluates them, else `None` (the live model).
    fn eval_model(&self, ema: Option<&BTreeMap<String, Tensor>>) -> Result<Option<Cjepa>> {
        match ema {
            Some(t) if self.c.eval_ema => {
                let vb = candle_nn::VarBuilder::from_tensors(
                    t.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
                    DType::F32,
                    self.device,
                );
                Ok(Some(Cjepa::new(&vb, self.cfg)?))
            }
            _ => Ok(None),
        }
    }

    fn evaluate(
        &mut self,
        step: u64,
        ema: Option<&BTreeMap<String, Tensor>>,
    ) -> Result<EvalResult> {
        let em = self.eval_model(ema)?;
        let r = self
            .set
            .evaluate(em.as_ref().unwrap_or(self.live), self.bootstrap_seed)?;
        tracing::info!(
            step,
            "eval: GT cos@{k} {:.4}, Zero {:.4}, Δ {:+.4} [{:+.4}, {:+.4}] over {} test windows",
            r.gt_cos,
            r.zero_cos,
            r.delta.mean,
            r.delta.lo,
            r.delta.hi,
            r.trajectories,
            k = r.horizon
        );
        let mut extra = BTreeMap::new();
        extra.insert("eval".to_string(), serde_json::to_value(&r)?);
        extra.insert(
            "weights".to_string(),
            json!(if em.is_some() { "ema" } else { "live" }),
        );
        self.log.write(&StepRecord {
            step,
            extra,
            ..Default::default()
        })?;
        Ok(r)
    }
}

/// The remaining steps, with an evaluation at every evaluation step.
fn train_loop(
    trainer: &mut Trainer,
    ft: &FinetuneModel,
    checked: &Checked,
    eval_log: &mut EvalLog,
    inp: &RunInputs,
    c: &FinetuneConfig,
    device: &Device,
) -> Result<()> {
    let (cfg, windows) = (&checked.cfg, &checked.windows);
    let start = trainer.step();
    // log lines (each step's losses, the evaluations) are written around the bar
    let template = "{bar:40} {pos}/{len} steps {per_sec} eta {eta} {msg}";
    let (bar, _shown) = crate::progress::bar(c.steps, template, inp.progress);
    bar.set_position(start);
    let (batch, seed, n_win) = (c.batch, c.seed, windows.len());
    let loss_fn = |ctx: &mut StepCtx| -> Result<StepLoss> {
        let ids = epoch_batch(seed, ctx.step, n_win, batch)?;
        let b = windows.batch(&ids, cfg, DType::F32)?;
        let (l, masked) = step_losses(ft, &b, cfg, c, ctx.rng)?;
        let mut terms = vec![];
        for (n, t) in &l.terms {
            terms.push((n.clone(), t.to_dtype(DType::F64)?.to_scalar::<f64>()?));
        }
        let mut extra = BTreeMap::new();
        extra.insert("masked".to_string(), json!(masked));
        if let Some(f) = l.hinge_active {
            // the fraction of the batch whose contrastive hinge is active (0: the margin is met)
            extra.insert("contrast_active".to_string(), json!(f));
        }
        Ok(StepLoss {
            total: l.total,
            terms,
            extra,
        })
    };
    let out = inp.out.clone();
    let wait = inp.wait_at_step;
    // the trainer is borrowed by `run`; the EMA for evaluation is read through a pointer-free
    // route: evaluations of EMA weights reopen the checkpoint just written at that step.
    let ck_path = trainer.checkpoint_path();
    trainer.run(loss_fn, |step| {
        bar.set_position(step);
        let mut eval = None;
        if eval_log.is_eval_step(step) {
            let ema = if c.eval_ema {
                let f = LjepaFile::open_kind(&ck_path, kind::CJEPA_PREDICTOR, device)?;
                let v = crate::train::checkpoint::ema_view(&f)?;
                Some(
                    v.tensors
                        .iter()
                        .map(|(k, t)| (k.clone(), t.clone()))
                        .collect::<BTreeMap<_, _>>(),
                )
            } else {
                None
            };
            eval = Some(eval_log.evaluate(step, ema.as_ref())?);
        }
        if let Some(f) = &inp.on_step {
            f(&StepProgress {
                step,
                steps: c.steps,
                eval,
            })?;
        }
        if wait == Some(step) {
            write_bytes_atomic(&out.join(".waiting"), step.to_string().as_bytes())?;
            tracing::info!("step {step}: waiting to be killed (--wait-at-step)");
            // bounded, so that an orphan whose test died does not live forever
            std::thread::sleep(std::time::Duration::from_secs(600));
            bail!("--wait-at-step {step}: nobody killed this process");
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    Ok(())
}

/// `delta_vs_step.png`: Δ against step, labelled by the preset.
fn plot(inp: &RunInputs, c: &FinetuneConfig, evals: &[(u64, EvalResult)]) -> Result<()> {
    plot_delta(
        &inp.out.join(PLOT_FILE),
        &c.preset
            .map(|p| format!("{p:?}").to_lowercase())
            .unwrap_or_else(|| "fine-tuned".into()),
        evals,
    )
}
