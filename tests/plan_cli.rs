//! `ljepa plan`, `plan score`, `plan eval` and `plan closed-loop` end to end on tiny data: the
//! outputs exist, record their inputs, and are byte-identical across runs, `--batch` values and
//! thread counts.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::*;

static SLOTS: OnceLock<PathBuf> = OnceLock::new();

fn slots() -> &'static Path {
    tiny_slots_once(
        &SLOTS,
        &[
            "--tasks",
            "2",
            "--demos",
            "10",
            "--min-steps",
            "60",
            "--max-steps",
            "72",
        ],
    )
}

fn predictor() -> PathBuf {
    fixture_dir("tiny", "report").join("predictor.safetensors")
}

fn run(args: &[String], threads: &str) {
    let out = Command::new(ljepa_bin())
        .args(args)
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn plan_eval_is_byte_identical_across_runs_batches_and_threads() {
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path, batch: &str| -> Vec<String> {
        [
            "plan",
            "eval",
            "--slots",
            &s(slots()),
            "--predictor",
            &s(&predictor()),
            "--windows",
            "4",
            "--samples",
            "24",
            "--iterations",
            "3",
            "--elites",
            "6",
            "--no-progress",
            "--batch",
            batch,
            "--out",
            &s(out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    run(&args(&a, "300"), "2");
    run(&args(&b, "5"), "1");
    run(&args(&c, "300"), "2");
    let ja = std::fs::read(a.join("plan.json")).unwrap();
    assert_eq!(
        ja,
        std::fs::read(b.join("plan.json")).unwrap(),
        "--batch / threads changed plan.json"
    );
    assert_eq!(
        ja,
        std::fs::read(c.join("plan.json")).unwrap(),
        "a rerun changed plan.json"
    );
    assert!(a.join("plan.md").exists() && a.join("plan_convergence.png").exists());
    let v: serde_json::Value = serde_json::from_slice(&ja).unwrap();
    assert_eq!(v["report"], "plan_offline");
    assert!(v["inputs"]["manifest_sha256"].as_str().unwrap().len() == 64);
    assert!(v["checkpoints"][0]["sha256"].as_str().unwrap().len() == 64);
    assert_eq!(v["config"]["cem"]["samples"], 24);
    let est = &v["estimates"]["predictor"];
    for k in [
        "cost_planned",
        "cost_demo",
        "cost_random",
        "cost_zero",
        "first_action_l1",
    ] {
        let e = &est[k];
        assert!(e["mean"].as_f64().unwrap().is_finite(), "{k}: {e}");
        assert!(
            e["lo"].as_f64().unwrap() <= e["hi"].as_f64().unwrap(),
            "{k}: {e}"
        );
    }
    // the trace: the CEM mean's cost at each iteration, then the returned plan's
    let w = &v["per_window"]["predictor"][0];
    assert_eq!(w["trace"].as_array().unwrap().len(), 4);
    assert_eq!(v["config"]["dtype"], "f32");

    // bf16 products: recorded, different numbers, and still independent of --batch / threads
    let bf16 = |out: &Path, batch: &str| {
        let mut a = args(out, batch);
        a.extend(["--dtype".to_string(), "bf16".to_string()]);
        a
    };
    let (d, e) = (dir.path().join("d"), dir.path().join("e"));
    run(&bf16(&d, "300"), "2");
    run(&bf16(&e, "5"), "1");
    let jd = std::fs::read(d.join("plan.json")).unwrap();
    assert_eq!(
        jd,
        std::fs::read(e.join("plan.json")).unwrap(),
        "--batch / threads changed plan.json under bf16"
    );
    let vd: serde_json::Value = serde_json::from_slice(&jd).unwrap();
    assert_eq!(vd["config"]["dtype"], "bf16");
    assert_ne!(
        vd["estimates"]["predictor"]["cost_demo"]["mean"], est["cost_demo"]["mean"],
        "bf16 products left the demo actions' cost unchanged"
    );
}

#[test]
fn plan_and_score_are_deterministic_and_batch_independent() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dev = candle_core::Device::Cpu;
    let m = libero_jepa::models::cjepa::Cjepa::load(&predictor(), &dev).unwrap();
    let c = &m.cfg;
    let t =
        |shape: &[usize], seed: u64| libero_jepa::util::seeded_normal(seed, shape, &dev).unwrap();
    let save = |p: &Path, v: Vec<(&str, candle_core::Tensor)>| {
        let v: Vec<(String, candle_core::Tensor)> =
            v.into_iter().map(|(k, t)| (k.to_string(), t)).collect();
        libero_jepa::util::save_safetensors(p, &v, None).unwrap();
    };
    let (h, g, k) = (
        d.join("h.safetensors"),
        d.join("g.safetensors"),
        d.join("c.safetensors"),
    );
    save(
        &h,
        vec![
            ("slots", t(&[1, c.num_slots, c.slot_dim], 1)),
            ("proprio", t(&[1, c.proprio_dim], 2)),
        ],
    );
    save(
        &g,
        vec![
            ("slots", t(&[c.num_slots, c.slot_dim], 3)),
            ("proprio", t(&[c.proprio_dim], 4)),
        ],
    );
    save(&k, vec![("actions", t(&[9, 5, c.action_width()], 5))]);
    let score = |out: &Path, batch: &str| -> Vec<String> {
        [
            "plan",
            "score",
            "--predictor",
            &s(&predictor()),
            "--history",
            &s(&h),
            "--goal",
            &s(&g),
            "--candidates",
            &s(&k),
            "--batch",
            batch,
            "--out",
            &s(out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    run(&score(&d.join("s1.safetensors"), "300"), "2");
    run(&score(&d.join("s2.safetensors"), "2"), "1");
    assert_eq!(
        std::fs::read(d.join("s1.safetensors")).unwrap(),
        std::fs::read(d.join("s2.safetensors")).unwrap()
    );
    let out = load(&d.join("s1.safetensors"));
    assert_eq!(out["cost"].dims(), &[9]);
    // public: T_h 1, H 5 -> 1 + 4 appended + 1 extra frame
    assert_eq!(
        out["predicted"].dims(),
        &[9, 6, c.tokens_per_frame, c.slot_dim]
    );
    let plan = |out: &Path, batch: &str| -> Vec<String> {
        [
            "plan",
            "--predictor",
            &s(&predictor()),
            "--history",
            &s(&h),
            "--goal",
            &s(&g),
            "--slots",
            &s(slots()),
            "--samples",
            "20",
            "--iterations",
            "3",
            "--elites",
            "5",
            "--no-progress",
            "--batch",
            batch,
            "--out",
            &s(out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    run(&plan(&d.join("p1.safetensors"), "300"), "2");
    run(&plan(&d.join("p2.safetensors"), "3"), "1");
    assert_eq!(
        std::fs::read(d.join("p1.safetensors")).unwrap(),
        std::fs::read(d.join("p2.safetensors")).unwrap()
    );
    let p = load(&d.join("p1.safetensors"));
    assert_eq!(p["plan"].dims(), &[5, c.action_width()]);
    assert_eq!(p["plan_raw"].dims(), &[5, c.action_width()]);
}

#[test]
fn closed_loop_is_byte_identical_across_batches_threads_and_a_kill() {
    let crashing = crash_points_bin();
    let dir = tempfile::tempdir().unwrap();
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let args = |out: &Path, batch: &str| -> Vec<String> {
        [
            "plan",
            "closed-loop",
            "--encoder",
            &s(&enc),
            "--slots",
            &s(slots()),
            "--predictor",
            &s(&predictor()),
            "--episodes",
            "3",
            "--budget",
            "24",
            "--demo-steps",
            "40",
            "--samples",
            "16",
            "--iterations",
            "2",
            "--elites",
            "4",
            "--horizon",
            "3",
            "--receding",
            "2",
            "--no-progress",
            "--batch",
            batch,
            "--out",
            &s(out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    run(&args(&a, "300"), "2");
    run(&args(&b, "5"), "1");
    let ja = std::fs::read(a.join("closed_loop.json")).unwrap();
    assert_eq!(ja, std::fs::read(b.join("closed_loop.json")).unwrap());
    assert!(a.join("closed_loop_episode.png").exists() && a.join("closed_loop.md").exists());
    // killed after its second finished episode, then run again: the same report, the first
    // two episodes read back (the strip's, episode 0, planned again), the log gone at the end
    let c = dir.path().join("c");
    let log = c.join("closed_loop_episodes.jsonl");
    let killed = Command::new(&crashing)
        .args(args(&c, "300"))
        .env("RAYON_NUM_THREADS", "2")
        .env("LJEPA_CRASH_AT", "appended:closed_loop_episodes.jsonl#2")
        .output()
        .unwrap();
    assert!(!killed.status.success(), "the crash point was not reached");
    assert!(!c.join("closed_loop.json").exists());
    let kept = std::fs::read_to_string(&log).unwrap();
    assert_eq!(kept.lines().count(), 2, "{kept}");
    // with its bar shown on a stderr that is not a terminal: the bar's position is logged
    let shown: Vec<String> = args(&c, "300")
        .into_iter()
        .filter(|a| a != "--no-progress")
        .collect();
    let resumed = Command::new(ljepa_bin())
        .args(shown)
        .env("RAYON_NUM_THREADS", "2")
        .env("LJEPA_PROGRESS_EVERY", "0.02")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(
        err.contains("resuming, 2 planner episode(s) already finished"),
        "{err}"
    );
    assert!(err.contains("progress: "), "{err}");
    assert_eq!(ja, std::fs::read(c.join("closed_loop.json")).unwrap());
    assert!(!log.exists(), "the episode log outlived the report");
    let v: serde_json::Value = serde_json::from_slice(&ja).unwrap();
    let res = v["results"].as_array().unwrap();
    assert_eq!(res.len(), 3, "expert, random, one checkpoint");
    // receding 2 blocks of 4 steps in a budget of 24 steps: 3 plans per episode
    assert_eq!(v["outcomes"][2]["plans"][0], 3);
    // the floor every policy reaches without acting, counted from the episodes' starts
    let starts = v["outcomes"][0]["episodes"].as_array().unwrap();
    let tol = v["config"]["tolerance_m"].as_f64().unwrap();
    let solved = starts
        .iter()
        .filter(|e| e["initial_distance"].as_f64().unwrap() < tol)
        .count();
    assert_eq!(v["solved_at_start"], solved);
    let md = std::fs::read_to_string(a.join("closed_loop.md")).unwrap();
    assert!(
        md.contains(&format!("{solved} of {} episodes start", starts.len())),
        "{md}"
    );
    // "brought closer" / "pushed away": episodes whose object ends over 5 mm nearer its goal /
    // farther from it than it started
    for (p, r) in res.iter().enumerate() {
        let count = |sign: f64| {
            v["outcomes"][p]["episodes"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|e| {
                    let (a, b) = (e["initial_distance"].as_f64(), e["final_distance"].as_f64());
                    sign * (a.unwrap() - b.unwrap()) > 0.005
                })
                .count()
        };
        let (closer, farther) = (count(1.0), count(-1.0));
        assert_eq!(r["closer_episodes"], closer, "{r}");
        assert_eq!(r["farther_episodes"], farther, "{r}");
        let row = format!("| {} of {} | {} |", closer, starts.len(), farther);
        assert!(md.contains(&row), "{md}");
    }
    assert_eq!(v["config"]["goal"], "the demo's final frame, encoded once");
    // `--subgoals`: each plan aims at the demo's frame one horizon ahead; recorded, the same
    // for every batch and thread count, and planned otherwise than toward the final frame
    // alone (the baselines, which plan nothing, are unchanged)
    let subgoal_args = |out: &Path, batch: &str| {
        let mut v = args(out, batch);
        v.push("--subgoals".into());
        v
    };
    let (sa, sb) = (dir.path().join("sa"), dir.path().join("sb"));
    run(&subgoal_args(&sa, "300"), "2");
    run(&subgoal_args(&sb, "5"), "1");
    let js = std::fs::read(sa.join("closed_loop.json")).unwrap();
    assert_eq!(js, std::fs::read(sb.join("closed_loop.json")).unwrap());
    let w: serde_json::Value = serde_json::from_slice(&js).unwrap();
    assert!(
        w["config"]["goal"]
            .as_str()
            .unwrap()
            .starts_with("subgoals"),
        "{}",
        w["config"]
    );
    assert!(std::fs::read_to_string(sa.join("closed_loop.md"))
        .unwrap()
        .contains("(subgoals)"));
    for policy in [0, 1] {
        assert_eq!(w["outcomes"][policy], v["outcomes"][policy]);
    }
    // (the tiny fixture's planner moves no object, so its outcomes do not tell the goals
    // apart; the strip draws the planned and executed gripper paths, which do)
    assert_ne!(
        std::fs::read(sa.join("closed_loop_episode.png")).unwrap(),
        std::fs::read(a.join("closed_loop_episode.png")).unwrap(),
        "--subgoals planned as the final goal does"
    );
}
