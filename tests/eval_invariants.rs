//! What the evaluation's numbers must not depend on: `--batch` (how the trajectory set is cut
//! into predictor calls), the thread count, and the layout of the data folder. `report`,
//! `rollout` and the fine-tuning evaluation give byte-identical outputs for `--batch 1000` and a
//! batch that leaves a remainder of one trajectory, on 1 and 2 threads; two task files of the
//! same name in different suite folders are two tasks, each read from its own file.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use candle_core::Device;
use common::*;
use libero_jepa::data::slots::{read_demo, Manifest};

/// 3 tasks x 21 demos: 3 test demos each, 9 test trajectories (9 = 2 x 4 + 1).
fn slots() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    tiny_slots_once(
        &DIR,
        &[
            "--tasks",
            "3",
            "--demos",
            "21",
            "--min-steps",
            "60",
            "--max-steps",
            "72",
            "--seed",
            "3",
        ],
    )
}

fn predictor() -> String {
    fixture_dir("tiny", "report")
        .join("predictor.safetensors")
        .display()
        .to_string()
}

fn run(args: &[&str], threads: &str) -> Vec<u8> {
    let o = Command::new(ljepa_bin())
        .args(args)
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "ljepa {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o.stdout
}

#[test]
fn report_json_is_the_same_for_every_batch_and_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = predictor();
    let mut reports = vec![];
    for (i, (batch, threads)) in [("1000", "2"), ("4", "2"), ("4", "1"), ("1", "2")]
        .iter()
        .enumerate()
    {
        let out = dir.path().join(format!("r{i}"));
        run(
            &[
                "report",
                "--slots",
                slots().to_str().unwrap(),
                "--predictor",
                &p,
                "--horizons",
                "1,3,5",
                "--trajectories",
                "100",
                "--bootstrap",
                "200",
                "--seed",
                "7",
                "--batch",
                batch,
                "--no-progress",
                "--out",
                out.to_str().unwrap(),
            ],
            threads,
        );
        reports.push((
            batch,
            threads,
            std::fs::read(out.join("report.json")).unwrap(),
        ));
    }
    let first: serde_json::Value = serde_json::from_slice(&reports[0].2).unwrap();
    assert_eq!(
        first["config"]["trajectories"], 9,
        "9 test trajectories expected"
    );
    for (batch, threads, bytes) in &reports[1..] {
        assert!(
            *bytes == reports[0].2,
            "report.json differs at --batch {batch} on {threads} thread(s) from --batch 1000 on 2"
        );
    }
}

#[test]
fn rollouts_under_every_condition_are_the_same_for_every_batch_and_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = predictor();
    for cond in ["gt", "zero", "random", "shuffled"] {
        let mut outs = vec![];
        for (i, (batch, threads)) in [("1000", "2"), ("4", "2"), ("4", "1")].iter().enumerate() {
            let out = dir.path().join(format!("{cond}{i}.safetensors"));
            run(
                &[
                    "rollout",
                    "--slots",
                    slots().to_str().unwrap(),
                    "--predictor",
                    &p,
                    "--split",
                    "train",
                    "--trajectories",
                    "13",
                    "--predict-frames",
                    "5",
                    "--condition",
                    cond,
                    "--seed",
                    "2",
                    "--batch",
                    batch,
                    "--out",
                    out.to_str().unwrap(),
                ],
                threads,
            );
            outs.push(std::fs::read(&out).unwrap());
        }
        assert!(
            outs[1] == outs[0],
            "{cond}: --batch 4 differs from --batch 1000"
        );
        assert!(outs[2] == outs[0], "{cond}: 1 thread differs from 2");
    }
}

#[test]
fn finetune_evaluation_and_checkpoint_are_the_same_on_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let init = root().join("fixtures/finetune/tiny/predictor.safetensors");
    let mut files = vec![];
    for threads in ["2", "1"] {
        let out = dir.path().join(format!("t{threads}"));
        run(
            &[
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
                "--steps",
                "6",
                "--batch",
                "8",
                "--eval-every",
                "3",
                "--eval-horizon",
                "5",
                "--eval-trajectories",
                "9",
                "--no-progress",
            ],
            threads,
        );
        files.push(
            ["eval.jsonl", "metrics.jsonl", "checkpoint.safetensors"]
                .map(|f| std::fs::read(out.join(f)).unwrap()),
        );
    }
    for (i, f) in ["eval.jsonl", "metrics.jsonl", "checkpoint.safetensors"]
        .iter()
        .enumerate()
    {
        assert!(
            files[0][i] == files[1][i],
            "{f} differs between 1 and 2 threads"
        );
    }
}

/// The released `libero_10/` beside OpenVLA's `libero_10_no_noops/` hold files of the same name:
/// each must be its own task, read from its own file.
#[test]
fn task_files_of_one_name_in_two_folders_are_two_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // the same task (seed 0 picks it) twice, with different demos (other lengths)
    for (suite, steps) in [("suiteA", "60"), ("suiteB", "76")] {
        let tmp = dir.path().join(format!("tmp{suite}"));
        let o = Command::new(ljepa_bin())
            .args([
                "synth",
                "--out",
                tmp.to_str().unwrap(),
                "--tasks",
                "1",
                "--demos",
                "10",
                "--min-steps",
                steps,
                "--max-steps",
                steps,
                "--seed",
                "0",
            ])
            .output()
            .unwrap();
        assert!(o.status.success());
        let file = walk_hdf5(&tmp).pop().unwrap();
        std::fs::create_dir_all(data.join(suite)).unwrap();
        std::fs::rename(&file, data.join(suite).join(file.file_name().unwrap())).unwrap();
    }
    let slots = dir.path().join("slots");
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    run(
        &[
            "extract",
            "--encoder",
            enc.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--out",
            slots.to_str().unwrap(),
            "--no-progress",
        ],
        "2",
    );
    let m = Manifest::open(&slots).unwrap();
    assert_eq!(m.tasks.len(), 2);
    assert_eq!(
        m.tasks[0].task, m.tasks[1].task,
        "one task name in both folders"
    );
    let out = dir.path().join("rollout.safetensors");
    run(
        &[
            "rollout",
            "--slots",
            slots.to_str().unwrap(),
            "--predictor",
            &predictor(),
            "--split",
            "train",
            "--predict-frames",
            "3",
            "--out",
            out.to_str().unwrap(),
        ],
        "2",
    );
    let (meta, _) = libero_jepa::io::read_header(&out).unwrap();
    let cfg: serde_json::Value = serde_json::from_str(&meta["ljepa.config"]).unwrap();
    let windows = cfg["trajectories"].as_array().unwrap();
    let files: std::collections::BTreeSet<&str> = windows
        .iter()
        .map(|w| w["file"].as_str().unwrap())
        .collect();
    assert_eq!(files.len(), 2, "windows from both files: {files:?}");
    // every window's history is the slots of its own file
    let history = &load(&out)["history"];
    let t_h = history.dim(1).unwrap();
    for (i, w) in windows.iter().enumerate() {
        let task = m.task(w["file"].as_str().unwrap()).unwrap();
        let d = read_demo(&m, task, w["demo"].as_u64().unwrap() as usize, &Device::Cpu).unwrap();
        let start = w["start"].as_u64().unwrap() as usize;
        let want = d.slots.narrow(0, start, t_h).unwrap();
        let got = history.get(i).unwrap();
        assert_eq!(
            max_abs_diff(&want, &got),
            0.0,
            "window {i} ({w}) read from another file"
        );
    }
}

fn walk_hdf5(dir: &Path) -> Vec<PathBuf> {
    let mut v = vec![];
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(walk_hdf5(&p));
        } else if p.extension().is_some_and(|x| x == "hdf5") {
            v.push(p);
        }
    }
    v
}

/// The full-size demo predictor (whose blocks take the fused AVX-512 paths the tiny one does
/// not): a window's rollout is the same alone, in a chunk of 4, or among 9.
#[test]
fn full_size_rollout_of_a_window_does_not_depend_on_its_chunk() {
    use libero_jepa::eval::rollout::{rollout, Actions, RolloutOptions};
    use libero_jepa::models::cjepa::Cjepa;
    use libero_jepa::util::seeded_normal;
    let path = root().join("weights/predictor_demo.safetensors");
    assert!(
        path.exists(),
        "{} is missing: run `just demo-weights`",
        path.display()
    );
    let dev = Device::Cpu;
    let m = Cjepa::load(&path, &dev).unwrap();
    let c = &m.cfg;
    let b = 9;
    let slots = seeded_normal(1, &[b, c.history, c.num_slots, c.slot_dim], &dev).unwrap();
    let acts = seeded_normal(2, &[b, c.history + 8, c.action_width()], &dev).unwrap();
    let prop = seeded_normal(3, &[b, c.history, c.proprio_dim], &dev).unwrap();
    let ro = RolloutOptions {
        steps: 6,
        stride: 1,
        reorder: true,
    };
    let run = |n: usize| {
        let (s, a, p) = (
            slots.narrow(0, 0, n).unwrap(),
            acts.narrow(0, 0, n).unwrap(),
            prop.narrow(0, 0, n).unwrap(),
        );
        rollout(&m, &s, Some(Actions::Raw(&a)), c.proprio.then_some(&p), &ro)
            .unwrap()
            .tokens
    };
    let all = run(b);
    for n in [1, 4] {
        assert_eq!(
            max_abs_diff(&all.narrow(0, 0, n).unwrap(), &run(n)),
            0.0,
            "chunk of {n}"
        );
    }
}
