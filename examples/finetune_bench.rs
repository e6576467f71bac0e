//! Fine-tuning steps/s at a given size and batch, for the comparison with PyTorch
//! (export/bench_finetune.py runs the same step on the same predictor with torch).
//!
//!     RAYON_NUM_THREADS=2 cargo run --release --example finetune_bench -- \
//!         weights/predictor_demo.safetensors 64 v6e 5
//!
//! One step = batch of random windows → losses (dropout on, k masked slots, the contrastive
//! negative for v6e, the inverse-dynamics head for v6f) → backward → gradient norm → AdamW
//! (two groups) → EMA. The first step is a warm-up and is not timed. Prints steps/s.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use libero_jepa::checkpoint::LjepaFile;
use libero_jepa::finetune::loss::{build, Batch, Draws, InverseDynamics, LossConfig, PredLoss};
use libero_jepa::models::cjepa::{expected_tensor_names, CjepaConfig, SeededDropout};
use libero_jepa::train::ema::Ema;
use libero_jepa::train::optim::{AdamW, ParamGroup};
use libero_jepa::train::rng::TrainRng;
use libero_jepa::util::seeded_normal;

fn main() -> Result<()> {
    libero_jepa::models::ops::keep_freed_memory();
    let a: Vec<String> = std::env::args().collect();
    let path = a
        .get(1)
        .context("usage: finetune_bench PREDICTOR [BATCH] [v6b|v6e|v6f] [STEPS]")?;
    let batch: usize = a.get(2).map(|s| s.parse()).transpose()?.unwrap_or(64);
    let variant = a.get(3).map(String::as_str).unwrap_or("v6e");
    let steps: usize = a.get(4).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let dev = Device::Cpu;
    let file = LjepaFile::open(std::path::Path::new(path), &dev)?;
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
        for (n, t) in InverseDynamics::init_tensors(0, cfg.slot_dim, 256, cfg.action_width(), &dev)?
        {
            vars.insert(n, Var::from_tensor(&t)?);
        }
    }
    let tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let ft = build(tensors, &cfg, &loss, DType::F32, &dev)?;
    let names: Vec<String> = vars.keys().cloned().collect();
    let (act, rest): (Vec<String>, Vec<String>) = names
        .iter()
        .cloned()
        .partition(|n| n.starts_with("action_encoder."));
    let mut opt = AdamW::new(
        vec![
            ParamGroup::new("predictor", 2e-4, rest),
            ParamGroup::new("action_encoder", 1e-3, act),
        ],
        &vars,
    )?;
    let mut ema = Ema::new(0.996, &vars, &names)?;
    let t = cfg.total_frames();
    let b = Batch {
        slots: seeded_normal(1, &[batch, t, cfg.num_slots, cfg.slot_dim], &dev)?,
        actions: Some(seeded_normal(2, &[batch, t, cfg.action_width()], &dev)?),
        proprio: cfg
            .proprio
            .then(|| seeded_normal(3, &[batch, t, cfg.proprio_dim], &dev))
            .transpose()?,
    };
    let mut rng = TrainRng::from_seed(0);
    let mut drop = SeededDropout::new(0);
    let mut times = vec![];
    for i in 0..=steps {
        let t0 = Instant::now();
        let masked = rng.subset(cfg.num_slots, cfg.masking.k)?;
        let perm = (loss.contrastive > 0.0)
            .then(|| rng.derangement(batch))
            .transpose()?;
        let l = ft.losses(
            &b,
            Draws {
                masked,
                perm,
                dropout: Some(&mut drop),
            },
        )?;
        let t_fwd = t0.elapsed().as_secs_f64();
        let grads = l.total.backward()?;
        let t_bwd = t0.elapsed().as_secs_f64() - t_fwd;
        let gn = opt.grad_norm(&grads)?;
        opt.step(&grads)?;
        ema.update(&vars)?;
        let dt = t0.elapsed().as_secs_f64();
        eprintln!(
            "  losses (forwards) {t_fwd:.3} s, backward {t_bwd:.3} s, norm + AdamW + EMA {:.3} s",
            dt - t_fwd - t_bwd
        );
        eprintln!(
            "step {i}: {dt:.3} s, loss {:.4}, grad norm {gn:.3}",
            l.total.to_scalar::<f32>()?
        );
        if i > 0 {
            times.push(dt);
        }
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    println!(
        "rust {variant} batch {batch}: {:.3} steps/s ({mean:.3} s/step over {} steps, threads {})",
        1.0 / mean,
        times.len(),
        candle_core::utils::get_num_threads()
    );
    Ok(())
}
