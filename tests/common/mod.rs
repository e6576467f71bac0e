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

/// Runs the project's Python script `script` (a path under the project root, e.g.
/// `export/check_report_numpy.py`) with `args` in the set-up's virtual environment and returns
/// what it printed and its status.
#[allow(dead_code)] // not every test file runs a script
pub fn run_script<S: AsRef<std::ffi::OsStr>>(
    script: &str,
    args: impl IntoIterator<Item = S>,
) -> std::process::Output {
    std::process::Command::new(python())
        .arg(root().join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{script}: {e}"))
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

/// Tiny slots made once per test binary (in a folder that outlives the tests) and shared by its
/// tests: `cell` is the binary's own static.
pub fn tiny_slots_once(
    cell: &'static std::sync::OnceLock<PathBuf>,
    synth_args: &[&str],
) -> &'static Path {
    cell.get_or_init(|| {
        let root = tempfile::tempdir().unwrap().keep();
        synth_and_extract_tiny(&root, synth_args)
    })
}

/// `ljepa synth` then `ljepa extract` with the tiny encoder into `base/{data,slots}`; returns the
/// slots folder. `synth_args` are the synth options (tasks, demos, lengths, seed).
pub fn synth_and_extract_tiny(base: &Path, synth_args: &[&str]) -> PathBuf {
    let (data, slots) = (base.join("data"), base.join("slots"));
    let mut args = vec!["synth", "--out", data.to_str().unwrap()];
    args.extend_from_slice(synth_args);
    let (ok, _, err) = run_ljepa(&args);
    assert!(ok, "synth failed: {err}");
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let (ok, _, err) = run_ljepa(&[
        "extract",
        "--encoder",
        enc.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        slots.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(ok, "extract failed: {err}");
    slots
}
