//! `--dtype` end to end: `encode` and `predict` record the precision (and the kernel) in their
//! output's metadata, bf16 outputs differ from f32 ones (so the flag reaches the products) but
//! stay close, and an unknown dtype is a usage error (exit 2) naming the accepted values.

mod common;

use std::path::Path;

use candle_core::Device;
use common::*;
use libero_jepa::formats::KEY_CONFIG;
use libero_jepa::io::read_header;

fn config_of(path: &Path) -> serde_json::Value {
    let (meta, _) = read_header(path).unwrap();
    serde_json::from_str(&meta[KEY_CONFIG]).unwrap()
}

/// Runs `ljepa <args> --out OUT [--dtype D]` for f32 and bf16; returns the two outputs' paths.
fn both(dir: &Path, args: &[&str]) -> [std::path::PathBuf; 2] {
    ["f32", "bf16"].map(|dt| {
        let out = dir.join(format!("{dt}.safetensors"));
        let mut a = args.to_vec();
        a.extend_from_slice(&["--out", out.to_str().unwrap(), "--dtype", dt]);
        let (ok, _, err) = run_ljepa(&a);
        assert!(ok, "{args:?} --dtype {dt} failed: {err}");
        let cfg = config_of(&out);
        assert_eq!(cfg["dtype"], dt, "{args:?}: metadata {cfg}");
        assert!(cfg["matmul_kernel"].is_string(), "{args:?}: metadata {cfg}");
        out
    })
}

fn close_but_not_equal(paths: &[std::path::PathBuf; 2], tensor: &str) {
    let [a, b] = paths
        .each_ref()
        .map(|p| candle_core::safetensors::load(p, &Device::Cpu).unwrap()[tensor].clone());
    let err = max_abs_diff(&a, &b);
    assert!(
        err > 0.0,
        "{tensor}: bf16 equals f32 bit for bit: the flag did nothing"
    );
    assert!(err < 0.1, "{tensor}: bf16 differs from f32 by {err}");
}

#[test]
fn encode_and_predict_record_the_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let enc = fixture_dir("tiny", "encoder");
    let e = both(
        dir.path(),
        &[
            "encode",
            "--encoder",
            enc.join("encoder_hf.safetensors").to_str().unwrap(),
            "--input",
            enc.join("clip.safetensors").to_str().unwrap(),
        ],
    );
    close_but_not_equal(&e, "slots");

    let pdir = tempfile::tempdir().unwrap();
    let pred = fixture_dir("tiny", "predictor").join("clevrer");
    let p = both(
        pdir.path(),
        &[
            "predict",
            "--predictor",
            pred.join("predictor.safetensors").to_str().unwrap(),
            "--input",
            pred.join("rollout_inputs.safetensors").to_str().unwrap(),
        ],
    );
    close_but_not_equal(&p, "pred");
}

#[test]
fn an_unknown_dtype_is_a_usage_error() {
    let out = std::process::Command::new(ljepa_bin())
        .args([
            "predict",
            "--predictor",
            "p.safetensors",
            "--input",
            "i.safetensors",
            "--out",
            "o.safetensors",
            "--dtype",
            "fp16",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert!(
        err.contains("fp16") && err.contains("bf16"),
        "stderr: {err}"
    );
}
