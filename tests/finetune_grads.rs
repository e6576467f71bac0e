//! Gradient parity of the fine-tuning losses with PyTorch (tests/reference/finetune_ref.py, float64
//! autograd), one batch per loss configuration: H-MSE, MSE, contrastive, inverse dynamics, FAC,
//! no masking (OC-JEPA), each with dropout off (eval numerics) and on (the fixture's keep masks,
//! fed in through `FixedDropout`). Relative L2 error per parameter's gradient ≤ 1e-4 in F64
//! (measured ~1e-15 on the tiny fixtures, ~1e-13 at full size), plus a looser F32 check. Full-size fixtures:
//! `python tests/reference/make_finetune_fixtures.py --size full --out fixtures/full/finetune
//! --predictor weights/predictor_demo_untrained.safetensors`.

mod common;
#[path = "common/finetune_parity.rs"]
mod finetune_parity;

use std::path::Path;

use candle_core::{DType, Device};
use common::*;
use finetune_parity::{finetune_grad_parity, CONFIGS};
use libero_jepa::models::ops::Precision;

/// Dropout off (`grads.safetensors`) or on (`dropout.safetensors`, masks included): every loss
/// term and every gradient within `tol` (relative) of torch's.
fn check(dir: &Path, name: &str, dtype: DType, tol: f64, with_dropout: bool) -> f64 {
    let p = finetune_grad_parity(dir, name, &Device::Cpu, dtype, Precision::F32, with_dropout)
        .unwrap_or_else(|e| panic!("{name} {dtype:?}: {e:#}"));
    for (k, v, w, rel) in &p.losses {
        assert!(
            *rel <= tol,
            "{name} {dtype:?}: loss term {k} = {v} vs torch {w} (rel {rel:e})"
        );
    }
    for (k, rel, _) in &p.grads {
        if std::env::var("LJEPA_GRAD_DEBUG").is_ok() {
            eprintln!("  {k:50} {rel:.3e}");
        }
        assert!(
            *rel <= tol,
            "{name} {dtype:?}: gradient of {k} has relative error {rel:e} (> {tol:e})"
        );
    }
    let (worst_name, worst) = p.worst_grad();
    eprintln!(
        "{dtype:?} {name:17} dropout {with_dropout:5} {} gradients: worst relative error {worst:.3e} ({worst_name})",
        p.grads.len()
    );
    worst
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

/// Under `--dtype bf16` the action and proprio encoders train with the products their bf16
/// inference computes (they trained in f32 before, while inference rounded them): the training
/// path's tokens equal the inference path's at bf16 and differ from f32's.
#[test]
fn bf16_training_rounds_the_encoders_as_bf16_inference_does() {
    let dev = Device::Cpu;
    let path = root().join("fixtures/finetune/tiny/predictor.safetensors");
    let mut m = libero_jepa::models::cjepa::Cjepa::load(&path, &dev).unwrap();
    let cfg = m.cfg.clone();
    assert!(cfg.proprio, "the fixture predictor has a proprio token");
    let seeded = |seed, dims: &[usize]| libero_jepa::util::seeded_normal(seed, dims, &dev).unwrap();
    let a = seeded(1, &[2, 3, cfg.action_width()]);
    let p = seeded(2, &[2, 3, cfg.proprio_dim]);
    let f32_tokens = [m.encode_actions(&a).unwrap(), m.encode_proprio(&p).unwrap()];
    m.set_precision(Precision::Bf16);
    let train = [m.encode_actions(&a).unwrap(), m.encode_proprio(&p).unwrap()];
    let inference = [
        m.encode_actions_inference(&a).unwrap(),
        m.encode_proprio_inference(&p).unwrap(),
    ];
    for (i, what) in ["actions", "proprio"].iter().enumerate() {
        let same = max_abs_diff(&train[i], &inference[i]);
        let apart = max_abs_diff(&train[i], &f32_tokens[i]);
        assert!(
            same <= 1e-6,
            "{what}: bf16 training vs inference differ by {same}"
        );
        assert!(
            apart > 1e-4,
            "{what}: bf16 training equals f32 ({apart}): not rounded"
        );
    }
}
