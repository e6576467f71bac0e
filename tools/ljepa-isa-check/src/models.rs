//! The model cases: the parity fixtures (PyTorch float64 outputs on the same weights and inputs:
//! `fixtures/encoder/tiny`, `fixtures/predictor/tiny/<config>`, committed; `fixtures/full/…`, made
//! by `just fixtures`) through the encoder's stages and the predictor, as `ljepa` runs them (the fused inference paths over the kernels,
//! f32 and bf16). Each output is the stages' tensors flattened and concatenated; its reference is
//! the fixture's expected tensors in the same order.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

// The fine-tuning gradient parity of the tests and the device check, on the committed PyTorch
// fixtures (float64 autograd).
#[path = "../../../tests/common/finetune_parity.rs"]
mod finetune_parity;
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::models::ops::Precision;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};

/// The workspace root, where the fixtures are (this crate is built in the tree).
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn flat(tensors: &[&Tensor]) -> Vec<f32> {
    let mut all = Vec::new();
    for t in tensors {
        let v = t
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .expect("a tensor the harness can read");
        all.extend(v);
    }
    all
}

/// The encoder's stages, in the order of [`encoder_expected`].
const STAGES: [&str; 6] = [
    "backbone_features",
    "features",
    "slots",
    "predicted_slots",
    "masks",
    "decoder_masks",
];

/// The fixtures of a model at a size ("tiny" or "full").
fn fixture_dir(size: &str, model: &str) -> PathBuf {
    match size {
        "tiny" => root().join("fixtures").join(model).join("tiny"),
        _ => root().join("fixtures/full").join(model),
    }
}

/// The first `frames` frames of the first `samples` samples of a [B, T, …] tensor ([B, …] with
/// `frames` None).
fn head(t: &Tensor, samples: usize, frames: Option<usize>) -> Tensor {
    let t = t.narrow(0, 0, samples).expect("enough samples");
    match frames {
        Some(f) => t.narrow(1, 0, f).expect("enough frames"),
        None => t,
    }
}

/// The encoder (`naming`: "hf" or "timm") of a size on its fixture's clip, at a precision; with
/// `first`, on the first frame of the first sample alone (the slot recurrence runs forward in
/// time, so its outputs are those of the whole clip's first frame: an emulated full-size
/// backbone costs ~30 s a frame).
pub fn encoder(size: &str, naming: &str, precision: Precision, first: bool) -> Vec<f32> {
    let dir = fixture_dir(size, "encoder");
    let mut clip = load(&dir.join("clip.safetensors"));
    if first {
        clip.insert("frames".into(), head(&clip["frames"], 1, Some(1)));
        clip.insert("noise".into(), head(&clip["noise"], 1, None));
    }
    let mut enc = VideoSaur::load(
        &dir.join(format!("encoder_{naming}.safetensors")),
        &Device::Cpu,
    )
    .expect("the tiny encoder");
    enc.set_precision(precision);
    let opts = EncodeOptions {
        decoder: true,
        keep_backbone_features: true,
        frame_batch: 4,
    };
    let out = enc
        .encode(&clip["frames"], &clip["noise"], opts)
        .expect("encode");
    let backbone = out.backbone_features.expect("backbone features");
    let decoder = out.decoder_masks.expect("decoder masks");
    flat(&[
        &backbone,
        &out.features,
        &out.slots,
        &out.predicted_slots,
        &out.masks,
        &decoder,
    ])
}

pub fn encoder_expected(size: &str, naming: &str, first: bool) -> Vec<f32> {
    let dir = fixture_dir(size, "encoder");
    let expected = load(&dir.join(format!("expected_{naming}.safetensors")));
    let parts: Vec<Tensor> = STAGES
        .iter()
        .map(|s| {
            let t = &expected[*s];
            if first {
                head(t, 1, Some(1))
            } else {
                t.clone()
            }
        })
        .collect();
    flat(&parts.iter().collect::<Vec<_>>())
}

/// A fixture's predictor at a precision, its inputs, and how many history steps of slots and
/// proprio (`th`) and of actions (`n_act`: FAC's future actions too) `predict` takes.
struct PredictorFixture {
    model: Cjepa,
    inputs: HashMap<String, Tensor>,
    th: usize,
    n_act: usize,
}

fn predictor_fixture(size: &str, config: &str, precision: Precision) -> PredictorFixture {
    let dir = fixture_dir(size, "predictor").join(config);
    let inputs = load(&dir.join("inputs.safetensors"));
    let mut model =
        Cjepa::load(&dir.join("predictor.safetensors"), &Device::Cpu).expect("the predictor");
    model.set_precision(precision);
    let th = model.cfg.history;
    // the full history, without FAC's future actions (predict takes them when fac)
    let n_act = if model.cfg.fac {
        th + model.cfg.num_preds
    } else {
        th
    };
    PredictorFixture {
        model,
        inputs,
        th,
        n_act,
    }
}

/// A predictor's inference over its full history (`infer_h{T_h}` of the fixture).
pub fn predictor(size: &str, config: &str, precision: Precision) -> Vec<f32> {
    let f = predictor_fixture(size, config, precision);
    let (model, inputs, th, n_act) = (&f.model, &f.inputs, f.th, f.n_act);
    let actions = inputs
        .get("actions")
        .map(|a| a.narrow(1, 0, n_act).unwrap());
    let proprio = inputs.get("proprio").map(|p| p.narrow(1, 0, th).unwrap());
    let got = model
        .predict(
            &inputs["slots"].narrow(1, 0, th).unwrap(),
            actions.as_ref(),
            proprio.as_ref(),
        )
        .expect("predict");
    flat(&[&got])
}

/// `--batch` must change no number: the fixture's samples repeated into a batch of five, each
/// prediction minus that sample's own prediction alone (all zeros when rows do not depend on
/// their batch).
pub fn predictor_batching(size: &str, config: &str, precision: Precision) -> Vec<f32> {
    let f = predictor_fixture(size, config, precision);
    let (model, inputs, th, n_act) = (&f.model, &f.inputs, f.th, f.n_act);
    let b = inputs["slots"].dim(0).expect("slots [B, T, N, D]");
    let order: Vec<usize> = (0..5).map(|i| i % b).collect();
    let pick = |t: &Tensor, len: usize, rows: &[usize]| {
        let parts: Vec<Tensor> = rows
            .iter()
            .map(|&i| t.narrow(0, i, 1).unwrap().narrow(1, 0, len).unwrap())
            .collect();
        Tensor::cat(&parts, 0).unwrap()
    };
    let run = |rows: &[usize]| {
        let actions = inputs.get("actions").map(|a| pick(a, n_act, rows));
        let proprio = inputs.get("proprio").map(|p| pick(p, th, rows));
        model
            .predict(
                &pick(&inputs["slots"], th, rows),
                actions.as_ref(),
                proprio.as_ref(),
            )
            .expect("predict")
    };
    let batched = run(&order);
    let alone: Vec<Tensor> = order.iter().map(|&i| run(&[i])).collect();
    let alone = Tensor::cat(&alone, 0).unwrap();
    flat(&[&(batched - alone).unwrap()])
}

/// As [`predictor_batching`] for the encoder: the clip through the backbone 1, 3 and 4 frames
/// at a time (`EncodeOptions::frame_batch`), every stage minus the 4-at-a-time stage.
pub fn encoder_batching(size: &str, naming: &str, precision: Precision) -> Vec<f32> {
    let dir = fixture_dir(size, "encoder");
    let clip = load(&dir.join("clip.safetensors"));
    let mut enc = VideoSaur::load(
        &dir.join(format!("encoder_{naming}.safetensors")),
        &Device::Cpu,
    )
    .expect("the encoder");
    enc.set_precision(precision);
    let stages = |frame_batch: usize| {
        let opts = EncodeOptions {
            decoder: true,
            keep_backbone_features: true,
            frame_batch,
        };
        let out = enc
            .encode(&clip["frames"], &clip["noise"], opts)
            .expect("encode");
        vec![
            out.backbone_features.expect("backbone features"),
            out.features,
            out.slots,
            out.predicted_slots,
            out.masks,
            out.decoder_masks.expect("decoder masks"),
        ]
    };
    let base = stages(4);
    let mut diffs = Vec::new();
    for fb in [1, 3] {
        for (a, b) in stages(fb).iter().zip(&base) {
            diffs.push((a - b).unwrap());
        }
    }
    flat(&diffs.iter().collect::<Vec<_>>())
}

/// The bound of a batching case: zeros, as many as it has numbers.
pub fn zeros_like(f: fn() -> Vec<f32>) -> Vec<f32> {
    vec![0.0; f().len()]
}

pub fn predictor_expected(size: &str, config: &str) -> Vec<f32> {
    let dir = fixture_dir(size, "predictor").join(config);
    let model =
        Cjepa::load(&dir.join("predictor.safetensors"), &Device::Cpu).expect("the predictor");
    let expected = load(&dir.join("expected.safetensors"));
    flat(&[&expected[&format!("infer_h{}", model.cfg.history)]])
}

/// Every loss configuration of `fixtures/finetune/tiny`, dropout off and on, at a precision:
/// the worst relative error of a loss term and of a gradient to PyTorch's (f32), or one minus
/// the smallest gradient cosine (bf16), per configuration — numbers that the reference (zeros)
/// bounds at the tests' limits.
pub fn finetune(precision: Precision) -> Vec<f32> {
    let dir = root().join("fixtures/finetune/tiny");
    let mut out = Vec::new();
    for name in finetune_parity::CONFIGS {
        for dropout in [false, true] {
            let p = finetune_parity::finetune_grad_parity(
                &dir,
                name,
                &Device::Cpu,
                DType::F32,
                precision,
                dropout,
            )
            .unwrap_or_else(|e| panic!("fine-tuning gradients, {name}: {e:#}"));
            match precision {
                Precision::F32 => out.extend([p.worst_loss() as f32, p.worst_grad().1 as f32]),
                Precision::Bf16 => out.push((1.0 - p.min_cosine()) as f32),
            }
        }
    }
    out
}

/// The bound of [`finetune`]'s numbers: zeros, as many.
pub fn finetune_bound(precision: Precision) -> Vec<f32> {
    let per = if precision == Precision::F32 { 2 } else { 1 };
    vec![0.0; finetune_parity::CONFIGS.len() * 2 * per]
}
