//! `ljepa finetune` is resumable from every moment: the run is crashed (abort, no clean-up, as
//! under kill -9) at every point where it makes progress durable — before and after each atomic
//! rename, between the two halves of a metrics or evaluation line, after each line — then resumed
//! with `--resume`, and the run folder must end byte for byte as an uninterrupted run's
//! (checkpoint, metrics.jsonl, eval.jsonl, config.json, the plot), with nothing else left in it.
//! Also: a resume with other options is refused, a finished run resumed is a no-op, a damaged
//! checkpoint is refused naming the file.

mod common;

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::*;

fn slots() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    tiny_slots_once(
        &DIR,
        &[
            "--tasks",
            "2",
            "--demos",
            "6",
            "--min-steps",
            "64",
            "--max-steps",
            "88",
        ],
    )
}

/// v6e with inverse dynamics and dropout, so every kind of draw is crossed by a crash.
fn args(out: &Path, extra: &[&str]) -> Vec<String> {
    let init = root().join("fixtures/finetune/tiny/predictor.safetensors");
    let mut a: Vec<String> = [
        "finetune",
        "--init",
        init.to_str().unwrap(),
        "--slots",
        slots().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--preset",
        "v6e",
        "--mask",
        "1",
        "--inverse-dynamics",
        "0.05",
        "--inv-hidden",
        "8",
        "--steps",
        "12",
        "--batch",
        "8",
        "--seed",
        "3",
        "--eval-every",
        "4",
        "--eval-horizon",
        "5",
        "--eval-trajectories",
        "2",
        "--keep-every",
        "4",
        "--no-progress",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn run(args: &[String], env: &[(&str, &str)]) -> std::process::Output {
    let mut c = Command::new(ljepa_bin());
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run ljepa")
}

/// Every file of a folder, by name, with its bytes.
fn folder(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

#[test]
fn crashed_at_every_durable_point_then_resumed_ends_byte_identical() {
    crash_points_bin();
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full");
    let log = dir.path().join("points.log");
    let o = run(
        &args(&full, &[]),
        &[("LJEPA_CRASH_LOG", log.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = folder(&full);
    assert_eq!(
        want.keys().collect::<Vec<_>>(),
        [
            "checkpoint-step-00000004.safetensors",
            "checkpoint-step-00000008.safetensors",
            "checkpoint-step-00000012.safetensors",
            "checkpoint.safetensors",
            "config.json",
            "delta_vs_step.png",
            "eval.jsonl",
            "metrics.jsonl"
        ]
    );
    // --keep-every 4: the kept checkpoints are training checkpoints of their steps, and the last
    // is the final checkpoint itself
    assert!(want["checkpoint-step-00000012.safetensors"] == want["checkpoint.safetensors"]);
    for step in [4u64, 8] {
        let p = full.join(format!("checkpoint-step-{step:08}.safetensors"));
        let (meta, _) = libero_jepa::io::read_header(&p).unwrap();
        let train: serde_json::Value = serde_json::from_str(&meta["ljepa.train"]).unwrap();
        assert_eq!(train["step"], step, "{}", p.display());
    }
    let points: Vec<String> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    // 12 steps, evaluations at 0, 4, 8, 12: each step's metrics line in two halves, three
    // checkpoints, the run's files created atomically
    for kind in [
        "write:checkpoint.safetensors#3",
        "torn-line:metrics.jsonl#12",
        "line:eval.jsonl#4",
    ] {
        assert!(
            points.iter().any(|p| p == kind),
            "{kind} not among {points:?}"
        );
    }
    for (i, point) in points.iter().enumerate() {
        let out = dir.path().join(format!("crash{i}"));
        let o = run(&args(&out, &[]), &[("LJEPA_CRASH_AT", point)]);
        assert_eq!(
            o.status.signal(),
            Some(6),
            "{point}: the run did not crash there"
        );
        let o = run(&args(&out, &["--resume"]), &[]);
        assert!(
            o.status.success(),
            "{point}: the resume failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let got = folder(&out);
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{point}: the run folder holds other files"
        );
        for (name, bytes) in &want {
            assert!(
                got[name] == *bytes,
                "{point}: {name} differs from the uninterrupted run's"
            );
        }
        std::fs::remove_dir_all(&out).unwrap();
    }
    // the comparison can fail: another seed ends elsewhere
    let other = dir.path().join("other");
    let mut a = args(&other, &[]);
    let i = a.iter().position(|s| s == "--seed").unwrap();
    a[i + 1] = "4".into();
    assert!(run(&a, &[]).status.success());
    assert!(folder(&other)["checkpoint.safetensors"] != want["checkpoint.safetensors"]);
}

#[test]
fn resume_refuses_other_options_and_is_a_no_op_when_done() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    assert!(run(&args(&out, &[]), &[]).status.success());
    let ck = out.join("checkpoint.safetensors");
    let before = folder(&out);
    let err = |o: std::process::Output| {
        assert_eq!(o.status.code(), Some(1));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    // without --resume an existing run is not overwritten
    let e = err(run(&args(&out, &[]), &[]));
    assert!(
        e.contains("--resume") && e.contains(&ck.display().to_string()),
        "{e}"
    );
    // other training options: refused, naming the file
    let e = err(run(&args(&out, &["--resume", "--lr", "0.1"]), &[]));
    assert!(
        e.contains(&ck.display().to_string()) && e.contains("training options"),
        "{e}"
    );
    let e = err(run(&args(&out, &["--resume", "--clip", "2.0"]), &[]));
    assert!(e.contains(&ck.display().to_string()), "{e}");
    // a finished run resumed: nothing changes
    assert!(run(&args(&out, &["--resume"]), &[]).status.success());
    assert!(
        folder(&out) == before,
        "a finished run changed when resumed"
    );
    // a damaged checkpoint: refused, naming the file
    let bytes = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(run(&args(&out, &["--resume"]), &[]));
    assert!(e.contains(&ck.display().to_string()), "{e}");
}
