//! VideoSAUR encoder: Rust against the PyTorch reference, stage by stage, on the same weights and
//! inputs (fixtures from tests/reference/make_encoder_fixtures.py; the reference runs in float64).

mod common;

use candle_core::Device;
use common::*;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};

const TOL: f32 = 1e-4;

fn check(size: &str, naming: &str) -> Vec<(String, f32)> {
    let dir = fixture_dir(size, "encoder");
    let model = VideoSaur::load(
        &dir.join(format!("encoder_{naming}.safetensors")),
        &Device::Cpu,
    )
    .unwrap();
    let clip = load(&dir.join("clip.safetensors"));
    let expected = load(&dir.join(format!("expected_{naming}.safetensors")));
    let out = model
        .encode(
            &clip["frames"],
            &clip["noise"],
            EncodeOptions {
                decoder: true,
                keep_backbone_features: true,
                frame_batch: 4,
            },
        )
        .unwrap();
    let stages = [
        ("backbone_features", out.backbone_features.unwrap()),
        ("features", out.features),
        ("slots", out.slots),
        ("predicted_slots", out.predicted_slots),
        ("masks", out.masks),
        ("decoder_masks", out.decoder_masks.unwrap()),
    ];
    let mut errs = vec![];
    for (name, got) in stages {
        let err = max_abs_diff(&got, &expected[name]);
        eprintln!("{size} {naming} {name:18} max abs err {err:.3e}");
        errs.push((name.to_string(), err));
    }
    for (name, err) in &errs {
        assert!(
            *err <= TOL,
            "{size} {naming}: stage {name} differs from PyTorch by {err:e} (> {TOL:e})"
        );
    }
    errs
}

#[test]
fn tiny_hf_layout_matches_pytorch() {
    check("tiny", "hf");
}

#[test]
fn tiny_timm_layout_matches_pytorch() {
    check("tiny", "timm");
}

#[test]
fn full_size_hf_layout_matches_pytorch() {
    check("full", "hf");
}

#[test]
fn full_size_timm_layout_matches_pytorch() {
    check("full", "timm");
}

/// Clips batched together give what each gives alone.
#[test]
fn batched_clips_equal_single_clips() {
    let dir = fixture_dir("tiny", "encoder");
    let model = VideoSaur::load(&dir.join("encoder_hf.safetensors"), &Device::Cpu).unwrap();
    let clip = load(&dir.join("clip.safetensors"));
    let both = model
        .encode(&clip["frames"], &clip["noise"], EncodeOptions::default())
        .unwrap();
    for i in 0..clip["frames"].dim(0).unwrap() {
        let f = clip["frames"].narrow(0, i, 1).unwrap();
        let n = clip["noise"].narrow(0, i, 1).unwrap();
        let one = model
            .encode(
                &f,
                &n,
                EncodeOptions {
                    frame_batch: 1,
                    ..Default::default()
                },
            )
            .unwrap();
        let err = max_abs_diff(&one.slots, &both.slots.narrow(0, i, 1).unwrap());
        assert!(
            err < 1e-5,
            "clip {i}: batched and single encodes differ by {err}"
        );
    }
}
