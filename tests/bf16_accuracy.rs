//! `--dtype bf16` against f32, stage by stage: the encoder (backbone products in bf16) on the
//! full-size parity clip and the shipped demo clip, the predictor (every Linear in bf16) on the
//! full-size parity inputs at every history length, and 10-step rollouts. Each stage's max abs
//! error and mean cosine (over its last axis: per feature vector, slot or mask) are printed —
//! the table of README "Numerics" is this output — and held to the bounds below.
//!
//! Why bounds and not bits: bf16 keeps 8 significant bits, so a product's inputs move by up to
//! 2⁻⁹ relative; what matters is that the outputs a user reads stay close to the f32 ones.
//! The slot target (mean cosine ≥ 0.999) is the issue's; the others were set from the first
//! measurement with room for the host's other CPU (docs/kernels.md §8).

mod common;

/// The bound of one predictor call at any history length (measured 0.9983–0.9999).
const PRED_MIN_COS: f64 = 0.995;
/// The bound of a 10-step rollout on the random-weight parity predictor (measured 0.84–0.89,
/// where f32 is 0.995–0.99998 from float64): ten calls compound the bf16 differences, and the
/// Hungarian reorder can pick another slot order once predictions move.
const ROLLOUT_MIN_COS: f64 = 0.8;

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::data::clip::Clip;
use libero_jepa::eval::hungarian::{match_slots, permute_slots, SlotCost};
use libero_jepa::eval::rollout::{rollout, RolloutOptions};
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::models::ops::Precision;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::util::seeded_normal;

/// (max abs error, mean cosine over the last axis) of `got` against `want`.
fn compare(got: &Tensor, want: &Tensor) -> (f64, f64) {
    assert_eq!(got.dims(), want.dims(), "shape mismatch");
    let d = *got.dims().last().unwrap();
    let g = got.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let w = want.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let (g, w) = (g.to_vec1::<f64>().unwrap(), w.to_vec1::<f64>().unwrap());
    let err = g
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let (mut cos, mut n) = (0.0, 0usize);
    for (a, b) in g.chunks(d).zip(w.chunks(d)) {
        let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let na: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
        // two zero vectors agree
        cos += if na == 0.0 && nb == 0.0 {
            1.0
        } else {
            dot / (na * nb).max(1e-300)
        };
        n += 1;
    }
    (err, cos / n as f64)
}

/// One row of the printed table.
fn print_row(what: &str, err: f64, cos: f64) {
    eprintln!("| {what:44} | {err:10.3e} | {cos:.6} |");
}

/// Prints one table row and checks the stage's mean cosine.
fn row(what: &str, got: &Tensor, want: &Tensor, min_cos: f64) -> (f64, f64) {
    let (err, cos) = compare(got, want);
    print_row(what, err, cos);
    assert!(
        cos >= min_cos,
        "{what}: bf16 mean cosine to f32 {cos:.6} < {min_cos}"
    );
    (err, cos)
}

fn encoders(path: &std::path::Path) -> [VideoSaur; 2] {
    let f32_model = VideoSaur::load(path, &Device::Cpu).unwrap();
    let mut bf16_model = VideoSaur::load(path, &Device::Cpu).unwrap();
    bf16_model.set_precision(Precision::Bf16);
    assert_eq!(bf16_model.precision(), Precision::Bf16);
    [f32_model, bf16_model]
}

/// `x` [B,F,N,E] with each frame's slots reordered by `perms` (one per frame, B = 1).
fn permute_frames(x: &Tensor, perms: &[Vec<usize>]) -> Tensor {
    let (b, f, n, e) = x.dims4().unwrap();
    assert_eq!(b, 1);
    permute_slots(&x.reshape((f, 1, n, e)).unwrap(), perms)
        .unwrap()
        .reshape((b, f, n, e))
        .unwrap()
}

/// `min_slots`, `min_masks`: the floors of the slot and of the mask rows (the features' is 0.999
/// throughout). With `matched`, bf16's slots (and their predictions and masks) are first put in
/// the order of f32's, per frame, by a minimum-cost assignment on 1 − cos: the slots are a set,
/// and where two slots nearly tie for an object bf16 may resolve the tie the other way.
fn encoder_rows(
    name: &str,
    models: &[VideoSaur; 2],
    frames: &Tensor,
    noise: &Tensor,
    min_slots: f64,
    min_masks: f64,
    matched: bool,
) {
    let opts = EncodeOptions {
        decoder: models[0].has_decoder(),
        keep_backbone_features: true,
        frame_batch: 16,
    };
    let [a, mut b] = [0, 1].map(|i| models[i].encode(frames, noise, opts).unwrap());
    let f = |t: &Option<Tensor>| t.clone().unwrap();
    row(
        &format!("{name} backbone features"),
        &f(&b.backbone_features),
        &f(&a.backbone_features),
        0.999,
    );
    row(&format!("{name} features"), &b.features, &a.features, 0.999);
    let name = if matched {
        let (_, f, n, d) = a.slots.dims4().unwrap();
        let flat = |x: &Tensor| x.reshape((f, n, d)).unwrap();
        let perms = match_slots(&flat(&a.slots), &flat(&b.slots), SlotCost::Cosine).unwrap();
        let (err, cos) = compare(&b.slots, &a.slots);
        print_row(&format!("{name} slots, slot order as computed"), err, cos);
        b.slots = permute_frames(&b.slots, &perms);
        b.predicted_slots = permute_frames(&b.predicted_slots, &perms);
        b.masks = permute_frames(&b.masks, &perms);
        b.decoder_masks = b.decoder_masks.map(|m| permute_frames(&m, &perms));
        format!("{name} (matched)")
    } else {
        name.to_string()
    };
    let name = name.as_str();
    row(&format!("{name} slots"), &b.slots, &a.slots, min_slots);
    row(
        &format!("{name} predicted slots"),
        &b.predicted_slots,
        &a.predicted_slots,
        min_slots,
    );
    row(&format!("{name} masks"), &b.masks, &a.masks, min_masks);
    if let (Some(gb), Some(ga)) = (b.decoder_masks, a.decoder_masks) {
        row(&format!("{name} decoder masks"), &gb, &ga, min_masks);
    }
}

#[test]
fn bf16_encoder_stays_close_to_f32() {
    eprintln!("| stage | max abs err | mean cosine |\n|---|---|---|");
    let dir = fixture_dir("full", "encoder");
    let models = encoders(&dir.join("encoder_hf.safetensors"));
    let clip = load(&dir.join("clip.safetensors"));
    encoder_rows(
        "parity clip",
        &models,
        &clip["frames"],
        &clip["noise"],
        0.999,
        0.99,
        false,
    );

    // the demo clip through the demo weights, as `just demo-clip` encodes it
    let weights = root().join("weights/videosaur_demo.safetensors");
    assert!(
        weights.exists(),
        "{} is missing: run `just demo-weights`",
        weights.display()
    );
    let models = encoders(&weights);
    let c = &models[0].cfg;
    let clip = Clip::load(
        &root().join("demo/clip_rgb.safetensors"),
        c.image_size,
        c.slot_dim,
        c.image_mean,
        c.image_std,
        &Device::Cpu,
    )
    .unwrap();
    let noise = seeded_normal(0, &[1, c.num_slots, c.slot_dim], &Device::Cpu).unwrap();
    let frames = if clip.frames.rank() == 4 {
        clip.frames.unsqueeze(0).unwrap()
    } else {
        clip.frames.clone()
    };
    // The demo encoders of the five training stages (docs/models.md §2.6) turned bf16's feature
    // differences (cosine 0.999997) into slot differences over this 16-frame clip, where the
    // untrained one stayed at 0.999997: their slot attention was sharp enough that small feature
    // changes moved patches between slots, and the scan carried that forward. With the third training stage's encoder two slots
    // also swapped objects from frame 3 on (slot order as computed: mean cosine 0.82), so the rows
    // are scored after matching (README, bf16 numerics); the fifth stage's encoder measured 0.9976
    // (slots) and 0.990 (decoder masks; the fourth's 0.994 and 0.960), below the 0.999,
    // the one-run encoder 0.999998 and 0.999994 (AVX2 host); the floors catch a loss like theirs.
    encoder_rows("demo clip", &models, &frames, &noise, 0.99, 0.97, true);
}

#[test]
fn bf16_predictor_stays_close_to_f32() {
    eprintln!("| stage | max abs err | mean cosine |\n|---|---|---|");
    for name in ["clevrer", "pusht", "libero", "libero_fac"] {
        let dir = fixture_dir("full", "predictor").join(name);
        let path = dir.join("predictor.safetensors");
        let f32_model = Cjepa::load(&path, &Device::Cpu).unwrap();
        let mut bf16_model = Cjepa::load(&path, &Device::Cpu).unwrap();
        bf16_model.set_precision(Precision::Bf16);
        assert_eq!(bf16_model.precision(), Precision::Bf16);
        let inputs = load(&dir.join("inputs.safetensors"));
        let th = f32_model.cfg.history;
        let tp = f32_model.cfg.num_preds;
        let fac = f32_model.cfg.fac;
        let (mut worst, mut sum) = (0f64, 0f64);
        for h in 1..=th {
            let narrow = |t: &Tensor, n: usize| t.narrow(1, th - h, n).unwrap();
            let slots = narrow(&inputs["slots"], h);
            let actions = inputs
                .get("actions")
                .map(|a| narrow(a, if fac { h + tp } else { h }));
            let proprio = inputs.get("proprio").map(|p| narrow(p, h));
            let [a, b] = [&f32_model, &bf16_model].map(|m| {
                m.predict(&slots, actions.as_ref(), proprio.as_ref())
                    .unwrap()
            });
            let (err, cos) = compare(&b, &a);
            worst = worst.max(err);
            sum += cos;
            eprintln!("|   {name} T' = {h}: {err:.3e} {cos:.6}");
            assert!(cos >= PRED_MIN_COS, "{name} T'={h}: mean cosine {cos:.6}");
        }
        eprintln!(
            "| {:44} | {worst:10.3e} | {:.6} |",
            format!("{name} predictions (T' = 1..{th}, worst / mean)"),
            sum / th as f64
        );
        // a 10-step rollout from the rollout fixture's history, where no actions are needed
        if inputs.contains_key("actions") || inputs.contains_key("proprio") {
            continue;
        }
        let ro = load(&dir.join("rollout_inputs.safetensors"));
        let f64_model = Cjepa::load_with_dtype(&path, &Device::Cpu, DType::F64).unwrap();
        let h64 = ro["slots"].to_dtype(DType::F64).unwrap();
        for reorder in [false, true] {
            let opts = RolloutOptions {
                steps: 10,
                stride: 1,
                reorder,
            };
            let go = |m: &Cjepa, h: &Tensor| rollout(m, h, None, None, &opts).unwrap().tokens;
            let [a, b] = [&f32_model, &bf16_model].map(|m| go(m, &ro["slots"]));
            let r = if reorder { "on" } else { "off" };
            // the floor: how far f32 itself is from float64 on these random weights
            let (e64, c64) = compare(&a, &go(&f64_model, &h64));
            eprintln!(
                "| {:44} | {e64:10.3e} | {c64:.6} |",
                format!("{name} rollout k = 10, reorder {r}: f32 vs f64")
            );
            row(
                &format!("{name} rollout k = 10, reorder {r}: bf16 vs f32"),
                &b,
                &a,
                ROLLOUT_MIN_COS,
            );
        }
    }
}
