//! `ljepa report` on synthetic LIBERO data encoded with the tiny encoder: its numbers against an
//! independent NumPy/SciPy computation, byte-identical JSON for the same inputs and seed, plots,
//! and the rejections of inputs that do not fit.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::*;

/// synth → extract (tiny encoder) once for all tests of this file.
fn slots_dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = shared_test_dir("slots");
        synth_and_extract_tiny(
            &base,
            &[
                "--tasks",
                "2",
                "--demos",
                "12",
                "--min-steps",
                "60",
                "--max-steps",
                "72",
                "--seed",
                "3",
            ],
        )
    })
}

fn predictor(name: &str) -> String {
    fixture_dir("tiny", "report")
        .join(format!("{name}.safetensors"))
        .display()
        .to_string()
}

fn report(out: &Path, seed: &str, extra: &[&str]) -> (bool, String, String) {
    let main = predictor("predictor");
    let mut args = vec![
        "report",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--predictor",
        &main,
        "--horizons",
        "1,3,5",
        "--trajectories",
        "20",
        "--bootstrap",
        "200",
        "--seed",
        seed,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_ljepa(&args)
}

#[test]
fn numbers_match_numpy_and_json_is_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let lin = predictor("predictor_linear");
    let (ok, stdout, err) = report(&a, "5", &["--predictor", &lin, "--dump-rollouts"]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("| predictor | 100 |") && stdout.contains("| predictor_linear | 200 |"),
        "Table 1 rows with steps: {stdout}"
    );
    for f in [
        "report.json",
        "report.md",
        "delta_vs_horizon.png",
        "delta_vs_step.png",
        "rollouts.safetensors",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let out = run_script("tests/reference/check_report_numpy.py", [&a]);
    let text = String::from_utf8_lossy(&out.stdout);
    eprintln!("{text}");
    assert!(
        out.status.success(),
        "NumPy disagrees: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // same inputs and seed -> byte-identical JSON (without the dump, which is not part of the JSON)
    let (ok, _, err) = report(&b, "5", &["--predictor", &lin]);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read(a.join("report.json")).unwrap(),
        std::fs::read(b.join("report.json")).unwrap()
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["config"]["seed"], 5);
    assert_eq!(json["checkpoints"][0]["sha256"].as_str().unwrap().len(), 64);
    assert!(json["inputs"]["manifest_sha256"].as_str().unwrap().len() == 64);
    // another seed draws other random actions: the report changes
    let c = dir.path().join("c");
    assert!(report(&c, "6", &["--predictor", &lin]).0);
    assert_ne!(
        std::fs::read(a.join("report.json")).unwrap(),
        std::fs::read(c.join("report.json")).unwrap()
    );
}

#[test]
fn slots_of_another_encoder_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    let p = predictor("predictor_d32");
    let (ok, _, err) = run_ljepa(&[
        "report",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--predictor",
        &p,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("predictor_d32.safetensors")
            && err.contains("slots of 32")
            && err.contains("slots of 16"),
        "{err}"
    );
    assert!(!out.join("report.json").exists());
}

#[test]
fn token_layout_mismatch_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = predictor("predictor_block5");
    let (ok, _, err) = run_ljepa(&[
        "report",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--predictor",
        &p,
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("predictor_block5.safetensors")
            && err.contains("35 values")
            && err.contains("have 28"),
        "{err}"
    );
}

#[test]
fn missing_statistics_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    // a copy of the slots folder whose manifest lost its statistics
    let copy = dir.path().join("slots");
    std::fs::create_dir_all(&copy).unwrap();
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(slots_dir().join("manifest.json")).unwrap()).unwrap();
    let mut m2 = m.clone();
    m2.as_object_mut().unwrap().remove("stats");
    std::fs::write(copy.join("manifest.json"), serde_json::to_vec(&m2).unwrap()).unwrap();
    let p = predictor("predictor");
    let (ok, _, err) = run_ljepa(&[
        "report",
        "--slots",
        copy.to_str().unwrap(),
        "--predictor",
        &p,
        "--out",
        dir.path().join("r").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("manifest.json") && err.contains("statistics"),
        "{err}"
    );
    let (ok, _, err) = run_ljepa(&[
        "report",
        "--slots",
        dir.path().join("nowhere").to_str().unwrap(),
        "--predictor",
        &p,
        "--out",
        dir.path().join("r").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("nowhere") && err.contains("manifest"),
        "{err}"
    );
}

/// `ljepa rollout` with the report's settings gives exactly the report's GT rollouts.
#[test]
fn rollout_command_agrees_with_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let rep = dir.path().join("rep");
    assert!(report(&rep, "5", &["--dump-rollouts"]).0);
    let out = dir.path().join("gt.safetensors");
    let p = predictor("predictor");
    let (ok, _, err) = run_ljepa(&[
        "rollout",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--predictor",
        &p,
        "--predict-frames",
        "5",
        "--trajectories",
        "20",
        "--seed",
        "5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (got, dump) = (load(&out), load(&rep.join("rollouts.safetensors")));
    assert_eq!(max_abs_diff(&got["pred"], &dump["predictor/gt"]), 0.0);
    assert_eq!(max_abs_diff(&got["targets"], &dump["targets"]), 0.0);
    let (meta, _) = libero_jepa::io::read_header(&out).unwrap();
    assert_eq!(meta["ljepa.kind"], "rollout");
}

/// `--zero-mode normalised` zeroes the actions in normalised space (the mean action) instead of
/// raw zeros: the GT column stays, the Zero column moves, and the choice is recorded.
#[test]
fn zero_mode_is_an_option_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("raw"), dir.path().join("normalised"));
    let (ok, _, err) = report(&a, "1", &["--no-progress"]);
    assert!(ok, "{err}");
    let (ok, _, err) = report(&b, "1", &["--no-progress", "--zero-mode", "normalised"]);
    assert!(ok, "{err}");
    let read = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("report.json")).unwrap()).unwrap()
    };
    let (ja, jb) = (read(&a), read(&b));
    assert_eq!(ja["config"]["zero_mode"], "raw");
    assert_eq!(jb["config"]["zero_mode"], "normalised");
    let est = |j: &serde_json::Value, key: &str| {
        j["results"][0]["estimates"][key]["mean"].as_f64().unwrap()
    };
    assert_eq!(est(&ja, "gt"), est(&jb, "gt"));
    assert_ne!(est(&ja, "zero"), est(&jb, "zero"));
}

/// The public code's rollout defaults: a stride of T_p (every predicted frame of a call is
/// appended) and conditions that replace every action token of the window, the history's too;
/// `--stride 1` and `--keep-history-actions` give the other behaviours, and each is recorded.
#[test]
fn defaults_follow_the_public_rollout_and_are_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let read = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("report.json")).unwrap()).unwrap()
    };
    let est = |j: &serde_json::Value, key: &str| {
        j["results"][2]["estimates"][key]["mean"].as_f64().unwrap()
    };
    let run = |name: &str, extra: &[&str]| -> serde_json::Value {
        let out = dir.path().join(name);
        let mut args = vec!["--no-progress"];
        args.extend_from_slice(extra);
        let (ok, _, err) = report(&out, "2", &args);
        assert!(ok, "{err}");
        read(&out)
    };
    let default = run("default", &[]);
    let t_p = {
        let f = libero_jepa::io::LjepaFile::open(
            Path::new(&predictor("predictor")),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let c: libero_jepa::models::cjepa::CjepaConfig = f.parse_config().unwrap();
        c.num_preds
    };
    assert!(t_p >= 2, "the fixture's T_p must exceed 1 for this test");
    assert_eq!(default["config"]["stride"], "t_p");
    assert_eq!(default["checkpoints"][0]["stride"], t_p);
    assert_eq!(default["config"]["history_actions"], "replace");
    // stride 1: other numbers at k = 5 (GT included: the rollout itself changes)
    let s1 = run("stride1", &["--stride", "1"]);
    assert_eq!(s1["config"]["stride"], 1);
    assert_ne!(est(&default, "gt"), est(&s1, "gt"));
    // keeping the history's actions: GT is the same rollout, the conditions are not
    let keep = run("keep", &["--keep-history-actions"]);
    assert_eq!(keep["config"]["history_actions"], "keep");
    assert_eq!(est(&default, "gt"), est(&keep, "gt"));
    assert_ne!(est(&default, "zero"), est(&keep, "zero"));
}

/// `demo/analyse_persistence.py` on the report's own dump: its "all" columns are the report's
/// persistence and GT means, and each still/moving split averages back to them.
#[test]
fn persistence_split_agrees_with_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let rep = dir.path().join("rep");
    let (ok, _, err) = report(&rep, "5", &["--dump-rollouts"]);
    assert!(ok, "{err}");
    let analyse = |args: &[&str]| {
        let rollouts = rep.join("rollouts.safetensors");
        let rollouts = rollouts.as_os_str();
        run_script(
            "demo/analyse_persistence.py",
            std::iter::once(rollouts).chain(args.iter().map(std::ffi::OsStr::new)),
        )
    };
    let split = rep.join("split.md");
    let out = analyse(&[
        "--checkpoint",
        "predictor",
        "--horizons",
        "1,3,5",
        "--out",
        split.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let ours = read(&rep.join("split.json"));
    let report_json = read(&rep.join("report.json"));
    let estimate = |k: u64, what: &str| -> f64 {
        report_json["results"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["checkpoint"] == "predictor" && r["horizon"] == k)
            .unwrap()["estimates"][what]["mean"]
            .as_f64()
            .unwrap()
    };
    let rows = ours["horizons"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    for row in rows {
        let k = row["k"].as_u64().unwrap();
        let share = row["still_share"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&share), "k {k}: share {share}");
        for (group, what) in [("persistence", "persistence"), ("predictor", "gt")] {
            let g = &row[group];
            let all = g["all"].as_f64().unwrap();
            assert!(
                (all - estimate(k, what)).abs() < 1e-5,
                "k {k} {group}: {all} against the report's {}",
                estimate(k, what)
            );
            // a group with no slot has no mean (null in the JSON) and weighs nothing
            let part = |name: &str, w: f64| g[name].as_f64().map_or(0.0, |v| w * v);
            let back = part("still", share) + part("moving", 1.0 - share);
            assert!((back - all).abs() < 1e-5, "k {k} {group}: {back} vs {all}");
        }
    }
    // a checkpoint the dump does not hold is refused with the names it does hold
    let out = analyse(&["--checkpoint", "nope"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("predictor"), "{err}");
}
