//! The rgb path of `encode` against torchvision's antialiased bilinear resize + ImageNet
//! normalisation (fixtures from tests/reference/make_encoder_fixtures.py).

mod common;

use candle_core::Device;
use common::*;
use libero_jepa::data::preprocess::preprocess_rgb;

fn check(size: &str, out: usize) {
    let dir = fixture_dir(size, "encoder");
    let f = load(&dir.join("rgb.safetensors"));
    let rgb = &f["rgb"];
    let (t, h, w, _) = rgb.dims4().unwrap();
    let bytes = rgb.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let got = preprocess_rgb(
        &bytes,
        (t, h, w),
        out,
        [0.485, 0.456, 0.406],
        [0.229, 0.224, 0.225],
        &Device::Cpu,
    )
    .unwrap();
    let err = max_abs_diff(&got, &f["frames"]);
    eprintln!("{size}: rgb {h}x{w} -> {out}: max abs err {err:.3e}");
    assert!(
        err < 1e-5,
        "{size}: preprocessing differs from torchvision by {err}"
    );
}

#[test]
fn tiny_downscale_matches_torchvision() {
    check("tiny", 32); // 128 -> 32: antialiasing filter wider than one pixel
}

#[test]
fn full_upscale_matches_torchvision() {
    check("full", 196); // 128 -> 196: the LIBERO case
}
