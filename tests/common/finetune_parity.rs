//! One fine-tuning loss configuration of the committed PyTorch fixtures (tests/reference/finetune_ref.py,
//! float64 autograd) computed on a device in a dtype and a precision: the loss terms and every
//! parameter's gradient against torch's, as relative errors. Shared by `tests/finetune_grads.rs`
//! (which holds them to bounds), `examples/device_check.rs` (which reports them for a GPU) and
//! `tools/ljepa-isa-check` (which runs them in an emulated AVX-512 CPU): included by `#[path]`,
//! so it takes `anyhow` errors instead of asserting.

#![allow(dead_code)] // each includer uses a part

use std::collections::HashMap;
use std::path::Path;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use libero_jepa::finetune::loss::{build, Batch, Draws, LossConfig, PredLoss};
use libero_jepa::io::LjepaFile;
use libero_jepa::models::cjepa::{CjepaConfig, DropoutSource, FixedDropout};
use libero_jepa::models::ops::Precision;

/// The loss configurations of the fixtures (`configs.json`'s keys).
pub const CONFIGS: [&str; 6] = [
    "hmse",
    "mse",
    "contrastive",
    "inverse_dynamics",
    "fac",
    "no_mask",
];

/// What one configuration gave against torch.
pub struct GradParity {
    /// (term, value here, torch's value, relative error); "total" last
    pub losses: Vec<(String, f64, f64, f64)>,
    /// (parameter, relative L2 error of its gradient, cosine to torch's gradient)
    pub grads: Vec<(String, f64, f64)>,
}

impl GradParity {
    /// The largest relative error of a loss term.
    pub fn worst_loss(&self) -> f64 {
        self.losses.iter().map(|l| l.3).fold(0.0, f64::max)
    }

    /// The parameter whose gradient is farthest from torch's, with its relative error.
    pub fn worst_grad(&self) -> (&str, f64) {
        self.grads
            .iter()
            .fold(("", 0.0), |w, g| if g.1 > w.1 { (&g.0, g.1) } else { w })
    }

    /// The smallest gradient cosine to torch's.
    pub fn min_cosine(&self) -> f64 {
        self.grads.iter().map(|g| g.2).fold(1.0, f64::min)
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?
        .to_device(&Device::Cpu)?
        .to_scalar::<f64>()?)
}

fn load(path: &Path, dev: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, dev).with_context(|| format!("{}", path.display()))
}

/// Configuration `name` of the fixtures in `dir` on `dev`: weights and inputs in `dtype`, the
/// predictor's products at `precision` (bf16: mixed-precision fine-tuning); dropout off (the
/// fixture's `grads.safetensors`) or on (`dropout.safetensors`, its keep masks fed in).
pub fn finetune_grad_parity(
    dir: &Path,
    name: &str,
    dev: &Device,
    dtype: DType,
    precision: Precision,
    with_dropout: bool,
) -> Result<GradParity> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("configs.json"))?)?;
    let c = &meta["configs"][name];
    let lc = &c["loss"];
    let number = |v: &serde_json::Value, what: &str| {
        v.as_f64()
            .with_context(|| format!("{}: {name}: no {what}", dir.display()))
    };
    let loss = LossConfig {
        pred_loss: if lc["pred_loss"] == "mse" {
            PredLoss::Mse
        } else {
            PredLoss::Hmse
        },
        contrastive: number(&lc["contrastive"], "contrastive")?,
        margin: number(&lc["margin"], "margin")?,
        inverse_dynamics: number(&lc["inverse_dynamics"], "inverse_dynamics")?,
        inv_hidden: number(&meta["inv_hidden"], "inv_hidden")? as usize,
    };
    let file = LjepaFile::open(&dir.join("predictor.safetensors"), dev)?;
    let mut cfg: CjepaConfig = file.parse_config()?;
    cfg.fac = c["fac"].as_bool().unwrap_or(false);
    let mut src: HashMap<String, Tensor> = (*file.tensors).clone();
    if loss.inverse_dynamics > 0.0 {
        src.extend(load(&dir.join("inv.safetensors"), dev)?);
    }
    let vars = src
        .iter()
        .map(|(k, t)| Ok((k.clone(), Var::from_tensor(&t.to_dtype(dtype)?)?)))
        .collect::<Result<HashMap<String, Var>>>()?;
    let tensors = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let mut ft = build(tensors, &cfg, &loss, dtype, dev)?;
    ft.model.set_precision(precision);
    let inp = load(&dir.join(name).join("inputs.safetensors"), dev)?;
    let file = if with_dropout {
        "dropout.safetensors"
    } else {
        "grads.safetensors"
    };
    let want = load(&dir.join(name).join(file), &Device::Cpu)?;
    let mut drop = FixedDropout::default();
    if with_dropout {
        for i in 0.. {
            match want.get(&format!("dropmask.{i}")) {
                Some(m) => drop.masks.push_back(m.to_device(dev)?),
                None => break,
            }
        }
        ensure!(
            !drop.masks.is_empty(),
            "{name}: no dropout masks in the fixture"
        );
    }
    let ints = |k: &str| -> Result<Vec<usize>> {
        Ok(inp[k]
            .to_device(&Device::Cpu)?
            .to_vec1::<f32>()?
            .iter()
            .map(|&x| x as usize)
            .collect())
    };
    let cast = |k: &str| inp[k].to_dtype(dtype);
    let batch = Batch {
        slots: cast("slots")?,
        actions: Some(cast("actions")?),
        proprio: Some(cast("proprio")?),
    };
    let perm = if loss.contrastive > 0.0 {
        Some(ints("perm")?)
    } else {
        None
    };
    let l = ft.losses(
        &batch,
        Draws {
            masked: ints("masked")?,
            perm,
            dropout: with_dropout.then_some(&mut drop as &mut dyn DropoutSource),
        },
    )?;
    ensure!(drop.masks.is_empty(), "{name}: unused dropout masks");
    let mut terms = l.terms.clone();
    terms.push(("total".into(), l.total.clone()));
    let n_torch_terms = want.keys().filter(|k| k.starts_with("loss.")).count();
    ensure!(
        terms.len() == n_torch_terms,
        "{name}: {} loss terms, torch has {n_torch_terms}",
        terms.len()
    );
    let mut losses = vec![];
    for (k, t) in &terms {
        let w = scalar(
            want.get(&format!("loss.{k}"))
                .with_context(|| format!("{name}: torch has no loss term {k}"))?,
        )?;
        let v = scalar(t)?;
        losses.push((k.clone(), v, w, (v - w).abs() / w.abs().max(1e-30)));
    }
    let grad_store = l.total.backward()?;
    let mut grads = vec![];
    for (k, v) in &vars {
        let Some(w) = want.get(&format!("grad.{k}")) else {
            ensure!(
                k.starts_with("inverse_dynamics"),
                "{name}: torch has no gradient for {k}"
            );
            continue;
        };
        let g = grad_store
            .get(v.as_tensor())
            .with_context(|| format!("{name}: no gradient for {k}"))?
            .to_dtype(DType::F64)?
            .to_device(&Device::Cpu)?
            .reshape(w.shape())?;
        let w = w.to_dtype(DType::F64)?;
        let num = scalar(&(&g - &w)?.sqr()?.sum_all()?)?.sqrt();
        let den = scalar(&w.sqr()?.sum_all()?)?.sqrt();
        let dot = scalar(&(&g * &w)?.sum_all()?)?;
        let gn = scalar(&g.sqr()?.sum_all()?)?.sqrt();
        grads.push((
            k.clone(),
            num / den.max(1e-30),
            dot / (gn * den).max(1e-300),
        ));
    }
    let n_want = want.keys().filter(|k| k.starts_with("grad.")).count();
    ensure!(
        grads.len() == n_want,
        "{name}: {} gradients, torch has {n_want}",
        grads.len()
    );
    grads.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(GradParity { losses, grads })
}
