//! `aloe train`: the task-match head trained on ground-truth slots of the training split
//! (docs/protocol.md §1.3), evaluated on the test split, with the generic resumable
//! [`Trainer`] (AdamW groups, schedule, clipping, EMA, exact resume).
//!
//! One step: `batch` training trajectories (the epoch shuffle of (seed, epoch)), each with its
//! answer and three distractors drawn from the run's checkpointed stream, so four sequences per
//! trajectory; SlotFormer's multiple-choice loss, BCE with logits against 1 for the answer and
//! 0 for each distractor, averaged over the sequences (docs/cjepa.md §4.4). Defaults are
//! SlotFormer's ALOE recipe (docs/cjepa.md §4.6): Adam without weight decay at lr 1e-3, a linear
//! warm-up over 10 % of the steps from lr/100, then a cosine down to lr/100, dropout 0.1.
//!
//! Run folder: `checkpoint.safetensors` (the training state), `metrics.jsonl` (per step: the
//! loss, the batch's accuracy, lr, gradient norm), `eval.jsonl` (per evaluation: test accuracy
//! and loss), `head.safetensors` (the head at the last evaluation, EMA weights when the run
//! keeps an EMA, with its task-match settings: what `sweep --aloe` reads) and `config.json`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::error::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::benchmark::{
    draw_choices, instruction_pool, is_correct, repeat_per_choice, resample_slots, text_ids,
    tokenize, trajectories, Choices, TaskMatchSpec, Trajectory, Vocab, CHOICES,
};
use super::head::{check_head_fits, write_head};
use crate::data::slots::{read_demo, Manifest};
use crate::eval::windows::Split;
use crate::formats::kind;
use crate::io::LjepaFile;
use crate::io::{sha256_file, write_json_atomic};
use crate::models::aloe::{Aloe, AloeConfig};
use crate::models::cjepa::{draw_keep_mask, DropoutSource};
use crate::train::metrics::{read_evals, MetricsWriter, StepRecord};
use crate::train::optim::ParamGroup;
use crate::train::rng::{epoch_batch, TrainRng};
use crate::train::schedule::{Schedule, ScheduleKind};
use crate::train::trainer::{StepCtx, StepLoss, Trainer, TrainerConfig};

/// File name of the trained head in the run folder: an `aloe_head` file, the EMA weights when the
/// run keeps an EMA.
pub const HEAD_FILE: &str = "head.safetensors";
pub(crate) const EVAL_FILE: &str = "eval.jsonl";
pub(crate) const CONFIG_FILE: &str = "config.json";

/// The architecture of a head trained from scratch (the rest of its [`AloeConfig`] comes from
/// the slots and the instructions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadShape {
    /// Frames F every trajectory is resampled to (16).
    pub frames: usize,
    /// SlotFormer's `input_dim` (16): d_model = (input_dim + 2) · heads.
    pub input_dim: usize,
    /// Attention heads (8), each one token width wide.
    pub heads: usize,
    /// Pre-LN encoder layers (12, SlotFormer's).
    pub layers: usize,
    /// Feed-forward width of each layer (512).
    pub ffn_dim: usize,
    /// Hidden width of the multiple-choice MLP (128).
    pub cls_mlp_dim: usize,
    /// Dropout probability (0.1).
    pub dropout: f64,
    /// L2-normalise the slots over D before the head (true; `--raw-slots` turns it off).
    pub slot_l2norm: bool,
}

impl Default for HeadShape {
    /// SlotFormer's ALOE sizes (docs/cjepa.md §4.1) over 16 frames (LIBERO's demos are 15–40
    /// frames at frameskip 4; SlotFormer samples 25 of CLEVRER's 128), L2-normalised slots.
    fn default() -> Self {
        Self {
            frames: 16,
            input_dim: 16,
            heads: 8,
            layers: 12,
            ffn_dim: 512,
            cls_mlp_dim: 128,
            dropout: 0.1,
            slot_l2norm: true,
        }
    }
}

/// Every knob that changes the numbers of a run (a resume must match it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AloeTrainConfig {
    /// Optimiser steps (2000).
    pub steps: u64,
    /// Trajectories per step (four sequences each).
    pub batch: usize,
    /// Learning rate (1e-3, SlotFormer's ALOE).
    pub lr: f64,
    /// Decoupled weight decay (0: plain Adam, as SlotFormer).
    pub weight_decay: f64,
    /// Learning-rate schedule (`warmup-cosine`, SlotFormer's: from lr/100 up and back down to
    /// lr/100).
    pub schedule: ScheduleKind,
    /// Warm-up steps; `None`: 10 % of the steps (SlotFormer's).
    pub warmup: Option<u64>,
    /// Max global gradient norm; None: no clipping.
    pub clip: Option<f64>,
    /// EMA decay; the head file and the evaluations then use the EMA weights. None: no EMA.
    pub ema: Option<f64>,
    /// Seed of the data order, the choices, dropout and a fresh head's weights.
    pub seed: u64,
    /// Evaluate on the test split, checkpoint and write the head every this many steps (200), and
    /// at the end.
    pub eval_every: u64,
    /// Seed of the test split's choices.
    pub eval_seed: u64,
    /// Also keep the checkpoint of every this many steps (0: none).
    pub keep_every: u64,
    /// The question of every sequence (`which task does the robot perform`).
    pub question: String,
    /// A fresh head's shape; `None` with `--init` (the file's).
    pub head: Option<HeadShape>,
}

impl AloeTrainConfig {
    pub(crate) fn warmup_steps(&self) -> u64 {
        self.warmup.unwrap_or(self.steps / 10)
    }
}

/// Where a task-match head run reads from and writes to; the settings are an `AloeTrainConfig`.
pub struct AloeTrainInputs {
    /// The slots folder (`ljepa extract`'s output) whose training split trains and whose test split
    /// evaluates.
    pub slots: PathBuf,
    /// Run folder: head.safetensors, checkpoint.safetensors, metrics.jsonl, eval.jsonl,
    /// config.json.
    pub out: PathBuf,
    /// An exported head to start from (else a fresh one from `seed`).
    pub init: Option<PathBuf>,
    /// Continue the run in `out` from its checkpoint.
    pub resume: bool,
    /// Show a progress bar over the steps.
    pub progress: bool,
    /// Trajectories per forward in the evaluations (speed only).
    pub eval_batch: usize,
}

/// Refuses bad settings before any file is read or written.
pub fn check_settings(c: &AloeTrainConfig) -> Result<()> {
    ensure!(c.steps >= 1, "--steps must be at least 1");
    ensure!(c.batch >= 1, "--batch must be at least 1");
    ensure!(
        c.lr.is_finite() && c.lr > 0.0,
        "--lr {} must be a positive number",
        c.lr
    );
    ensure!(
        c.weight_decay.is_finite() && c.weight_decay >= 0.0,
        "--weight-decay must be >= 0"
    );
    if let Some(clip) = c.clip {
        ensure!(
            clip.is_finite() && clip > 0.0,
            "--clip {clip} must be a positive number"
        );
    }
    if let Some(e) = c.ema {
        ensure!(e > 0.0 && e < 1.0, "--ema {e} must lie in (0, 1)");
    }
    if c.schedule != ScheduleKind::Constant {
        ensure!(
            c.warmup_steps() < c.steps,
            "--warmup {} must be shorter than --steps {}",
            c.warmup_steps(),
            c.steps
        );
    }
    ensure!(c.eval_every >= 1, "--eval-every must be at least 1");
    ensure!(
        !tokenize(&c.question).is_empty(),
        "--question must have at least one word"
    );
    if let Some(h) = &c.head {
        for (v, name) in [
            (h.frames, "--frames"),
            (h.input_dim, "--input-dim"),
            (h.heads, "--heads"),
            (h.layers, "--layers"),
            (h.ffn_dim, "--ffn-dim"),
            (h.cls_mlp_dim, "--cls-mlp-dim"),
        ] {
            ensure!(v >= 1, "{name} must be at least 1");
        }
        ensure!(
            (0.0..1.0).contains(&h.dropout),
            "--dropout {} must lie in [0, 1)",
            h.dropout
        );
    }
    Ok(())
}

/// One split's trajectories: their slots resampled to the head's frames [n,F,N,D].
pub struct TrajectorySet {
    /// Every trajectory of the split, in manifest order.
    pub trajectories: Vec<Trajectory>,
    /// Their slots resampled to the head's frames, [n,F,N,D].
    pub slots: Tensor,
}

impl TrajectorySet {
    /// Every trajectory of `split` with its slots resampled to `frames` frames; an empty split is
    /// an error.
    pub fn load(m: &Manifest, split: Split, frames: usize, device: &Device) -> Result<Self> {
        let trajectories = trajectories(m, split)?;
        ensure!(
            !trajectories.is_empty(),
            "{}: the {} split has no trajectories",
            m.path.display(),
            if split == Split::Train {
                "training"
            } else {
                "test"
            }
        );
        let mut rows = Vec::with_capacity(trajectories.len());
        for t in &trajectories {
            let d = read_demo(m, m.task(&t.file)?, t.demo, device)?;
            rows.push(resample_slots(&d.slots, frames)?);
        }
        Ok(Self {
            trajectories,
            slots: Tensor::stack(&rows, 0)?,
        })
    }
}

/// The seeded choices of every trajectory of an evaluation set (one ChaCha8 stream over the
/// trajectories in order).
pub(crate) fn fixed_choices(
    trajs: &[Trajectory],
    pool: &[String],
    seed: u64,
) -> Result<Vec<Choices>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    trajs
        .iter()
        .map(|t| draw_choices(&t.instruction, pool, &mut rng))
        .collect()
}

/// SlotFormer's multiple-choice loss: mean over sequences of BCE with logits,
/// `max(x, 0) − x y + log(1 + exp(−|x|))` (torch's stable form).
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let l = ((logits.relu()? - (logits * targets)?)?
        + logits.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
    Ok(l.mean_all()?)
}

/// 1 for each trajectory's answer, 0 for its distractors: [B·4].
fn targets(choices: &[Choices], device: &Device) -> Result<Tensor> {
    let mut t = vec![0f32; choices.len() * CHOICES];
    for (i, c) in choices.iter().enumerate() {
        t[i * CHOICES + c.answer] = 1.0;
    }
    Ok(Tensor::from_vec(t, choices.len() * CHOICES, device)?)
}

/// Dropout keep masks drawn from the trainer's checkpointed stream.
struct RunDropout<'a>(&'a mut TrainRng);

impl DropoutSource for RunDropout<'_> {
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

/// The evaluation of a head on a fixed set: accuracy (ties wrong) and the mean BCE.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadEval {
    /// Share of trajectories whose answer got the highest logit (ties count as wrong).
    pub accuracy: f64,
    /// Mean BCE-with-logits over the sequences (four per trajectory).
    pub loss: f64,
    /// Trajectories evaluated.
    pub n: usize,
}

/// Scores `model` on `set` with the fixed `choices`, `chunk` trajectories per forward: accuracy and
/// mean loss.
pub fn evaluate(
    model: &Aloe,
    vocab: &Vocab,
    spec: &TaskMatchSpec,
    set: &TrajectorySet,
    choices: &[Choices],
    chunk: usize,
) -> Result<HeadEval> {
    let n = set.trajectories.len();
    let cfg = &model.cfg;
    let (mut right, mut loss) = (0usize, 0f64);
    for start in (0..n).step_by(chunk.max(1)) {
        let len = chunk.max(1).min(n - start);
        let ch = &choices[start..start + len];
        let (q, c) = text_ids(
            vocab,
            &spec.question,
            cfg.question_len,
            cfg.choice_len,
            ch,
            set.slots.device(),
        )?;
        let s = repeat_per_choice(&set.slots.narrow(0, start, len)?)?;
        let logits = model.mc_logits_inference(&s, &q, &c)?;
        loss += bce_with_logits(&logits, &targets(ch, set.slots.device())?)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            * len as f64;
        let l = logits.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        right += l
            .chunks(CHOICES)
            .zip(ch)
            .filter(|(l, c)| is_correct(l, c.answer))
            .count();
    }
    Ok(HeadEval {
        accuracy: right as f64 / n as f64,
        loss: loss / n as f64,
        n,
    })
}

/// The head's configuration: the init file's (checked against the slots and instructions), or
/// a fresh one over the slots, the question and the instructions present.
fn head_config(
    init: Option<&LjepaFile>,
    c: &AloeTrainConfig,
    m: &Manifest,
    pool: &[String],
) -> Result<AloeConfig> {
    let question_len = tokenize(&c.question).len();
    let choice_len = pool.iter().map(|p| tokenize(p).len()).max().unwrap_or(1);
    let cfg = match (init, &c.head) {
        (Some(f), _) => {
            let cfg: AloeConfig = f.parse_config()?;
            let p = f.path.display();
            check_fits(f, m)?;
            let vocab =
                Vocab::from_words(cfg.vocab.clone()).with_context(|| format!("{p}: vocabulary"))?;
            vocab
                .encode(&c.question, cfg.question_len)
                .with_context(|| format!("{p}: the question does not fit the head"))?;
            for i in pool {
                vocab
                    .encode(i, cfg.choice_len)
                    .with_context(|| format!("{p}: an instruction does not fit the head"))?;
            }
            cfg
        }
        (None, Some(h)) => AloeConfig {
            slot_dim: m.slot_dim,
            num_slots: m.num_slots,
            frames: h.frames,
            input_dim: h.input_dim,
            heads: h.heads,
            layers: h.layers,
            ffn_dim: h.ffn_dim,
            cls_mlp_dim: h.cls_mlp_dim,
            question_len,
            choice_len,
            answer_vocab: 0,
            dropout: h.dropout,
            ln_eps: 1e-5,
            slot_l2norm: h.slot_l2norm,
            vocab: Vocab::build(pool.iter().map(String::as_str).chain([c.question.as_str()]))
                .words()
                .to_vec(),
        },
        (None, None) => {
            crate::error::bail!("a fresh head needs its shape (the run's `head` settings)")
        }
    };
    cfg.validate()?;
    Ok(cfg)
}

/// An exported head reads the slots of `m` (N slots of D values).
fn check_fits(f: &LjepaFile, m: &Manifest) -> Result<()> {
    check_head_fits(&f.parse_config()?, &f.path, m)
}

/// Runs (or resumes) a head's training; returns the evaluations by step.
pub fn run(
    inp: &AloeTrainInputs,
    c: &AloeTrainConfig,
    device: &Device,
) -> Result<Vec<(u64, HeadEval)>> {
    check_settings(c)?;
    ensure!(inp.eval_batch >= 1, "--eval-batch must be at least 1");
    let m = Manifest::open(&inp.slots)?;
    let init = inp
        .init
        .as_ref()
        .map(|p| LjepaFile::open_kind(p, kind::ALOE_HEAD, device))
        .transpose()?;
    ensure!(
        init.is_none() || c.head.is_none(),
        "--init takes the head's shape from the file; leave out the shape options"
    );
    if let Some(f) = &init {
        // the file as a head (the loader's own checks), over these slots
        Aloe::from_file(f, device)?;
        check_fits(f, &m)?;
    }
    let pool = instruction_pool(&m)?;
    let cfg = head_config(init.as_ref(), c, &m, &pool)?;
    let vocab = Vocab::from_words(cfg.vocab.clone())?;
    let spec = TaskMatchSpec {
        question: c.question.clone(),
        choices: CHOICES,
        instructions: pool.clone(),
    };
    let train = TrajectorySet::load(&m, Split::Train, cfg.frames, device)?;
    let test = TrajectorySet::load(&m, Split::Test, cfg.frames, device)?;
    ensure!(
        c.batch <= train.trajectories.len(),
        "--batch {} exceeds the {} training trajectories of {}",
        c.batch,
        train.trajectories.len(),
        m.path.display()
    );
    let test_choices = fixed_choices(&test.trajectories, &pool, c.eval_seed)?;
    tracing::info!(
        train = train.trajectories.len(),
        test = test.trajectories.len(),
        instructions = pool.len(),
        vocab = vocab.len(),
        "task-match head: {} frames × {} slots, {} layers of width {}",
        cfg.frames,
        cfg.num_slots,
        cfg.layers,
        cfg.d_model()
    );

    let tensors: HashMap<String, Tensor> = match &init {
        Some(f) => f
            .tensors
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        None => Aloe::init_tensors(&cfg, c.seed, device)?,
    };
    let mut vars = BTreeMap::new();
    for (name, shape) in Aloe::tensor_shapes(&cfg) {
        let t = tensors
            .get(&name)
            .with_context(|| format!("the head's tensor {name} is missing"))?;
        ensure!(
            t.dims() == shape.as_slice(),
            "the head's tensor {name} has shape {:?}, expected {shape:?}",
            t.dims()
        );
        vars.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
    }
    let live_tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let model = Aloe::new(
        &VarBuilder::from_tensors(live_tensors, DType::F32, device),
        &cfg,
    )?;
    let trainable = Aloe::trainable_names(&cfg);
    let groups =
        vec![ParamGroup::new("head", c.lr, trainable.clone()).with_weight_decay(c.weight_decay)];

    let mut inputs = BTreeMap::from([("slots_manifest".to_string(), m.sha256.clone())]);
    if let Some(e) = m.raw.get("encoder_sha256").and_then(|v| v.as_str()) {
        inputs.insert("encoder".to_string(), e.to_string());
    }
    if let Some(p) = &inp.init {
        inputs.insert("init".to_string(), sha256_file(p)?);
    }
    let tcfg = TrainerConfig {
        run_dir: inp.out.clone(),
        total_steps: c.steps,
        seed: c.seed,
        schedule: Schedule::new(c.schedule, c.steps, c.warmup_steps())?,
        clip: c.clip,
        ema: c.ema.map(|d| (d, trainable.clone())),
        ckpt_every: c.eval_every,
        keep_every: c.keep_every,
        kind: kind::ALOE_HEAD.to_string(),
        model_config: serde_json::to_value(&cfg)?,
        source: Some(
            json!({"aloe_train": {"init": inp.init.as_ref().map(|p| p.display().to_string())}}),
        ),
        train_config: serde_json::to_value(c)?,
        data_stats: json!({
            "num_slots": m.num_slots, "slot_dim": m.slot_dim,
            "train_trajectories": train.trajectories.len(), "test_trajectories": test.trajectories.len(),
            "instructions": pool,
        }),
        inputs: inputs.clone(),
        resume: inp.resume,
    };
    let mut trainer = Trainer::new(tcfg, vars, groups)?;
    crate::io::remove_dead_temps(&inp.out);
    write_json_atomic(
        &inp.out.join(CONFIG_FILE),
        &json!({"aloe_train": c, "model": cfg, "task_match": spec}),
    )?;

    let start = trainer.step();
    let eval_path = inp.out.join(EVAL_FILE);
    let mut eval_log = if start > 0 {
        MetricsWriter::resume(&eval_path, start)?
    } else {
        MetricsWriter::create(&eval_path)?
    };
    let is_eval_step = |s: u64| s.is_multiple_of(c.eval_every) || s == c.steps;
    let head_source = json!({
        "aloe_train": {"slots_manifest_sha256": m.sha256, "init": inp.init.as_ref().map(|p| p.display().to_string()),
                       "inputs": inputs, "train_config": c},
    });
    let ck_path = trainer.checkpoint_path();
    let names: Vec<String> = Aloe::tensor_shapes(&cfg)
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    // evaluates the weights of the checkpoint just written at `step` (its EMA when the run
    // keeps one) and writes them as the head file
    // The head file is written before the evaluation's log line: a kill between the two leaves
    // the line missing, so the resume evaluates again and rewrites the same head, never a log
    // that says step S beside a head of an earlier step.
    let evaluate_at = |step: u64, log: &mut MetricsWriter| -> Result<()> {
        let (weights, from_ema) = checkpoint_weights(&ck_path, &names, c.ema.is_some(), device)?;
        let ema_model;
        let head: &Aloe = if from_ema {
            let vb =
                VarBuilder::from_tensors(weights.iter().cloned().collect(), DType::F32, device);
            ema_model = Aloe::new(&vb, &cfg)?;
            &ema_model
        } else {
            // the live weights are the checkpoint's
            &model
        };
        let e = evaluate(head, &vocab, &spec, &test, &test_choices, inp.eval_batch)?;
        tracing::info!(
            step,
            accuracy = e.accuracy,
            loss = e.loss,
            "test split: task-match accuracy {:.1} %",
            100.0 * e.accuracy
        );
        write_head(
            &inp.out.join(HEAD_FILE),
            &weights,
            &cfg,
            &spec,
            &json!({"step": step, "ema": from_ema, "source": head_source}),
        )?;
        log.write(&StepRecord {
            step,
            loss: BTreeMap::from([("bce".to_string(), e.loss)]),
            extra: BTreeMap::from([("eval".to_string(), serde_json::to_value(&e)?)]),
            ..Default::default()
        })
    };
    if start == 0 {
        trainer.save(&ck_path)?;
        evaluate_at(0, &mut eval_log)?;
    } else if is_eval_step(start) && last_step(&eval_path)? != Some(start) {
        // the kill came between the checkpoint and its evaluation
        evaluate_at(start, &mut eval_log)?;
    }

    let template = "{bar:40} {pos}/{len} steps {per_sec} eta {eta} {msg}";
    let (bar, _shown) = crate::progress::bar(c.steps, template, inp.progress);
    bar.set_position(start);
    let (seed, batch, n) = (c.seed, c.batch, train.trajectories.len());
    let loss_fn = |ctx: &mut StepCtx| -> Result<StepLoss> {
        let ids = epoch_batch(seed, ctx.step, n, batch)?;
        let mut choices = Vec::with_capacity(batch);
        for &i in &ids {
            choices.push(draw_choices(
                &train.trajectories[i].instruction,
                &pool,
                ctx.rng.inner(),
            )?);
        }
        let idx = Tensor::from_vec(
            ids.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch,
            device,
        )?;
        let slots = repeat_per_choice(&train.slots.index_select(&idx, 0)?)?;
        let (q, ch) = text_ids(
            &vocab,
            &spec.question,
            cfg.question_len,
            cfg.choice_len,
            &choices,
            device,
        )?;
        let mut drop = RunDropout(ctx.rng);
        let dropout: Option<&mut dyn DropoutSource> =
            (cfg.dropout > 0.0).then_some(&mut drop as &mut dyn DropoutSource);
        let logits = model.mc_logits(&slots, &q, &ch, dropout)?;
        let total = bce_with_logits(&logits, &targets(&choices, device)?)?;
        let l = logits.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let right = l
            .chunks(CHOICES)
            .zip(&choices)
            .filter(|(l, c)| is_correct(l, c.answer))
            .count();
        Ok(StepLoss {
            total,
            terms: vec![],
            extra: BTreeMap::from([("accuracy".to_string(), json!(right as f64 / batch as f64))]),
        })
    };
    trainer.run(loss_fn, |step| {
        bar.set_position(step);
        if is_eval_step(step) {
            evaluate_at(step, &mut eval_log)?;
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    read_evals::<HeadEval>(&eval_path)
}

/// The head's tensors from a training checkpoint (the EMA's when `ema`), sorted by name.
fn checkpoint_weights(
    path: &Path,
    names: &[String],
    ema: bool,
    device: &Device,
) -> Result<(Vec<(String, Tensor)>, bool)> {
    let f = LjepaFile::open_kind(path, kind::ALOE_HEAD, device)?;
    let f = if ema {
        crate::train::checkpoint::ema_view(&f)?
    } else {
        f
    };
    let mut out = vec![];
    for n in names {
        let t = f
            .tensors
            .get(n)
            .with_context(|| format!("{}: the head's tensor {n} is missing", path.display()))?;
        out.push((n.clone(), t.clone()));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((out, ema))
}

fn last_step(path: &Path) -> Result<Option<u64>> {
    Ok(read_evals::<HeadEval>(path)?.last().map(|e| e.0))
}
