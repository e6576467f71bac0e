#![allow(dead_code)]
//! Helpers shared by the integration tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

/// `ljepa synth` arguments of a set of demos: `tasks` task files × `demos` demos of `seed`, each
/// 64–88 steps long (the demo encoder's and predictor's training data are made the same way).
pub const fn synth_set<'a>(tasks: &'a str, demos: &'a str, seed: &'a str) -> [&'a str; 10] {
    [
        "--tasks",
        tasks,
        "--demos",
        demos,
        "--seed",
        seed,
        "--min-steps",
        "64",
        "--max-steps",
        "88",
    ]
}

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

/// The `ljepa` binary for a test that crashes it at a crash point (`LJEPA_CRASH_AT`,
/// `LJEPA_CRASH_LOG`): the one this test build made, which has them when the build has the
/// `crash-points` feature — every test build, through Cargo.toml's dev-dependency on the package
/// itself. Fails, saying so, when the feature is off (the product's binary has no crash points).
pub fn crash_points_bin() -> PathBuf {
    if !cfg!(feature = "crash-points") {
        panic!(
        "this test crashes ljepa at its crash points, which only a build with the `crash-points` \
         feature has: Cargo.toml's dev-dependency of libero-jepa on itself turns it on for every \
         test build (`cargo test --release`, `just test`); run `cargo test --release --features \
         crash-points` if it was removed"
        );
    }
    ljepa_bin()
}

/// Runs the project's Python script `script` (a path under the project root, e.g.
/// `tests/reference/check_report_numpy.py`) with `args` in the set-up's virtual environment and returns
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

/// A folder for data that one test binary makes once and shares among its tests (held in a
/// static). A `TempDir` in a static is never dropped, so its folder would outlive every run: each
/// full test run once left 1.1 GB behind in the system's temporary folder this way. This folder
/// is instead under cargo's scratch space for tests (`target/tmp`), named after the binary without
/// its build hash and emptied when first asked for, so that runs reuse the space.
pub fn shared_test_dir(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let stem = exe.file_stem().unwrap().to_string_lossy().into_owned();
    let binary = stem.rsplit_once('-').map_or(stem.as_str(), |(b, _)| b);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{binary}-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create the shared test folder");
    dir
}

/// Tiny slots made once per test binary (in its `shared_test_dir`) and shared by its tests:
/// `cell` is the binary's own static. The synthetic LIBERO files they came from are removed once
/// extracted (they hold uncompressed frames, 100–460 MB per binary; these tests read only slots).
pub fn tiny_slots_once(
    cell: &'static std::sync::OnceLock<PathBuf>,
    synth_args: &[&str],
) -> &'static Path {
    cell.get_or_init(|| {
        let base = shared_test_dir("tiny-slots");
        let slots = synth_and_extract_tiny(&base, synth_args);
        std::fs::remove_dir_all(base.join("data")).expect("remove the synthetic files");
        slots
    })
}

/// `ljepa synth` then `ljepa extract` with the tiny encoder into `base/{data,slots}`; returns the
/// slots folder. `synth_args` are the synth options (tasks, demos, lengths, seed).
pub fn synth_and_extract_tiny(base: &Path, synth_args: &[&str]) -> PathBuf {
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    synth_and_extract(base, synth_args, &enc)
}

/// As [`synth_and_extract_tiny`] with the encoder `enc`.
pub fn synth_and_extract(base: &Path, synth_args: &[&str], enc: &Path) -> PathBuf {
    let (data, slots) = (base.join("data"), base.join("slots"));
    let mut args = vec!["synth", "--out", data.to_str().unwrap()];
    args.extend_from_slice(synth_args);
    let (ok, _, err) = run_ljepa(&args);
    assert!(ok, "synth failed: {err}");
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
