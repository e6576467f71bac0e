//! Set-up shared by the benchmarks (`benches/*.rs`) and the benchmark examples
//! (`examples/bench_workloads.rs`, `examples/finetune_bench.rs`, through `#[path]`): the demo
//! weights, and one fine-tuning step on a fixed random batch.
//!
//! The step is the one `ljepa finetune` takes, minus the data loading and the schedule: the
//! preset's settings from [`FinetuneConfig::resolve`], the run's model configuration, initial
//! weights, optimiser groups and step draws (`finetune::run`), the library's AdamW and EMA
//! (`train::`). Losses with dropout on (k masked slots; the contrastive negative for v6e, the
//! inverse-dynamics head for v6f) → backward → gradient norm → AdamW with two groups → EMA.

#![allow(dead_code)] // each benchmark uses a part

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var};

use libero_jepa::finetune::config::{FinetuneConfig, Overrides, Preset};
use libero_jepa::finetune::loss::{build, Batch, FinetuneModel};
use libero_jepa::finetune::run::{initial_vars, param_groups, step_losses, training_model_config};
use libero_jepa::formats::kind;
use libero_jepa::io::LjepaFile;
use libero_jepa::models::cjepa::CjepaConfig;
use libero_jepa::train::ema::Ema;
use libero_jepa::train::optim::AdamW;
use libero_jepa::train::rng::TrainRng;
use libero_jepa::util::{seeded_normal, Choice};

/// `weights/<file>` of this checkout (the demo weights the benchmarks run on), after
/// `prepare_process` (as the `ljepa` binary does); panics with the recipe that makes it when
/// the file is missing.
pub fn demo_weights(file: &str) -> PathBuf {
    ljepa_kernels::prepare_process();
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(file);
    assert!(
        path.exists(),
        "{} is missing: run `just demo-weights`",
        path.display()
    );
    path
}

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
    c: FinetuneConfig,
    vars: BTreeMap<String, Var>,
    model: FinetuneModel,
    opt: AdamW,
    ema: Option<Ema>,
    data: Batch,
    rng: TrainRng,
}

impl BenchStep {
    /// `variant`: the preset v6b (H-MSE), v6e (+ contrastive) or v6f (+ inverse dynamics).
    pub fn new(predictor: &Path, batch: usize, variant: &str) -> Result<Self> {
        let file = LjepaFile::open_kind(predictor, kind::CJEPA_PREDICTOR, &Device::Cpu)?;
        Self::from_file(&file, batch, variant, &Device::Cpu)
    }

    /// The step on `dev` from a predictor already loaded (the device check's seeded one).
    pub fn from_file(file: &LjepaFile, batch: usize, variant: &str, dev: &Device) -> Result<Self> {
        let dev = dev.clone();
        let preset = match Preset::from_name(variant) {
            Some(p @ (Preset::V6b | Preset::V6e | Preset::V6f)) => p,
            _ => bail!("unknown variant {variant}: v6b, v6e or v6f"),
        };
        let base: CjepaConfig = file.parse_config()?;
        let c = FinetuneConfig::resolve(
            &Overrides {
                preset: Some(preset),
                batch: Some(batch),
                ..Default::default()
            },
            (base.masking.k, base.masking.mode),
            base.fac,
        );
        let cfg = training_model_config(&base, &c, &file.path.display().to_string())?;
        let vars = initial_vars(file, &cfg, &c, &dev)?;
        let tensors: HashMap<String, Tensor> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let model = build(tensors, &cfg, &c.loss, DType::F32, &dev)?;
        let names: Vec<String> = vars.keys().cloned().collect();
        let opt = AdamW::new(param_groups(&names, &c), &vars)?;
        let ema = c.ema.map(|d| Ema::new(d, &vars, &names)).transpose()?;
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
            rng: TrainRng::from_seed(c.seed),
            cfg,
            batch,
            c,
            vars,
            model,
            opt,
            ema,
            data,
        })
    }

    /// The step with its predictor's matmuls at `precision` (`finetune --dtype`).
    pub fn with_precision(mut self, precision: libero_jepa::models::ops::Precision) -> Self {
        self.model.model.set_precision(precision);
        self
    }

    pub fn step(&mut self) -> Result<StepTimes> {
        let t0 = Instant::now();
        let (l, _) = step_losses(&self.model, &self.data, &self.cfg, &self.c, &mut self.rng)?;
        let losses = t0.elapsed().as_secs_f64();
        let mut grads = l.total.backward()?;
        let backward = t0.elapsed().as_secs_f64() - losses;
        let grad_norm = match self.c.clip {
            Some(clip) => self.opt.clip_grad_norm(&mut grads, clip)?,
            None => self.opt.grad_norm(&grads)?,
        };
        self.opt.step(&grads)?;
        if let Some(e) = &mut self.ema {
            e.update(&self.vars)?;
        }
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
