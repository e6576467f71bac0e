//! `ljepa toy-train` (hidden, for development and tests): the training loop of `finetune` on a
//! toy model, to show that a run killed with SIGKILL and resumed ends with the same weights,
//! bit for bit, as an uninterrupted one.
//!
//! The model stands in for the predictor's structure: an MLP over (state, action) with the
//! action through its own encoder (its own optimiser group at a higher lr, as docs/protocol.md §4 has
//! for the action encoder), dropout from the run's RNG, a regression loss, and a
//! contrastive-style hinge between the predictions under the true actions and under actions
//! deranged across the batch (the paper's L_contrast, docs/protocol.md §4). Data are synthetic and
//! seeded; batches follow per-epoch shuffles derived from the seed.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var, D};
use clap::Args;
use serde_json::json;

use crate::train::optim::ParamGroup;
use crate::train::rng::epoch_batch;
use crate::train::schedule::{Schedule, ScheduleKind};
use crate::train::trainer::{StepCtx, StepLoss, Trainer, TrainerConfig};
use crate::util::seeded_normal;

const STATE: usize = 6;
const ACTION: usize = 3;
const HIDDEN: usize = 32;
const SAMPLES: usize = 96;
const MARGIN: f64 = 3.0;
const LAMBDA_CONTRAST: f64 = 0.1;
pub const KIND: &str = "toy_mlp";

#[derive(Args, Debug, Clone)]
pub struct ToyTrainArgs {
    /// Run folder (checkpoint.safetensors, metrics.jsonl)
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 40)]
    pub steps: u64,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Base learning rate (the MLP group)
    #[arg(long, default_value_t = 5e-3)]
    pub lr: f64,
    /// Learning rate of the action-encoder group
    #[arg(long, default_value_t = 1e-2)]
    pub action_lr: f64,
    /// EMA decay of the weights
    #[arg(long, default_value_t = 0.996)]
    pub ema: f64,
    #[arg(long, value_enum, default_value_t = ScheduleKind::Cosine)]
    pub schedule: ScheduleKind,
    #[arg(long, default_value_t = 0)]
    pub warmup: u64,
    /// Clip the global gradient norm to this value
    #[arg(long)]
    pub clip: Option<f64>,
    #[arg(long, default_value_t = 0.1)]
    pub dropout: f64,
    /// Write a checkpoint every this many steps (and at the end)
    #[arg(long, default_value_t = 10)]
    pub ckpt_every: u64,
    /// Continue the run in --out from its checkpoint
    #[arg(long)]
    pub resume: bool,
    /// Test hook: after this step, create OUT/.waiting and block until killed
    #[arg(long, hide = true)]
    pub wait_at_step: Option<u64>,
}

struct Data {
    states: Tensor,
    actions: Tensor,
    targets: Tensor,
    stats: serde_json::Value,
}

/// Fixed synthetic data: target = tanh(M s) + K a, standardised. Independent of the run seed
/// (the data are an input of the run, not part of its randomness).
fn make_data(dev: &Device) -> Result<Data> {
    let s = seeded_normal(1001, &[SAMPLES, STATE], dev)?;
    let a = seeded_normal(1002, &[SAMPLES, ACTION], dev)?;
    let m = (seeded_normal(1003, &[STATE, STATE], dev)? * 0.7)?;
    let k = seeded_normal(1004, &[STATE, ACTION], dev)?;
    let y = (s.matmul(&m.t()?)?.tanh()? + a.matmul(&k.t()?)?)?;
    let mean = y.mean_keepdim(0)?;
    let std = y.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?.sqrt()?;
    let targets = y.broadcast_sub(&mean)?.broadcast_div(&std)?;
    let stats = json!({
        "target_mean": mean.flatten_all()?.to_vec1::<f32>()?,
        "target_std": std.flatten_all()?.to_vec1::<f32>()?,
        "samples": SAMPLES,
    });
    Ok(Data {
        states: s,
        actions: a,
        targets,
        stats,
    })
}

fn init_vars(seed: u64, dev: &Device) -> Result<BTreeMap<String, Var>> {
    let shapes: [(&str, &[usize], f64); 5] = [
        ("fc1.weight", &[HIDDEN, STATE], (1.0 / STATE as f64).sqrt()),
        ("fc1.bias", &[HIDDEN], 0.0),
        (
            "action_encoder.weight",
            &[HIDDEN, ACTION],
            (1.0 / ACTION as f64).sqrt(),
        ),
        ("fc2.weight", &[STATE, HIDDEN], (1.0 / HIDDEN as f64).sqrt()),
        ("fc2.bias", &[STATE], 0.0),
    ];
    let mut vars = BTreeMap::new();
    for (i, (name, shape, scale)) in shapes.into_iter().enumerate() {
        let t = (seeded_normal(seed.wrapping_mul(31).wrapping_add(i as u64), shape, dev)? * scale)?;
        vars.insert(name.to_string(), Var::from_tensor(&t)?);
    }
    Ok(vars)
}

fn forward(
    v: &BTreeMap<String, Var>,
    s: &Tensor,
    a: &Tensor,
    dropout: f64,
    rng: &mut crate::train::rng::TrainRng,
) -> Result<Tensor> {
    let h = (s
        .matmul(&v["fc1.weight"].t()?)?
        .broadcast_add(&v["fc1.bias"])?
        + a.matmul(&v["action_encoder.weight"].t()?)?)?
    .gelu_erf()?;
    let h = rng.dropout(&h, dropout, true)?;
    Ok(h.matmul(&v["fc2.weight"].t()?)?
        .broadcast_add(&v["fc2.bias"])?)
}

pub fn run(args: &ToyTrainArgs) -> Result<()> {
    if args.batch < 2 {
        bail!("--batch must be >= 2 (the contrastive negative deranges the batch)");
    }
    let dev = Device::Cpu;
    let data = make_data(&dev)?;
    let vars = init_vars(args.seed, &dev)?;
    let names: Vec<String> = vars.keys().cloned().collect();
    let groups = vec![
        ParamGroup::new(
            "predictor",
            args.lr,
            vec![
                "fc1.weight".into(),
                "fc1.bias".into(),
                "fc2.weight".into(),
                "fc2.bias".into(),
            ],
        ),
        ParamGroup::new(
            "action",
            args.action_lr,
            vec!["action_encoder.weight".into()],
        ),
    ];
    let cfg = TrainerConfig {
        run_dir: args.out.clone(),
        total_steps: args.steps,
        seed: args.seed,
        schedule: Schedule::new(args.schedule, args.steps, args.warmup)?,
        clip: args.clip,
        ema: Some((args.ema, names)),
        ckpt_every: args.ckpt_every,
        kind: KIND.to_string(),
        model_config: json!({"state": STATE, "action": ACTION, "hidden": HIDDEN}),
        source: None,
        train_config: json!({
            "steps": args.steps, "batch": args.batch, "seed": args.seed, "lr": args.lr,
            "action_lr": args.action_lr, "ema": args.ema, "schedule": args.schedule,
            "warmup": args.warmup, "clip": args.clip, "dropout": args.dropout,
            "ckpt_every": args.ckpt_every, "margin": MARGIN, "lambda_contrast": LAMBDA_CONTRAST,
        }),
        data_stats: data.stats.clone(),
        inputs: BTreeMap::new(),
        resume: args.resume,
    };
    let mut trainer = Trainer::new(cfg, vars, groups)?;
    let (batch, seed, p) = (args.batch, args.seed, args.dropout);
    let loss_fn = |ctx: &mut StepCtx| -> Result<StepLoss> {
        let idx = epoch_batch(seed, ctx.step, SAMPLES, batch)?;
        let idx = Tensor::from_vec(
            idx.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch,
            &dev,
        )?;
        let s = data.states.index_select(&idx, 0)?;
        let a = data.actions.index_select(&idx, 0)?;
        let y = data.targets.index_select(&idx, 0)?;
        let pred = forward(ctx.vars, &s, &a, p, ctx.rng)?;
        let l_pred = (&pred - &y)?.sqr()?.mean_all()?;
        let perm = ctx.rng.derangement(batch)?;
        let perm = Tensor::from_vec(
            perm.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch,
            &dev,
        )?;
        let pred_neg = forward(ctx.vars, &s, &a.index_select(&perm, 0)?, p, ctx.rng)?;
        // ε inside the sqrt keeps the gradient finite if two predictions coincide.
        let dist = ((&pred - &pred_neg)?.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?;
        let l_con = dist.affine(-1.0, MARGIN)?.relu()?.mean_all()?;
        let total = (&l_pred + l_con.affine(LAMBDA_CONTRAST, 0.0)?)?;
        let scalar =
            |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        Ok(StepLoss {
            terms: vec![
                ("pred".into(), scalar(&l_pred)?),
                ("contrast".into(), scalar(&l_con)?),
            ],
            total,
            extra: BTreeMap::new(),
        })
    };
    let out = args.out.clone();
    let wait = args.wait_at_step;
    trainer.run(loss_fn, |step| {
        if wait == Some(step) {
            crate::util::write_bytes_atomic(&out.join(".waiting"), step.to_string().as_bytes())?;
            tracing::info!("step {step}: waiting to be killed (--wait-at-step)");
            // Bounded, so that an orphan whose test died does not live forever.
            std::thread::sleep(std::time::Duration::from_secs(600));
            bail!("--wait-at-step {step}: nobody killed this process");
        }
        Ok(())
    })?;
    println!(
        "{}: step {} of {}",
        trainer.checkpoint_path().display(),
        trainer.step(),
        args.steps
    );
    Ok(())
}
