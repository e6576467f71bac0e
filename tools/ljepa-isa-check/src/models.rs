//! The model cases: the parity fixtures (PyTorch float64 outputs on the same weights and inputs:
//! `fixtures/encoder/tiny`, `fixtures/predictor/tiny/<config>`, committed; `fixtures/full/…`, made
//! by `just fixtures`) through the encoder's stages and the predictor, as `ljepa` runs them (the
//! fused inference paths over the kernels, f32 and bf16), and fine-tuning's gradients. Each
//! output is the stages' tensors flattened and concatenated; its reference is the fixture's
//! expected tensors in the same order.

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

/// The fixture's encoder (`naming`: "hf" or "timm") of a size at a precision, and its clip.
fn encoder_fixture(
    size: &str,
    naming: &str,
    precision: Precision,
) -> (VideoSaur, HashMap<String, Tensor>) {
    let dir = fixture_dir(size, "encoder");
    let clip = load(&dir.join("clip.safetensors"));
    let path = dir.join(format!("encoder_{naming}.safetensors"));
    let mut enc =
        VideoSaur::load(&path, &Device::Cpu).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    enc.set_precision(precision);
    (enc, clip)
}

/// Every stage of encoding `frames`, `frame_batch` frames through the backbone at a time, in the
/// order of [`STAGES`].
fn stages(enc: &VideoSaur, frames: &Tensor, noise: &Tensor, frame_batch: usize) -> Vec<Tensor> {
    let opts = EncodeOptions {
        decoder: true,
        keep_backbone_features: true,
        frame_batch,
    };
    let out = enc.encode(frames, noise, opts).expect("encode");
    vec![
        out.backbone_features.expect("backbone features"),
        out.features,
        out.slots,
        out.predicted_slots,
        out.masks,
        out.decoder_masks.expect("decoder masks"),
    ]
}

/// The encoder (`naming`: "hf" or "timm") of a size on its fixture's clip, at a precision; with
/// `first`, on the first frame of the first sample alone (the slot recurrence runs forward in
/// time, so its outputs are those of the whole clip's first frame: an emulated full-size
/// backbone takes about 3 minutes a frame).
pub fn encoder(size: &str, naming: &str, precision: Precision, first: bool) -> Vec<f32> {
    let (enc, clip) = encoder_fixture(size, naming, precision);
    let (frames, noise) = if first {
        (
            head(&clip["frames"], 1, Some(1)),
            head(&clip["noise"], 1, None),
        )
    } else {
        (clip["frames"].clone(), clip["noise"].clone())
    };
    flat(&stages(&enc, &frames, &noise, 4).iter().collect::<Vec<_>>())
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

impl PredictorFixture {
    /// The predictions for the fixture's samples `rows` (in that order, repeats allowed) over
    /// the full history.
    fn predict(&self, rows: &[usize]) -> Tensor {
        let pick = |t: &Tensor, len: usize| {
            let parts: Vec<Tensor> = rows
                .iter()
                .map(|&i| t.narrow(0, i, 1).unwrap().narrow(1, 0, len).unwrap())
                .collect();
            Tensor::cat(&parts, 0).unwrap()
        };
        let actions = self.inputs.get("actions").map(|a| pick(a, self.n_act));
        let proprio = self.inputs.get("proprio").map(|p| pick(p, self.th));
        self.model
            .predict(
                &pick(&self.inputs["slots"], self.th),
                actions.as_ref(),
                proprio.as_ref(),
            )
            .expect("predict")
    }

    fn samples(&self) -> usize {
        self.inputs["slots"].dim(0).expect("slots [B, T, N, D]")
    }
}

/// A predictor's inference over its full history (`infer_h{T_h}` of the fixture).
pub fn predictor(size: &str, config: &str, precision: Precision) -> Vec<f32> {
    let f = predictor_fixture(size, config, precision);
    let all: Vec<usize> = (0..f.samples()).collect();
    flat(&[&f.predict(&all)])
}

/// `--batch` must change no number: the fixture's samples repeated into a batch of five, each
/// prediction minus that sample's own prediction alone (all zeros when rows do not depend on
/// their batch).
pub fn predictor_batching(size: &str, config: &str, precision: Precision) -> Vec<f32> {
    let f = predictor_fixture(size, config, precision);
    let order: Vec<usize> = (0..5).map(|i| i % f.samples()).collect();
    let batched = f.predict(&order);
    let alone: Vec<Tensor> = order.iter().map(|&i| f.predict(&[i])).collect();
    let alone = Tensor::cat(&alone, 0).unwrap();
    flat(&[&(batched - alone).unwrap()])
}

/// As [`predictor_batching`] for the encoder: the clip through the backbone 1, 3 and 4 frames
/// at a time (`EncodeOptions::frame_batch`), every stage minus the 4-at-a-time stage.
pub fn encoder_batching(size: &str, naming: &str, precision: Precision) -> Vec<f32> {
    let (enc, clip) = encoder_fixture(size, naming, precision);
    let base = stages(&enc, &clip["frames"], &clip["noise"], 4);
    let mut diffs = Vec::new();
    for fb in [1, 3] {
        for (a, b) in stages(&enc, &clip["frames"], &clip["noise"], fb)
            .iter()
            .zip(&base)
        {
            diffs.push((a - b).unwrap());
        }
    }
    flat(&diffs.iter().collect::<Vec<_>>())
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
/// the smallest gradient cosine (bf16), per configuration — numbers that a reference of zeros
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
