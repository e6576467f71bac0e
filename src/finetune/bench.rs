//! One fine-tuning step on a fixed random batch, for throughput measurements: `cargo bench
//! --bench finetune` and `examples/finetune_bench.rs` (whose numbers `export/bench_finetune.py`
//! matches with the PyTorch reference). It is the step `ljepa finetune` takes, minus the data
//! loading: losses with dropout on (k masked slots; the contrastive negative for v6e, the
//! inverse-dynamics head for v6f) → backward → gradient norm → AdamW with two groups → EMA.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var};

use super::loss::{build, Batch, Draws, FinetuneModel, InverseDynamics, LossConfig, PredLoss};
use crate::checkpoint::LjepaFile;
use crate::models::cjepa::{expected_tensor_names, CjepaConfig, SeededDropout};
use crate::train::ema::Ema;
use crate::train::optim::{AdamW, ParamGroup};
use crate::train::rng::TrainRng;
use crate::util::seeded_normal;

/// Seconds spent in each part of one step.
#[derive(Debug, Clone, Copy)]
pub struct StepTimes {
    pub losses: f64,
    pub backward: f64,
    pub update: f64,
    pub total: f64,
    pub loss: f64,
    pub grad_norm: f64,
}

pub struct BenchStep {
    pub cfg: CjepaConfig,
    pub batch: usize,
    loss: LossConfig,
    vars: BTreeMap<String, Var>,
    model: FinetuneModel,
    opt: AdamW,
    ema: Ema,
    data: Batch,
    rng: TrainRng,
    drop: SeededDropout,
}

impl BenchStep {
    /// `variant`: v6b (H-MSE), v6e (+ contrastive, λ 0.1, m 0.5) or v6f (+ inverse dynamics).
    pub fn new(predictor: &Path, batch: usize, variant: &str) -> Result<Self> {
        let dev = Device::Cpu;
        if !["v6b", "v6e", "v6f"].contains(&variant) {
            bail!("unknown variant {variant}: v6b, v6e or v6f");
        }
        let file = LjepaFile::open(predictor, &dev)?;
        let cfg: CjepaConfig = file.parse_config()?;
        let loss = LossConfig {
            pred_loss: PredLoss::Hmse,
            contrastive: if variant == "v6e" { 0.1 } else { 0.0 },
            margin: 0.5,
            inverse_dynamics: if variant == "v6f" { 0.05 } else { 0.0 },
            inv_hidden: 256,
        };
        let mut vars = BTreeMap::new();
        for n in expected_tensor_names(&cfg) {
            vars.insert(n.clone(), Var::from_tensor(&file.tensors[&n])?);
        }
        if loss.inverse_dynamics > 0.0 {
            for (n, t) in InverseDynamics::init_tensors(
                0,
                cfg.slot_dim,
                loss.inv_hidden,
                cfg.action_width(),
                &dev,
            )? {
                vars.insert(n, Var::from_tensor(&t)?);
            }
        }
        let tensors: HashMap<String, Tensor> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let model = build(tensors, &cfg, &loss, DType::F32, &dev)?;
        let names: Vec<String> = vars.keys().cloned().collect();
        let (act, rest): (Vec<String>, Vec<String>) = names
            .iter()
            .cloned()
            .partition(|n| n.starts_with("action_encoder."));
        let opt = AdamW::new(
            vec![
                ParamGroup::new("predictor", 2e-4, rest),
                ParamGroup::new("action_encoder", 1e-3, act),
            ],
            &vars,
        )?;
        let ema = Ema::new(0.996, &vars, &names)?;
        let t = cfg.total_frames();
        let data = Batch {
            slots: seeded_normal(1, &[batch, t, cfg.num_slots, cfg.slot_dim], &dev)?,
            actions: Some(seeded_normal(2, &[batch, t, cfg.action_width()], &dev)?),
            proprio: cfg
                .proprio
                .then(|| seeded_normal(3, &[batch, t, cfg.proprio_dim], &dev))
                .transpose()?,
        };
        Ok(Self {
            cfg,
            batch,
            loss,
            vars,
            model,
            opt,
            ema,
            data,
            rng: TrainRng::from_seed(0),
            drop: SeededDropout::new(0),
        })
    }

    pub fn step(&mut self) -> Result<StepTimes> {
        let t0 = Instant::now();
        let masked = self.rng.subset(self.cfg.num_slots, self.cfg.masking.k)?;
        let perm = (self.loss.contrastive > 0.0)
            .then(|| self.rng.derangement(self.batch))
            .transpose()?;
        let l = self.model.losses(
            &self.data,
            Draws {
                masked,
                perm,
                dropout: Some(&mut self.drop),
            },
        )?;
        let losses = t0.elapsed().as_secs_f64();
        let grads = l.total.backward()?;
        let backward = t0.elapsed().as_secs_f64() - losses;
        let grad_norm = self.opt.grad_norm(&grads)?;
        self.opt.step(&grads)?;
        self.ema.update(&self.vars)?;
        let total = t0.elapsed().as_secs_f64();
        Ok(StepTimes {
            losses,
            backward,
            update: total - losses - backward,
            total,
            loss: l.total.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            grad_norm,
        })
    }
}
