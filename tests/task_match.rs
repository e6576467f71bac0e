//! The task-match head and the horizon sweep end to end on synthetic LIBERO data encoded with
//! the tiny encoder: `aloe train` (learning, exact resume after a kill), `sweep` (byte-identical
//! output for the same inputs whatever `--batch`, its numbers against a NumPy recomputation), and
//! the refusals of inputs that do not fit.

mod common;

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::*;

fn slots_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    // five tasks (the benchmark needs four distinct instructions), ten demos each: nine train,
    // one test per task
    tiny_slots_once(
        &DIR,
        &[
            "--tasks",
            "5",
            "--demos",
            "10",
            "--min-steps",
            "44",
            "--max-steps",
            "60",
            "--seed",
            "4",
        ],
    )
}

fn predictor() -> String {
    fixture_dir("tiny", "finetune")
        .join("predictor.safetensors")
        .display()
        .to_string()
}

fn train_args<'a>(out: &'a str, steps: &'a str) -> Vec<&'a str> {
    vec![
        "aloe",
        "train",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--out",
        out,
        "--steps",
        steps,
        "--batch",
        "8",
        "--eval-every",
        "10",
        "--layers",
        "2",
        "--heads",
        "2",
        "--input-dim",
        "6",
        "--ffn-dim",
        "32",
        "--cls-mlp-dim",
        "16",
        "--frames",
        "8",
        "--no-progress",
    ]
}

/// A head trained once for the sweep tests.
fn head() -> &'static Path {
    static HEAD: OnceLock<PathBuf> = OnceLock::new();
    HEAD.get_or_init(|| {
        let dir = shared_test_dir("head");
        let d = dir.to_str().unwrap().to_string();
        let (ok, _, err) = run_ljepa(&train_args(&d, "40"));
        assert!(ok, "aloe train failed: {err}");
        dir.join("head.safetensors")
    })
}

fn lines(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn aloe_train_learns_and_records_its_settings() {
    let run = head().parent().unwrap();
    let metrics = lines(&run.join("metrics.jsonl"));
    assert_eq!(metrics.len(), 40);
    let loss = |r: &serde_json::Value| r["loss"]["total"].as_f64().unwrap();
    let first: f64 = metrics[..5].iter().map(loss).sum::<f64>() / 5.0;
    let last: f64 = metrics[35..].iter().map(loss).sum::<f64>() / 5.0;
    assert!(last < first, "the loss did not fall: {first} -> {last}");
    let evals = lines(&run.join("eval.jsonl"));
    let steps: Vec<u64> = evals.iter().map(|e| e["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![0, 10, 20, 30, 40]);
    assert_eq!(evals[0]["extra"]["eval"]["n"], 5);
    // the head file carries the task-match settings and the vocabulary of the instructions
    let (meta, _) = libero_jepa::io::read_header(head()).unwrap();
    let spec: serde_json::Value = serde_json::from_str(&meta["ljepa.task_match"]).unwrap();
    assert_eq!(spec["choices"], 4);
    assert_eq!(spec["instructions"].as_array().unwrap().len(), 5);
    let cfg: serde_json::Value = serde_json::from_str(&meta["ljepa.config"]).unwrap();
    assert_eq!(cfg["vocab"][0], "<pad>");
    assert_eq!(cfg["frames"], 8);
    assert_eq!(cfg["num_slots"], 3);
}

#[test]
fn aloe_train_resumes_exactly_after_a_kill() {
    let crashing = crash_points_bin();
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let a_s = a.to_str().unwrap();
    // with an EMA, whose weights the head file then holds
    let args = |out: &str| -> Vec<String> {
        let mut v: Vec<String> = train_args(out, "20")
            .iter()
            .map(|x| x.to_string())
            .collect();
        v.extend(["--ema".to_string(), "0.9".to_string()]);
        v
    };
    let run = |v: &[String]| run_ljepa(&v.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(run(&args(a_s)).0);
    let (meta, _) = libero_jepa::io::read_header(&a.join("head.safetensors")).unwrap();
    let source: serde_json::Value = serde_json::from_str(&meta["ljepa.source"]).unwrap();
    assert_eq!(source["ema"], true);
    // killed right after the step-10 checkpoint (the second: step 0's is the first), between
    // that evaluation's head file and its log line, and in the middle of that line
    for (k, point) in [
        "renamed:checkpoint.safetensors#2",
        "renamed:head.safetensors#2",
        "torn-line:eval.jsonl#2",
    ]
    .into_iter()
    .enumerate()
    {
        let b = dir.path().join(format!("b{k}"));
        let b_s = b.to_str().unwrap();
        let o = Command::new(&crashing)
            .args(args(b_s))
            .env("LJEPA_CRASH_AT", point)
            .output()
            .unwrap();
        assert_eq!(
            o.status.signal(),
            Some(6),
            "{point}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let mut resume = args(b_s);
        resume.push("--resume".to_string());
        let (ok, _, err) = run(&resume);
        assert!(ok, "{point}: {err}");
        for f in [
            "checkpoint.safetensors",
            "head.safetensors",
            "metrics.jsonl",
            "eval.jsonl",
        ] {
            assert_eq!(
                std::fs::read(a.join(f)).unwrap(),
                std::fs::read(b.join(f)).unwrap(),
                "{point}: {f} differs after the resume"
            );
        }
    }
}

fn sweep(out: &Path, extra: &[&str]) -> (bool, String, String) {
    let p = predictor();
    let mut args = vec![
        "sweep",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--aloe",
        head().to_str().unwrap(),
        "--predictor",
        &p,
        "--bootstrap",
        "200",
        "--no-progress",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_ljepa(&args)
}

#[test]
fn sweep_is_byte_identical_whatever_the_batch_and_agrees_with_numpy() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let (ok, md, err) = sweep(&a, &["--dump"]);
    assert!(ok, "{err}");
    assert!(md.contains("| ground-truth slots |"), "{md}");
    for f in [
        "sweep.json",
        "sweep.md",
        "figure3.png",
        "sweep_inputs.safetensors",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let (ok, _, err) = sweep(&b, &["--batch", "2"]);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read(a.join("sweep.json")).unwrap(),
        std::fs::read(b.join("sweep.json")).unwrap(),
        "sweep.json depends on --batch"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(json["results"].as_array().unwrap().len(), 5);
    assert_eq!(json["trajectories"].as_array().unwrap().len(), 5);
    for t in json["trajectories"].as_array().unwrap() {
        let ch = t["choices"].as_array().unwrap();
        let answer = t["answer"].as_u64().unwrap() as usize;
        assert_eq!(ch[answer], t["instruction"]);
        assert_eq!(ch.iter().filter(|c| **c == t["instruction"]).count(), 1);
    }
    let out = run_script(
        "tests/reference/check_sweep_numpy.py",
        [a.as_os_str(), slots_dir().as_os_str()],
    );
    let text = String::from_utf8_lossy(&out.stdout);
    eprintln!("{text}");
    assert!(
        out.status.success(),
        "NumPy disagrees: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn sweep_refuses_inputs_that_do_not_fit() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    for (args, want) in [
        (vec!["--fractions", "0.9,1.0"], "not inside (0, 1)"),
        (vec!["--fractions", "0"], "not inside (0, 1)"),
        (vec!["--fractions", "0.5,0.5"], "twice"),
        // 10 % of a 9..15-frame trajectory is one or two frames, fewer than T_h = 3
        (
            vec!["--fractions", "0.9,0.1"],
            "fewer than the 3 history frames",
        ),
    ] {
        let (ok, _, err) = sweep(&out, &args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!out.join("sweep.json").exists());
    }
    // a head over other slots (the predictor fixture is no head at all)
    let p = predictor();
    let (ok, _, err) = run_ljepa(&[
        "sweep",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--aloe",
        &p,
        "--predictor",
        &p,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("aloe_head"), "{err}");
}

/// A head whose configuration says another frame count than its positional table holds (the
/// table has 1 + F·N + Q + C rows): refused, naming the file and the tensor.
#[test]
fn sweep_refuses_a_head_whose_frame_count_does_not_fit_its_tensors() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(head()).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&meta["ljepa.config"]).unwrap();
    cfg["frames"] = serde_json::json!(5);
    meta.insert("ljepa.config".into(), cfg.to_string());
    let tensors = candle_core::safetensors::load(head(), &candle_core::Device::Cpu).unwrap();
    let bad = dir.path().join("frames5.safetensors");
    let views: Vec<(&str, &candle_core::Tensor)> =
        tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    std::fs::write(&bad, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    let p = predictor();
    let out = dir.path().join("o");
    let (ok, _, err) = run_ljepa(&[
        "sweep",
        "--slots",
        slots_dir().to_str().unwrap(),
        "--aloe",
        bad.to_str().unwrap(),
        "--predictor",
        &p,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains(bad.to_str().unwrap()), "{err}");
    assert!(err.contains("pos_embedding"), "{err}");
    assert!(!out.exists());
}
