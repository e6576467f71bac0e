//! The device check: what a machine with a GPU (and no network, no compiler) runs to show that
//! the models give the CPU's numbers on it, in f32 and bf16, and how fast. Built here with
//! `--features cuda`, carried to that machine with the tree, run by `scripts/device-check.sh`.
//! It also runs with `--device cpu`, which is how it is checked on machines without a GPU.
//!
//! 1. **Parity with PyTorch**: the committed tiny fixtures (`fixtures/encoder/tiny`,
//!    `fixtures/predictor/tiny/<config>`: float64 PyTorch outputs on the same weights and inputs)
//!    encoded / predicted on the device; the max abs error per stage (f32, held to the tests'
//!    1e-4 encoder / 1e-5 predictor bounds) and the mean cosine (bf16).
//! 2. **Fine-tuning gradients**: every loss configuration of `fixtures/finetune/tiny` (H-MSE,
//!    MSE, contrastive, inverse dynamics, FAC, no masking; dropout off and on) — loss terms and
//!    each parameter's gradient against PyTorch's float64 autograd, f32 within 1e-3 relative,
//!    bf16 mixed precision with every gradient's cosine ≥ 0.999.
//! 3. **Full size, device against CPU**: the full-size encoder (DINOv2-S/14 at 196, 7 × 128 slots,
//!    decoder) and predictor (the LIBERO-JEPA layout) with seeded weights, run on the device and on
//!    the CPU (the path the parity tests hold to PyTorch); max abs error and mean cosine of slots,
//!    masks and predictions, in f32 and bf16.
//! 4. **Batching**: the full-size predictor's windows at once against alone and inside larger
//!    batches, the tiny fixture predictor's samples, the full-size encoder's frames 1 / 3 / 4 at
//!    a time — max abs differences, each a failure unless exactly 0: on the CPU's kernels, and
//!    on candle's matmul (cuBLAS on a GPU), whose products run in blocks of one shape because it
//!    chooses its kernels by shape.
//! 5. **Throughput** on the device: encode 16 frames, predictor forward at batch 1 / 32 / 300, a
//!    v6e fine-tuning step at batch 64 (`benches/common`'s step, seeded full-size weights), in
//!    f32 and bf16 (best of `--reps` after a warm-up, the device synchronised around each call);
//!    and what the fixed-shape blocks of section 4 cost: one product at the workloads' sizes as
//!    one candle matmul against in blocks, and how far one call's rows move from the same rows
//!    alone (`block_cost`).
//! 6. **The CLI on the device** (with `--cli-slots DIR`, which `scripts/device-check.sh` fills by
//!    running the carried `ljepa`: `synth`, then `extract` with the tiny fixture encoder on the
//!    device in f32 and bf16 and on the CPU): the slots the device's runs wrote against the
//!    CPU's, demo by demo — max abs difference and mean cosine; a failure past the tests'
//!    encoder bound (1e-4) in f32 or below 0.999 mean cosine in bf16.
//!
//! `cargo run --release --example device_check -- [--device cuda:0] [--out device_check.json]
//! [--reps 5] [--skip-throughput] [--root DIR] [--cli-slots DIR]`. The fixtures are read under
//! `--root` (default: the current directory, which `scripts/device-check.sh` makes the tree's
//! root) — not under the build machine's source path, which a carried binary would otherwise
//! look in. Exit 1 if a parity bound is missed or anything fails.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use libero_jepa::data::slots::{read_demo, Manifest};
use libero_jepa::device::parse_device;
use libero_jepa::formats::{kind, FORMAT_VERSION};
use libero_jepa::io::LjepaFile;
use libero_jepa::models::cjepa::{Cjepa, CjepaConfig};
use libero_jepa::models::ops::{fixed_shape, Precision};
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur, VideoSaurConfig};
use libero_jepa::util::seeded_normal;
use serde_json::{json, Value};

#[path = "../tests/common/finetune_parity.rs"]
mod finetune_parity;
// the fine-tuning step `cargo bench --bench finetune` and `bench_workloads` time
#[path = "../benches/common/mod.rs"]
mod bench_common;

const ENCODER_TOL: f64 = 1e-4;
const PREDICTOR_TOL: f64 = 1e-5;
/// The fine-tuning gradients' bound in f32 (relative, per loss term and per gradient), as
/// `tests/finetune_grads.rs` holds the CPU to.
const FINETUNE_F32_TOL: f64 = 1e-3;
/// The smallest gradient cosine to torch's float64 one that bf16 mixed precision may give (the
/// CPU gives 0.99992 or more, with its kernels and through candle's ops).
const FINETUNE_BF16_MIN_COS: f64 = 0.999;
/// The full-size configurations of the demo models (weights/README.md).
const FULL_ENCODER: &str = r#"{"backbone": {"final_layernorm": true, "hidden_size": 384, "layer_norm_eps": 1e-06, "mlp_dim": 1536, "naming": "hf", "num_heads": 6, "num_layers": 12, "patch_size": 14, "pos_interp": "bicubic", "source_grid": 37}, "decoder": {"mlp_dim": 512, "num_blocks": 3, "num_heads": 4, "output_dim": 580, "renderer_dims": [1024, 1024, 1024]}, "feature_mlp_hidden": 768, "image_mean": [0.485, 0.456, 0.406], "image_size": 196, "image_std": [0.229, 0.224, 0.225], "kvq_dim": 128, "ln_eps": 1e-05, "n_iters": 2, "n_iters_first": 3, "num_slots": 7, "predictor_blocks": 1, "predictor_heads": 4, "predictor_mlp_dim": 512, "slot_attention_eps": 1e-08, "slot_dim": 128}"#;
const FULL_PREDICTOR: &str = r#"{"action_block": 4, "action_dim": 7, "action_encoder": "mlp", "action_mlp_hidden": 128, "depth": 6, "dropout": 0.1, "fac": false, "heads": 16, "history": 5, "ln_eps": 1e-05, "masking": {"fixed_indices": [0, 1, 5], "k": 3, "mode": "random"}, "mlp_dim": 2048, "num_preds": 3, "num_slots": 7, "proprio": true, "proprio_dim": 8, "slot_dim": 128, "slot_l2norm": true, "source_form": "lightning", "token_order": ["objects", "proprio", "action"], "tokens_per_frame": 9}"#;

/// Weights for any module from its tensor names: a name's FNV-1a hash seeds a ChaCha8 normal
/// draw, scaled by 0.02 (LayerNorm weights 1 + that), so the CPU and the device build the same
/// model without a weights file.
struct SeededWeights;

impl SimpleBackend for SeededWeights {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let seed = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
        let n = seeded_normal(seed, s.dims(), &Device::Cpu).map_err(candle_core::Error::wrap)?;
        let norm_weight = s.rank() == 1 && name.ends_with("weight");
        let t = if norm_weight {
            n.affine(0.02, 1.0)?
        } else {
            n.affine(0.02, 0.0)?
        };
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("seeded weights: `{name}` was asked for without a shape")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The seeded weights, each tensor also kept by name: what a model asked for, as a file holds it.
struct Recorded(std::sync::Arc<std::sync::Mutex<HashMap<String, Tensor>>>);

impl SimpleBackend for Recorded {
    fn get(
        &self,
        s: Shape,
        name: &str,
        init: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = SeededWeights.get(s, name, init, dtype, dev)?;
        self.0
            .lock()
            .map_err(|_| candle_core::Error::Msg("seeded weights: a poisoned lock".into()))?
            .insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        SeededWeights.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The full-size predictor with seeded weights on `dev` as a loaded predictor file (the
/// fine-tuning step takes its initial weights from one): every tensor the model asks for.
fn seeded_predictor_file(dev: &Device) -> Result<LjepaFile> {
    let cfg: CjepaConfig = serde_json::from_str(FULL_PREDICTOR)?;
    let kept = std::sync::Arc::new(std::sync::Mutex::new(HashMap::new()));
    let vb = VarBuilder::from_backend(Box::new(Recorded(kept.clone())), DType::F32, dev.clone());
    Cjepa::new(&vb, &cfg)?;
    drop(vb);
    let tensors = std::mem::take(
        &mut *kept
            .lock()
            .map_err(|_| anyhow::anyhow!("seeded weights: a poisoned lock"))?,
    );
    Ok(LjepaFile {
        path: PathBuf::from("<the seeded full-size predictor>"),
        kind: kind::CJEPA_PREDICTOR.to_string(),
        format_version: FORMAT_VERSION,
        config: serde_json::from_str(FULL_PREDICTOR)?,
        source: None,
        metadata: HashMap::new(),
        tensors: std::sync::Arc::new(tensors),
    })
}

fn seeded_vb(dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededWeights), DType::F32, dev.clone())
}

fn load(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("{}: cannot read the fixture", path.display()))
}

/// (max abs error, mean cosine over the last axis) of `got` against `want`, in f64 on the CPU.
fn compare(got: &Tensor, want: &Tensor) -> Result<(f64, f64)> {
    if got.dims() != want.dims() {
        bail!("shape {:?}, expected {:?}", got.dims(), want.dims());
    }
    let d = *got.dims().last().unwrap_or(&1);
    let g = got
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F64)?
        .reshape(((), d))?;
    let w = want
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F64)?
        .reshape(((), d))?;
    let err = (&g - &w)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f64>()?;
    let dot = (&g * &w)?.sum(1)?;
    let norms = (g.sqr()?.sum(1)?.sqrt()? * w.sqr()?.sum(1)?.sqrt()?)?;
    let cos = (dot / norms.clamp(1e-300, f64::MAX)?)?
        .mean_all()?
        .to_scalar::<f64>()?;
    if !(err.is_finite() && cos.is_finite()) {
        bail!("non-finite output (max abs error {err}, cosine {cos})");
    }
    Ok((err, cos))
}

fn stage(name: &str, got: &Tensor, want: &Tensor) -> Result<Value> {
    let (err, cos) = compare(got, want).with_context(|| format!("stage {name}"))?;
    Ok(json!({"stage": name, "max_abs_err": err, "mean_cos": cos}))
}

fn encoder_stages(
    enc: &VideoSaur,
    frames: &Tensor,
    noise: &Tensor,
    dev: &Device,
) -> Result<Vec<(&'static str, Tensor)>> {
    encoder_stages_by(enc, frames, noise, dev, 4)
}

/// As [`encoder_stages`], `frame_batch` frames through the backbone at a time.
fn encoder_stages_by(
    enc: &VideoSaur,
    frames: &Tensor,
    noise: &Tensor,
    dev: &Device,
    frame_batch: usize,
) -> Result<Vec<(&'static str, Tensor)>> {
    let opts = EncodeOptions {
        decoder: true,
        keep_backbone_features: true,
        frame_batch,
    };
    let out = enc.encode(&frames.to_device(dev)?, &noise.to_device(dev)?, opts)?;
    Ok(vec![
        (
            "backbone_features",
            out.backbone_features.context("no backbone features")?,
        ),
        ("features", out.features),
        ("slots", out.slots),
        ("predicted_slots", out.predicted_slots),
        ("masks", out.masks),
        (
            "decoder_masks",
            out.decoder_masks.context("no decoder masks")?,
        ),
    ])
}

/// Section 1: the committed tiny fixtures on the device, against PyTorch's float64 outputs.
fn fixture_parity(root: &Path, dev: &Device, failures: &mut Vec<String>) -> Result<Value> {
    let mut rows = vec![];
    let dir = root.join("fixtures/encoder/tiny");
    let clip = load(&dir.join("clip.safetensors"))?;
    for naming in ["hf", "timm"] {
        let expected = load(&dir.join(format!("expected_{naming}.safetensors")))?;
        for precision in [Precision::F32, Precision::Bf16] {
            let path = dir.join(format!("encoder_{naming}.safetensors"));
            let mut enc = VideoSaur::load(&path, dev)?;
            enc.set_precision(precision);
            for (name, got) in encoder_stages(&enc, &clip["frames"], &clip["noise"], dev)? {
                let want = expected
                    .get(name)
                    .with_context(|| format!("no `{name}` expected"))?;
                let mut r = stage(name, &got, want)?;
                if precision == Precision::F32 && r["max_abs_err"].as_f64() > Some(ENCODER_TOL) {
                    failures.push(format!("encoder tiny {naming} f32 {name}: {r}"));
                }
                r["model"] = json!(format!("encoder tiny {naming}"));
                r["dtype"] = json!(precision.name());
                rows.push(r);
            }
        }
    }
    for config in ["pusht", "clevrer", "libero", "libero_fac"] {
        let dir = root.join("fixtures/predictor/tiny").join(config);
        let inputs = load(&dir.join("inputs.safetensors"))?;
        let expected = load(&dir.join("expected.safetensors"))?;
        for precision in [Precision::F32, Precision::Bf16] {
            let mut model = Cjepa::load(&dir.join("predictor.safetensors"), dev)?;
            model.set_precision(precision);
            let cfg = model.cfg.clone();
            let on = |k: &str| inputs.get(k).map(|t| t.to_device(dev)).transpose();
            let (slots, actions, proprio) = (
                on("slots")?.context("no slots")?,
                on("actions")?,
                on("proprio")?,
            );
            let th = cfg.history;
            // the full history, without FAC's future actions (predict takes them when fac)
            let n_act = if cfg.fac { th + cfg.num_preds } else { th };
            let actions = actions.map(|a| a.narrow(1, 0, n_act)).transpose()?;
            let got = model.predict(
                &slots.narrow(1, 0, th)?,
                actions.as_ref(),
                proprio.map(|p| p.narrow(1, 0, th)).transpose()?.as_ref(),
            )?;
            let want = expected
                .get(&format!("infer_h{th}"))
                .context("no inference expected")?;
            let mut r = stage("predict", &got, want)?;
            if precision == Precision::F32 && r["max_abs_err"].as_f64() > Some(PREDICTOR_TOL) {
                failures.push(format!("predictor tiny {config} f32: {r}"));
            }
            r["model"] = json!(format!("predictor tiny {config}"));
            r["dtype"] = json!(precision.name());
            rows.push(r);
        }
    }
    Ok(Value::Array(rows))
}

/// Section 2: fine-tuning on the device: every loss configuration of the committed PyTorch gradient
/// fixtures (`fixtures/finetune/tiny`, float64 autograd), dropout off and on — the losses'
/// backward through the ops this device runs (on a GPU: candle's, whose gradients the CPU's
/// fused kernels never rely on). f32 is held to the CPU tests' bound; bf16 (mixed precision,
/// `finetune --dtype bf16`) to a smallest gradient cosine of [`FINETUNE_BF16_MIN_COS`].
fn finetune_gradients(root: &Path, dev: &Device, failures: &mut Vec<String>) -> Result<Value> {
    let dir = root.join("fixtures/finetune/tiny");
    let mut rows = vec![];
    for name in finetune_parity::CONFIGS {
        for dropout in [false, true] {
            for precision in [Precision::F32, Precision::Bf16] {
                let p = finetune_parity::finetune_grad_parity(
                    &dir,
                    name,
                    dev,
                    DType::F32,
                    precision,
                    dropout,
                )
                .with_context(|| format!("fine-tuning gradients, {name}"))?;
                let (worst_param, worst) = p.worst_grad();
                let r = json!({
                    "config": name, "dropout": dropout, "dtype": precision.name(),
                    "gradients": p.grads.len(), "worst_loss_rel_err": p.worst_loss(),
                    "worst_grad_rel_err": worst, "worst_grad": worst_param,
                    "min_grad_cos": p.min_cosine(),
                });
                let missed = match precision {
                    Precision::F32 => worst.max(p.worst_loss()) > FINETUNE_F32_TOL,
                    Precision::Bf16 => p.min_cosine() < FINETUNE_BF16_MIN_COS,
                };
                if missed {
                    failures.push(format!("fine-tuning gradients: {r}"));
                }
                rows.push(r);
            }
        }
    }
    Ok(Value::Array(rows))
}

/// Section 3: full-size models with seeded weights, the device against the CPU.
fn full_size_vs_cpu(dev: &Device) -> Result<Value> {
    let ecfg: VideoSaurConfig = serde_json::from_str(FULL_ENCODER)?;
    let pcfg: CjepaConfig = serde_json::from_str(FULL_PREDICTOR)?;
    let sz = ecfg.image_size;
    let frames = seeded_normal(1, &[1, 4, 3, sz, sz], &Device::Cpu)?;
    let noise = seeded_normal(2, &[1, ecfg.num_slots, ecfg.slot_dim], &Device::Cpu)?;
    let (th, s, d) = (pcfg.history, pcfg.tokens_per_frame, pcfg.slot_dim);
    let tokens = seeded_normal(3, &[32, th, s, d], &Device::Cpu)?;
    let cpu_enc = VideoSaur::new(&seeded_vb(&Device::Cpu), &ecfg)?;
    let cpu_pred = Cjepa::new(&seeded_vb(&Device::Cpu), &pcfg)?;
    let want_enc = encoder_stages(&cpu_enc, &frames, &noise, &Device::Cpu)?;
    let want_pred = cpu_pred.predictor.forward_inference(&tokens, None)?;
    let mut rows = vec![];
    for precision in [Precision::F32, Precision::Bf16] {
        let mut enc = VideoSaur::new(&seeded_vb(dev), &ecfg)?;
        enc.set_precision(precision);
        for ((name, got), (_, want)) in encoder_stages(&enc, &frames, &noise, dev)?
            .iter()
            .zip(&want_enc)
        {
            let mut r = stage(name, got, want)?;
            r["model"] = json!("encoder full, against the CPU in f32");
            r["dtype"] = json!(precision.name());
            rows.push(r);
        }
        let mut pred = Cjepa::new(&seeded_vb(dev), &pcfg)?;
        pred.set_precision(precision);
        let got = pred
            .predictor
            .forward_inference(&tokens.to_device(dev)?, None)?;
        let mut r = stage("predictor forward b32", &got, &want_pred)?;
        r["model"] = json!("predictor full, against the CPU in f32");
        r["dtype"] = json!(precision.name());
        rows.push(r);
    }
    Ok(Value::Array(rows))
}

/// The largest |a − b| of two outputs, computed on the CPU in f64 (0 exactly when bit-equal up
/// to the sign of zero).
fn max_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    Ok(compare(a, b)?.0)
}

/// Section 4: whether a sample's numbers depend on the batch it is computed in, on the device.
/// The full-size predictor (seeded weights): 5 windows at once against each alone, and as the
/// first 5 of 32 and the first 32 of 300 (the throughput workloads' batches); the tiny libero
/// fixture predictor: 5 windows (its samples in turn) at once against each alone; the full-size
/// encoder: every stage with 1 and 3 frames through the backbone at a time against 4. Every
/// difference is a failure: the CPU's own kernels do not depend on the row count
/// (docs/kernels.md §5), and the products that go to a GEMM which does — candle's matmul off
/// them (a GPU's cuBLAS, the CPU under `LJEPA_KERNELS=candle`), the `gemm` crate on them
/// (`LJEPA_GEMM=crate`) — run in blocks of one shape.
fn batching(root: &Path, dev: &Device, failures: &mut Vec<String>) -> Result<Value> {
    let ecfg: VideoSaurConfig = serde_json::from_str(FULL_ENCODER)?;
    let pcfg: CjepaConfig = serde_json::from_str(FULL_PREDICTOR)?;
    let (th, s, d) = (pcfg.history, pcfg.tokens_per_frame, pcfg.slot_dim);
    let tokens = seeded_normal(4, &[300, th, s, d], &Device::Cpu)?.to_device(dev)?;
    let sz = ecfg.image_size;
    let frames = seeded_normal(5, &[1, 4, 3, sz, sz], &Device::Cpu)?;
    let noise = seeded_normal(6, &[1, ecfg.num_slots, ecfg.slot_dim], &Device::Cpu)?;
    let tiny = root.join("fixtures/predictor/tiny/libero");
    let tiny_inputs = load(&tiny.join("inputs.safetensors"))?;
    let mut rows = vec![];
    for precision in [Precision::F32, Precision::Bf16] {
        let kernel = precision.kernel_name(dev);
        let mut diffs: Vec<(String, f64)> = vec![];
        let mut pred = Cjepa::new(&seeded_vb(dev), &pcfg)?;
        pred.set_precision(precision);
        // windows first..first + count of the 300, predicted together
        let run = |first: usize, count: usize| {
            pred.predictor
                .forward_inference(&tokens.narrow(0, first, count)?, None)
        };
        let (b300, b32, b5) = (run(0, 300)?, run(0, 32)?, run(0, 5)?);
        let alone = (0..5)
            .map(|i| run(i, 1))
            .collect::<candle_core::Result<Vec<_>>>()?;
        diffs.push((
            "predictor full: 5 at once vs each alone".into(),
            max_diff(&b5, &Tensor::cat(&alone, 0)?)?,
        ));
        diffs.push((
            "predictor full: first 5 of 32 vs 5".into(),
            max_diff(&b32.narrow(0, 0, 5)?, &b5)?,
        ));
        diffs.push((
            "predictor full: first 32 of 300 vs 32".into(),
            max_diff(&b300.narrow(0, 0, 32)?, &b32)?,
        ));
        let mut small = Cjepa::load(&tiny.join("predictor.safetensors"), dev)?;
        small.set_precision(precision);
        let h = small.cfg.history;
        let on = |k: &str, n: usize| -> Result<Option<Tensor>> {
            let t = tiny_inputs.get(k).map(|t| t.narrow(1, 0, n)).transpose()?;
            Ok(t.map(|t| t.to_device(dev)).transpose()?)
        };
        // 5 windows, the fixture's samples in turn (as the emulation's batching case takes them)
        let n = tiny_inputs
            .get("slots")
            .context("tiny libero: no slots")?
            .dim(0)?;
        let order = Tensor::new((0..5).map(|i| (i % n) as u32).collect::<Vec<_>>(), dev)?;
        let pick = |t: Option<Tensor>| {
            t.map(|t| t.contiguous()?.index_select(&order, 0))
                .transpose()
        };
        let slots = pick(on("slots", h)?)?.context("tiny libero: no slots")?;
        let (actions, proprio) = (pick(on("actions", h)?)?, pick(on("proprio", h)?)?);
        let all = small.predict(&slots, actions.as_ref(), proprio.as_ref())?;
        let one = |t: &Option<Tensor>, i: usize| t.as_ref().map(|t| t.narrow(0, i, 1)).transpose();
        let each = (0..5)
            .map(|i| {
                let (a, p) = (one(&actions, i)?, one(&proprio, i)?);
                Ok(small.predict(&slots.narrow(0, i, 1)?, a.as_ref(), p.as_ref())?)
            })
            .collect::<Result<Vec<_>>>()?;
        diffs.push((
            "predictor tiny libero: 5 at once vs each alone".into(),
            max_diff(&all, &Tensor::cat(&each, 0)?)?,
        ));
        let mut enc = VideoSaur::new(&seeded_vb(dev), &ecfg)?;
        enc.set_precision(precision);
        let four = encoder_stages_by(&enc, &frames, &noise, dev, 4)?;
        for fb in [1, 3] {
            let other = encoder_stages_by(&enc, &frames, &noise, dev, fb)?;
            let worst = other
                .iter()
                .zip(&four)
                .map(|((_, a), (_, b))| max_diff(a, b))
                .collect::<Result<Vec<_>>>()?
                .into_iter()
                .fold(0.0, f64::max);
            diffs.push((
                format!("encoder full: {fb} frame(s) at a time vs 4, every stage"),
                worst,
            ));
        }
        for (what, diff) in diffs {
            let r = json!({"comparison": what, "dtype": precision.name(), "kernel": kernel, "max_abs_diff": diff});
            if diff != 0.0 {
                failures.push(format!("batching: {r}"));
            }
            rows.push(r);
        }
    }
    Ok(Value::Array(rows))
}

/// Best wall time of `reps` calls after one warm-up, the device synchronised around each.
fn best_of(dev: &Device, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    dev.synchronize()?;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        dev.synchronize()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// Section 5: throughput on the device.
fn throughput(dev: &Device, reps: usize) -> Result<Value> {
    let ecfg: VideoSaurConfig = serde_json::from_str(FULL_ENCODER)?;
    let pcfg: CjepaConfig = serde_json::from_str(FULL_PREDICTOR)?;
    let mut rows = vec![];
    for precision in [Precision::F32, Precision::Bf16] {
        let mut enc = VideoSaur::new(&seeded_vb(dev), &ecfg)?;
        enc.set_precision(precision);
        let sz = ecfg.image_size;
        let frames = seeded_normal(1, &[1, 16, 3, sz, sz], &Device::Cpu)?.to_device(dev)?;
        let noise =
            seeded_normal(2, &[1, ecfg.num_slots, ecfg.slot_dim], &Device::Cpu)?.to_device(dev)?;
        let s = best_of(dev, reps, || {
            enc.encode(&frames, &noise, EncodeOptions::default())?;
            Ok(())
        })?;
        rows.push(json!({"workload": "encode_16_frames", "dtype": precision.name(), "best_s": s, "per_s": 16.0 / s, "unit": "frames/s"}));
        let mut pred = Cjepa::new(&seeded_vb(dev), &pcfg)?;
        pred.set_precision(precision);
        for b in [1usize, 32, 300] {
            let x = seeded_normal(
                10,
                &[b, pcfg.history, pcfg.tokens_per_frame, pcfg.slot_dim],
                &Device::Cpu,
            )?
            .to_device(dev)?;
            let s = best_of(dev, reps, || {
                pred.predictor.forward_inference(&x, None)?;
                Ok(())
            })?;
            rows.push(json!({"workload": format!("predictor_forward_b{b}"), "dtype": precision.name(), "best_s": s, "per_s": b as f64 / s, "unit": "windows/s"}));
        }
        // one fine-tuning step as the benchmarks take it (v6e: losses with dropout, the
        // contrastive negative, backward, clipping, AdamW, EMA), batch 64, from the seeded
        // full-size predictor; best of at most 3 (a step is seconds on a CPU)
        let file = seeded_predictor_file(dev)?;
        let mut step =
            bench_common::BenchStep::from_file(&file, 64, "v6e", dev)?.with_precision(precision);
        let s = best_of(dev, reps.min(3), || {
            step.step()?;
            Ok(())
        })?;
        rows.push(json!({"workload": "finetune_step_b64_v6e", "dtype": precision.name(), "best_s": s, "per_s": 1.0 / s, "unit": "steps/s"}));
        rows.extend(block_cost(dev, reps, precision)?);
    }
    Ok(Value::Array(rows))
}

/// What the fixed-shape blocks cost and what they buy, one product at the sizes of the workloads
/// above (the predictor's fc1 at batch 1 / 32 / 300: 45 rows a window, 128 → 2048; the
/// encoder's MLP fc1 over 16 frames: 197 tokens a frame, 384 → 1536): candle's matmul as one
/// call against [`fixed_shape::matmul`]'s blocks (best of `reps`), and how far the first 45 rows
/// of the one call move from the same rows computed alone (nothing of ours in between: the
/// batch dependence the blocks remove, 0 where the device's kernels do not have one). Off the
/// kernels only; on the kernels' CPU both are candle's one call.
fn block_cost(dev: &Device, reps: usize, precision: Precision) -> Result<Vec<Value>> {
    let dtype = match precision {
        Precision::F32 => DType::F32,
        Precision::Bf16 => DType::BF16,
    };
    let mut rows = vec![];
    for (what, m, k, n) in [
        ("predictor fc1, batch 1", 45, 128, 2048),
        ("predictor fc1, batch 32", 45 * 32, 128, 2048),
        ("predictor fc1, batch 300", 45 * 300, 128, 2048),
        ("encoder fc1, 16 frames", 197 * 16, 384, 1536),
    ] {
        let x = seeded_normal(20, &[m, k], &Device::Cpu)?
            .to_device(dev)?
            .to_dtype(dtype)?;
        let w = seeded_normal(21, &[n, k], &Device::Cpu)?
            .to_device(dev)?
            .to_dtype(dtype)?;
        let wt = w.t()?;
        let one = best_of(dev, reps, || Ok(x.matmul(&wt).map(drop)?))?;
        let blocks = best_of(dev, reps, || Ok(fixed_shape::matmul(&x, &wt).map(drop)?))?;
        let head = x.narrow(0, 0, 45)?;
        let moved = max_diff(
            &x.matmul(&wt)?.narrow(0, 0, 45)?.to_dtype(DType::F32)?,
            &head.matmul(&wt)?.to_dtype(DType::F32)?,
        )?;
        rows.push(json!({"workload": format!("product blocks: {what}"), "dtype": precision.name(), "rows": m, "one_call_s": one, "blocks_s": blocks, "blocks_over_one_call": blocks / one, "one_call_rows_moved_vs_alone": moved}));
    }
    Ok(rows)
}

/// Section 6: the slots `ljepa extract` wrote on the device (`dir/slots_f32`, `dir/slots_bf16`)
/// against its CPU run's (`dir/slots_cpu`), every demo of every task.
fn cli_extract(dir: &Path, failures: &mut Vec<String>) -> Result<Value> {
    let cpu = Manifest::open(&dir.join("slots_cpu"))?;
    let mut rows = vec![];
    for (dtype, bound) in [("f32", 1e-4), ("bf16", 0.999)] {
        let other = Manifest::open(&dir.join(format!("slots_{dtype}")))?;
        ensure!(
            other.tasks.len() == cpu.tasks.len(),
            "slots_{dtype}: {} tasks, the CPU's run {}",
            other.tasks.len(),
            cpu.tasks.len()
        );
        let (mut worst, mut cos_sum, mut demos) = (0f64, 0f64, 0usize);
        for (want, got) in cpu.tasks.iter().zip(&other.tasks) {
            ensure!(
                want.file == got.file,
                "slots_{dtype}: {} where the CPU's run has {}",
                got.file,
                want.file
            );
            for &(demo, _) in &want.frames {
                let a = read_demo(&cpu, want, demo, &Device::Cpu)?.slots;
                let b = read_demo(&other, got, demo, &Device::Cpu)?.slots;
                let (err, cos) =
                    compare(&b, &a).with_context(|| format!("{} demo {demo}", got.file))?;
                (worst, cos_sum, demos) = (worst.max(err), cos_sum + cos, demos + 1);
            }
        }
        ensure!(demos > 0, "slots_cpu: no demos");
        let mean_cos = cos_sum / demos as f64;
        let r =
            json!({"dtype": dtype, "demos": demos, "max_abs_diff": worst, "mean_cos": mean_cos});
        let missed = match dtype {
            "f32" => worst > bound,
            _ => mean_cos < bound,
        };
        if missed {
            failures.push(format!("cli extract: {r}"));
        }
        rows.push(r);
    }
    Ok(Value::Array(rows))
}

fn main() {
    ljepa_kernels::prepare_process();
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let (mut device, mut out, mut reps, mut skip_throughput) = (
        "cuda:0".to_string(),
        PathBuf::from("device_check.json"),
        5usize,
        false,
    );
    let mut root = PathBuf::from(".");
    let mut cli_slots: Option<PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |what: &str| args.next().with_context(|| format!("{what} needs a value"));
        match a.as_str() {
            "--device" => device = value("--device")?,
            "--out" => out = PathBuf::from(value("--out")?),
            "--reps" => reps = value("--reps")?.parse().context("--reps: not a count")?,
            "--skip-throughput" => skip_throughput = true,
            "--root" => root = PathBuf::from(value("--root")?),
            "--cli-slots" => cli_slots = Some(PathBuf::from(value("--cli-slots")?)),
            other => bail!(
                "unknown argument {other} (--device, --out, --reps, --skip-throughput, --root, --cli-slots)"
            ),
        }
    }
    let fixtures = root.join("fixtures");
    ensure!(
        fixtures.is_dir(),
        "{}: no fixtures folder (run from the tree's root, or give --root)",
        fixtures.display()
    );
    let dev = parse_device(&device)?;
    let t0 = Instant::now();
    let mut failures = vec![];
    let parity = fixture_parity(&root, &dev, &mut failures)?;
    eprintln!(
        "parity with the fixtures done ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    let grads = finetune_gradients(&root, &dev, &mut failures)?;
    eprintln!(
        "fine-tuning gradients done ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    let full = full_size_vs_cpu(&dev)?;
    eprintln!(
        "full size against the CPU done ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    let batch = batching(&root, &dev, &mut failures)?;
    eprintln!("batching done ({:.1} s)", t0.elapsed().as_secs_f64());
    let speed = if skip_throughput {
        Value::Null
    } else {
        throughput(&dev, reps)?
    };
    let cli = match &cli_slots {
        Some(dir) => cli_extract(dir, &mut failures)?,
        None => Value::Null,
    };
    let summary = json!({
        "device": device,
        "f32_kernel": Precision::F32.kernel_name(&dev),
        "bf16_kernel": Precision::Bf16.kernel_name(&dev),
        "fixture_parity": parity,
        "finetune_gradients": grads,
        "full_size_vs_cpu": full,
        "batching": batch,
        "throughput": speed,
        "cli_extract": cli,
        "failures": failures,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    let text = serde_json::to_string_pretty(&summary)? + "\n";
    let tmp = out.with_extension("json.tmp");
    std::fs::write(&tmp, &text).with_context(|| format!("{}: cannot write", tmp.display()))?;
    std::fs::rename(&tmp, &out).with_context(|| format!("{}: cannot write", out.display()))?;
    eprintln!(
        "{} written ({:.1} s)",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    if !failures.is_empty() {
        bail!(
            "{} parity bound(s) missed: {}",
            failures.len(),
            failures.join("; ")
        );
    }
    Ok(())
}
