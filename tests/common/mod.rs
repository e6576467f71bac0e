#![allow(dead_code)]
//! Helpers shared by the integration tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Tiny fixtures are committed; full-size ones are made by `just fixtures` (too large for git).
pub fn fixture_dir(size: &str, what: &str) -> PathBuf {
    let dir = match size {
        "tiny" => root().join("fixtures").join(what).join("tiny"),
        _ => root().join("fixtures").join("full").join(what),
    };
    assert!(
        dir.is_dir(),
        "fixture folder {} is missing: run `just fixtures` (needs the .venv of the README's set-up)",
        dir.display()
    );
    dir
}

pub fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

pub fn ljepa_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ljepa"))
}

pub fn python() -> PathBuf {
    let p = root().join(".venv/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run the README's set-up first",
        p.display()
    );
    p
}

/// Runs the ljepa binary; returns (success, stdout, stderr).
pub fn run_ljepa(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(ljepa_bin())
        .args(args)
        .output()
        .expect("run ljepa");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
