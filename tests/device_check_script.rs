//! `scripts/device-check.sh` on the CPU with the CPU build of `examples/device_check.rs` (what a
//! GPU machine runs with the CUDA build): it exits 0 and writes its summary with every parity
//! bound met; the program reads the fixtures under the tree it is run in (`--root`), not under
//! the path it was built at, which a carried binary would not find. With `LJEPA_KERNELS=candle`
//! the same checks run candle's own ops on the CPU — the ops a GPU runs — and meet the same
//! bounds against the PyTorch fixtures. The batching section holds both routes to exactly 0:
//! our kernels, and candle's matmul in blocks of one shape.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::*;

fn device_check_bin() -> PathBuf {
    // cargo test builds the examples beside the binaries
    let bin = ljepa_bin();
    let dir = bin.parent().expect("binary folder");
    dir.join("examples").join("device_check")
}

#[test]
fn the_device_check_script_passes_on_the_cpu() {
    let bin = device_check_bin();
    assert!(bin.exists(), "{}: not built", bin.display());
    let out = tempfile::tempdir().unwrap();
    let run = Command::new("bash")
        .arg(root().join("scripts/device-check.sh"))
        .env("DEVICE", "cpu")
        .env("DEVICE_CHECK_BIN", &bin)
        .env("LJEPA_BIN", ljepa_bin())
        .env("SKIP_THROUGHPUT", "1")
        .env("OUT", out.path())
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    let log =
        String::from_utf8_lossy(&run.stderr).into_owned() + &String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{log}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("device_check.json")).unwrap())
            .unwrap();
    assert_eq!(summary["device"], "cpu");
    assert_eq!(
        summary["failures"].as_array().unwrap().len(),
        0,
        "{summary}"
    );
    // every committed fixture model in both precisions, and the full-size models
    let parity = summary["fixture_parity"].as_array().unwrap();
    for model in [
        "encoder tiny hf",
        "encoder tiny timm",
        "predictor tiny libero",
    ] {
        for dtype in ["f32", "bf16"] {
            assert!(
                parity
                    .iter()
                    .any(|r| r["model"] == model && r["dtype"] == dtype),
                "{model} {dtype} missing: {summary}"
            );
        }
    }
    assert!(!summary["full_size_vs_cpu"].as_array().unwrap().is_empty());
    // batching on our kernels: every comparison made, in both precisions, and exactly 0 (a
    // difference would also be in `failures`)
    let batching = summary["batching"].as_array().unwrap();
    assert_eq!(batching.len(), 12, "{summary}");
    for r in batching {
        assert_eq!(r["max_abs_diff"].as_f64(), Some(0.0), "{r}");
    }
    assert!(out.path().join("device_check.log").exists());
    // the CLI run: extraction on the "device" (the CPU here) in f32 is the CPU's own, bit for
    // bit; bf16 within its bound (a miss would be in `failures`)
    let cli = summary["cli_extract"]
        .as_array()
        .expect("cli_extract section");
    assert_eq!(cli.len(), 2, "{summary}");
    assert_eq!(cli[0]["dtype"], "f32");
    assert_eq!(cli[0]["max_abs_diff"].as_f64(), Some(0.0), "{summary}");
    assert_eq!(cli[0]["demos"], 2);
    assert!(cli[1]["mean_cos"].as_f64().unwrap() > 0.999, "{summary}");
    assert!(out.path().join("cli.log").exists());
}

#[test]
fn the_device_check_reads_the_fixtures_of_the_tree_it_runs_in() {
    let empty = tempfile::tempdir().unwrap();
    let run = Command::new(device_check_bin())
        .args(["--device", "cpu", "--skip-throughput", "--root"])
        .arg(empty.path())
        .arg("--out")
        .arg(empty.path().join("x.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{err}");
    assert!(err.contains("no fixtures folder"), "{err}");
    assert!(!empty.path().join("x.json").exists());
}

#[test]
fn candles_ops_the_gpus_path_meet_the_fixtures_bounds_on_the_cpu() {
    let out = tempfile::tempdir().unwrap();
    let json = out.path().join("candle.json");
    let run = Command::new(device_check_bin())
        .args(["--device", "cpu", "--skip-throughput", "--root"])
        .arg(root())
        .arg("--out")
        .arg(&json)
        .env("LJEPA_KERNELS", "candle")
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    // the summary says which path ran: candle's matmul in both precisions, none of our kernels
    assert_eq!(
        summary["f32_kernel"], "candle-cpu-f32-blocks512x16",
        "{summary}"
    );
    assert_eq!(
        summary["bf16_kernel"], "candle-cpu-bf16-blocks512x16",
        "{summary}"
    );
    assert_eq!(
        summary["failures"].as_array().unwrap().len(),
        0,
        "{summary}"
    );
    let parity = summary["fixture_parity"].as_array().unwrap();
    let bf16_cos = parity
        .iter()
        .filter(|r| r["dtype"] == "bf16")
        .map(|r| r["mean_cos"].as_f64().unwrap())
        .fold(1.0f64, f64::min);
    assert!(parity.iter().any(|r| r["dtype"] == "bf16"), "{summary}");
    assert!(
        bf16_cos > 0.999,
        "bf16 through candle's ops: mean cosine {bf16_cos}"
    );
    // fine-tuning's backward through candle's ops: 6 loss configurations × dropout off / on ×
    // f32 / bf16, every one within its bound (a miss would be in `failures`)
    let grads = summary["finetune_gradients"].as_array().unwrap();
    assert_eq!(grads.len(), 24, "{summary}");
    assert!(
        grads.iter().all(|r| r["gradients"].as_u64() > Some(10)),
        "{summary}"
    );
    // batching off our kernels: candle's matmul picks its kernels by shape, as cuBLAS does, so
    // its products run in blocks of one shape (ops::fixed_shape) and are held to exactly 0 too
    let batching = summary["batching"].as_array().unwrap();
    assert_eq!(batching.len(), 12, "{summary}");
    for r in batching {
        assert_eq!(r["max_abs_diff"].as_f64(), Some(0.0), "{r}");
    }
}
