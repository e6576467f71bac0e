//! Gradient parity of the fine-tuning losses with PyTorch (export/finetune_ref.py, float64
//! autograd), one batch per loss configuration: H-MSE, MSE, contrastive, inverse dynamics, FAC,
//! no masking (OC-JEPA), each with dropout off (eval numerics) and on (the fixture's keep masks,
//! fed in through `FixedDropout`). Relative L2 error per parameter's gradient ≤ 1e-4 in F64
//! (measured ~1e-15 on the tiny fixtures, ~1e-13 at full size), plus a looser F32 check. Full-size fixtures:
//! `python export/make_finetune_fixtures.py --size full --out fixtures/full/finetune
//! --predictor weights/predictor_demo_untrained.safetensors`.

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use common::*;
use libero_jepa::checkpoint::LjepaFile;
use libero_jepa::finetune::loss::{build, Batch, Draws, LossConfig, PredLoss};
use libero_jepa::models::cjepa::{CjepaConfig, DropoutSource, FixedDropout};

const CONFIGS: [&str; 6] = [
    "hmse",
    "mse",
    "contrastive",
    "inverse_dynamics",
    "fac",
    "no_mask",
];

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Dropout off (`grads.safetensors`) or on (`dropout.safetensors`, masks included).
fn check(dir: &Path, name: &str, dtype: DType, tol: f64, with_dropout: bool) -> f64 {
    let dev = Device::Cpu;
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("configs.json")).unwrap()).unwrap();
    let c = &meta["configs"][name];
    let lc = &c["loss"];
    let loss = LossConfig {
        pred_loss: if lc["pred_loss"] == "mse" {
            PredLoss::Mse
        } else {
            PredLoss::Hmse
        },
        contrastive: lc["contrastive"].as_f64().unwrap(),
        margin: lc["margin"].as_f64().unwrap(),
        inverse_dynamics: lc["inverse_dynamics"].as_f64().unwrap(),
        inv_hidden: meta["inv_hidden"].as_u64().unwrap() as usize,
    };
    let file = LjepaFile::open(&dir.join("predictor.safetensors"), &dev).unwrap();
    let mut cfg: CjepaConfig = file.parse_config().unwrap();
    cfg.fac = c["fac"].as_bool().unwrap();
    let mut src: HashMap<String, Tensor> = (*file.tensors).clone();
    if loss.inverse_dynamics > 0.0 {
        src.extend(load(&dir.join("inv.safetensors")));
    }
    let vars: HashMap<String, Var> = src
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap(),
            )
        })
        .collect();
    let ft = build(
        vars.iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect(),
        &cfg,
        &loss,
        dtype,
        &dev,
    )
    .unwrap();
    let inp = load(&dir.join(name).join("inputs.safetensors"));
    let want = load(&dir.join(name).join(if with_dropout {
        "dropout.safetensors"
    } else {
        "grads.safetensors"
    }));
    let mut drop = FixedDropout::default();
    if with_dropout {
        for i in 0.. {
            match want.get(&format!("dropmask.{i}")) {
                Some(m) => drop.masks.push_back(m.clone()),
                None => break,
            }
        }
        assert!(
            !drop.masks.is_empty(),
            "{name}: no dropout masks in the fixture"
        );
    }
    let ints = |k: &str| -> Vec<usize> {
        inp[k]
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|&x| x as usize)
            .collect()
    };
    let cast = |k: &str| inp[k].to_dtype(dtype).unwrap();
    let batch = Batch {
        slots: cast("slots"),
        actions: Some(cast("actions")),
        proprio: Some(cast("proprio")),
    };
    let l = ft
        .losses(
            &batch,
            Draws {
                masked: ints("masked"),
                perm: (loss.contrastive > 0.0).then(|| ints("perm")),
                dropout: with_dropout.then_some(&mut drop as &mut dyn DropoutSource),
            },
        )
        .unwrap();
    assert!(drop.masks.is_empty(), "{name}: unused dropout masks");
    // the loss values themselves
    let mut terms = l.terms.clone();
    terms.push(("total".into(), l.total.clone()));
    for (k, t) in &terms {
        let w = scalar(&want[&format!("loss.{k}")]);
        let rel = (scalar(t) - w).abs() / w.abs().max(1e-30);
        assert!(
            rel <= tol,
            "{name} {dtype:?}: loss term {k} = {} vs torch {w} (rel {rel:e})",
            scalar(t)
        );
    }
    let n_torch_terms = want.keys().filter(|k| k.starts_with("loss.")).count();
    assert_eq!(
        terms.len(),
        n_torch_terms,
        "{name}: loss terms differ from torch's"
    );
    let grads = l.total.backward().unwrap();
    let mut worst = (String::new(), 0.0f64);
    let mut n_grads = 0;
    for (k, v) in &vars {
        let Some(w) = want.get(&format!("grad.{k}")) else {
            assert!(
                !k.starts_with("inverse_dynamics"),
                "{name}: torch has no gradient for {k}"
            );
            continue;
        };
        n_grads += 1;
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient for {k}"))
            .to_dtype(DType::F64)
            .unwrap()
            .reshape(w.shape())
            .unwrap();
        let num = scalar(&(&g - w).unwrap().sqr().unwrap().sum_all().unwrap()).sqrt();
        let den = scalar(&w.sqr().unwrap().sum_all().unwrap()).sqrt();
        let rel = num / den.max(1e-30);
        if std::env::var("LJEPA_GRAD_DEBUG").is_ok() {
            eprintln!("  {k:50} {rel:.3e}");
        }
        if rel > worst.1 {
            worst = (k.clone(), rel);
        }
        assert!(
            rel <= tol,
            "{name} {dtype:?}: gradient of {k} has relative error {rel:e} (> {tol:e})"
        );
    }
    let n_want = want.keys().filter(|k| k.starts_with("grad.")).count();
    assert_eq!(
        n_grads, n_want,
        "{name}: parameter count differs from torch"
    );
    eprintln!(
        "{dtype:?} {name:17} dropout {with_dropout:5} {n_grads} gradients: worst relative error {:.3e} ({})",
        worst.1, worst.0
    );
    worst.1
}

#[test]
fn tiny_finetune_gradients_match_pytorch() {
    let dir = root().join("fixtures/finetune/tiny");
    for name in CONFIGS {
        for drop in [false, true] {
            check(&dir, name, DType::F64, 1e-9, drop);
            check(&dir, name, DType::F32, 1e-3, drop);
        }
    }
}

#[test]
fn full_size_finetune_gradients_match_pytorch() {
    let dir = fixture_dir("full", "finetune");
    for name in CONFIGS {
        for drop in [false, true] {
            check(&dir, name, DType::F64, 1e-4, drop);
            check(&dir, name, DType::F32, 5e-3, drop);
        }
    }
}
