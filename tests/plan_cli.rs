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
        libero_jepa::io::save_safetensors(p, &v, None).unwrap();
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

fn closed_loop_args(out: &Path, batch: &str, extra: &[&str]) -> Vec<String> {
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let mut v: Vec<String> = [
        "plan",
        "closed-loop",
        "--encoder",
        &s(&enc),
        "--slots",
        &s(slots()),
        "--predictor",
        &s(&predictor()),
        "--episodes",
        "2",
        "--seeds",
        "0,1",
        "--eval-budget",
        "24",
        "--samples",
        "16",
        "--iterations",
        "2",
        "--elites",
        "4",
        "--sim-samples",
        "32",
        "--sim-iterations",
        "3",
        "--sim-elites",
        "4",
        "--slot-sim",
        "--slot-sim-samples",
        "8",
        "--slot-sim-iterations",
        "2",
        "--slot-sim-elites",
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
    .collect();
    // an extra flag already given takes its new value in place (clap refuses repeats)
    let mut i = 0;
    while i < extra.len() {
        let has_value = extra.get(i + 1).is_some_and(|x| !x.starts_with("--"));
        match v.iter().position(|a| a == extra[i]) {
            Some(p) if has_value => v[p + 1] = extra[i + 1].to_string(),
            _ => {
                v.push(extra[i].to_string());
                if has_value {
                    v.push(extra[i + 1].to_string());
                }
            }
        }
        i += 1 + has_value as usize;
    }
    v
}

fn json_of(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("closed_loop.json")).unwrap()).unwrap()
}

/// The 95 % Wilson score interval, written out here apart from the library's.
fn wilson(k: f64, n: f64) -> (f64, f64) {
    let z = 1.959963984540054f64;
    let p = k / n;
    let c = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let h = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    ((c - h).max(0.0), (c + h).min(1.0))
}

#[test]
fn closed_loop_is_byte_identical_across_batches_threads_and_a_kill() {
    let crashing = crash_points_bin();
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path, batch: &str| closed_loop_args(out, batch, &[]);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    run(&args(&a, "300"), "2");
    run(&args(&b, "5"), "1");
    let ja = std::fs::read(a.join("closed_loop.json")).unwrap();
    assert_eq!(ja, std::fs::read(b.join("closed_loop.json")).unwrap());
    assert!(a.join("closed_loop_episode.png").exists() && a.join("closed_loop.md").exists());
    // killed after its second finished planner episode, then run again: the same report, the
    // first two episodes read back (the strip's planned again), the log gone at the end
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
    assert_eq!(v["config"]["protocol"], "dataset");
    assert_eq!(v["config"]["seeds"], serde_json::json!([0, 1]));
    let res = v["results"].as_array().unwrap();
    let names: Vec<&str> = res.iter().map(|r| r["policy"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "expert replay",
            "random actions",
            "true simulator, true-state cost",
            "true simulator, slot cost",
            "predictor"
        ]
    );
    // receding 2 blocks of 4 steps in a budget of 24 steps: 3 plans per episode
    for row in 2..5 {
        assert_eq!(v["outcomes"][row]["plans"][0], 3, "row {row}");
    }
    assert_eq!(v["config"]["slot_sim_cem"]["samples"], 8);
    // no episode starts solved (redrawn), and the redraws are the episodes' own
    let tol = v["config"]["tolerance_m"].as_f64().unwrap();
    assert_eq!(v["solved_at_start"], 0);
    for o in v["outcomes"].as_array().unwrap() {
        for e in o["episodes"].as_array().unwrap() {
            assert!(e["initial_distance"].as_f64().unwrap() >= tol, "{e}");
        }
    }
    let eps = v["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 4);
    let redraws: u64 = eps.iter().map(|e| e["redraws"].as_u64().unwrap()).sum();
    assert_eq!(v["redraws"], redraws);
    for e in eps {
        // a start with goal_offset (25) steps of its demo after it
        assert!(e["start_step"].as_u64().unwrap() + 25 <= e["demo_steps"].as_u64().unwrap());
    }
    let md = std::fs::read_to_string(a.join("closed_loop.md")).unwrap();
    assert!(
        md.contains(&format!(
            "0 of 4 episodes start with the task's object already within the radius; {redraws} draws were rejected"
        )),
        "{md}"
    );
    // every row: Wilson intervals, "brought closer" / "pushed away" counted from its outcomes
    for (p, r) in res.iter().enumerate() {
        let eps = v["outcomes"][p]["episodes"].as_array().unwrap();
        let count = |sign: f64| {
            eps.iter()
                .filter(|e| {
                    let (a, b) = (e["initial_distance"].as_f64(), e["final_distance"].as_f64());
                    sign * (a.unwrap() - b.unwrap()) > 0.005
                })
                .count()
        };
        let k = eps.iter().filter(|e| e["success"] == true).count();
        assert_eq!(r["successes"], k, "{r}");
        let (lo, hi) = wilson(k as f64, eps.len() as f64);
        let sr = &r["success_rate"];
        assert!((sr["lo"].as_f64().unwrap() - lo).abs() < 1e-12, "{r}");
        assert!((sr["hi"].as_f64().unwrap() - hi).abs() < 1e-12, "{r}");
        let (closer, farther) = (count(1.0), count(-1.0));
        assert_eq!(r["closer_episodes"], closer, "{r}");
        assert_eq!(r["farther_episodes"], farther, "{r}");
        let row = format!("| {} of {} | {} |", closer, eps.len(), farther);
        assert!(md.contains(&row), "{md}");
    }
    // paired comparisons on the same episodes: each planning row against random actions, then
    // rung (b) against (a) and the world model against (b)
    let paired = v["paired"].as_array().unwrap();
    assert_eq!(paired.len(), 5, "{paired:?}");
    for (pr, (row, base)) in paired.iter().zip([(2, 1), (3, 1), (4, 1), (3, 2), (4, 3)]) {
        assert_eq!(pr["a"], names[row]);
        assert_eq!(pr["b"], names[base]);
        let (x, y) = (
            &v["outcomes"][row]["episodes"],
            &v["outcomes"][base]["episodes"],
        );
        let diff: f64 = (0..4)
            .map(|i| {
                (x[i]["success"] == true) as u8 as f64 - (y[i]["success"] == true) as u8 as f64
            })
            .sum::<f64>()
            / 4.0;
        let d = &pr["success_difference"];
        assert!((d["mean"].as_f64().unwrap() - diff).abs() < 1e-12, "{pr}");
        assert!(d["lo"].as_f64().unwrap() <= diff && diff <= d["hi"].as_f64().unwrap());
    }
}

/// Every row's recorded actions, stepped from its episode's start scene (drawn again from the
/// report's config), give the recorded success step and final distance to the bit.
fn replay_reproduces_every_episode(v: &serde_json::Value) {
    use libero_jepa::planning::closed_loop::{dataset_episode, distance};
    let c = &v["config"];
    let u = |x: &serde_json::Value| x.as_u64().unwrap() as usize;
    let budget = u(&c["eval_budget"]);
    for (row, o) in v["outcomes"].as_array().unwrap().iter().enumerate() {
        for (i, (rec, ep)) in o["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .zip(v["episodes"].as_array().unwrap())
            .enumerate()
        {
            let drawn = dataset_episode(
                ep["seed"].as_u64().unwrap(),
                u(&ep["episode"]),
                u(&c["tasks"]),
                u(&c["goal_offset"]),
                u(&c["demo_steps"][0]),
                u(&c["demo_steps"][1]),
                c["tolerance_m"].as_f64().unwrap(),
                u(&c["image_size"]),
                budget,
            )
            .unwrap();
            let actions: Vec<[f64; 7]> = serde_json::from_value(rec["actions"].clone()).unwrap();
            assert_eq!(actions.len(), budget, "row {row} episode {i}");
            let mut s = drawn.setup.scene.clone();
            let mut first = None;
            for (t, a) in actions.iter().enumerate() {
                s.step(a);
                if first.is_none()
                    && distance(&s, &drawn.setup) < c["tolerance_m"].as_f64().unwrap()
                {
                    first = Some(t as u64 + 1);
                }
            }
            assert_eq!(
                distance(&s, &drawn.setup),
                rec["final_distance"].as_f64().unwrap(),
                "row {row} episode {i}"
            );
            assert_eq!(first, rec["success_step"].as_u64(), "row {row} episode {i}");
        }
    }
}

#[test]
fn closed_loop_true_state_rung_succeeds_without_a_network() {
    // rung (a) alone: CEM rolling the simulator, the object's distance to its goal as the cost
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a");
    let args: Vec<String> = [
        "plan",
        "closed-loop",
        "--slots",
        &s(slots()),
        "--episodes",
        "6",
        "--seeds",
        "0",
        "--sim-samples",
        "64",
        "--sim-iterations",
        "6",
        "--sim-elites",
        "8",
        "--eval-budget",
        "24",
        "--horizon",
        "3",
        "--receding",
        "2",
        "--no-progress",
        "--out",
        &s(&out),
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    run(&args, "2");
    let v = json_of(&out);
    let res = v["results"].as_array().unwrap();
    assert_eq!(res.len(), 3, "expert replay, random actions, rung (a)");
    assert_eq!(res[2]["rung"], "a");
    let k = res[2]["successes"].as_u64().unwrap();
    assert!(k >= 4, "rung (a) succeeded in {k} of 6: {}", res[2]);
    // and beats random actions on the same episodes
    assert!(k > res[1]["successes"].as_u64().unwrap(), "{res:?}");
    // expert replay: the demo's own actions reach its goal state at goal_offset
    assert_eq!(res[0]["successes"], 6, "{}", res[0]);
    replay_reproduces_every_episode(&v);
    assert!(v["inputs"]["encoder"].is_null());
    // the set-up line names the CEMs that ran: no world model here
    let md = std::fs::read_to_string(out.join("closed_loop.md")).unwrap();
    assert!(
        md.contains("executed per plan; true-state CEM 64 × 6, 8 elites; action bounds"),
        "{md}"
    );
    // the unbounded public planner executes raw actions beyond the world's [-1, 1] here
    let max_abs = |v: &serde_json::Value| {
        v["outcomes"][2]["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["max_abs_action"].as_f64().unwrap())
            .fold(0.0f64, f64::max)
    };
    assert!(max_abs(&v) > 1.0, "{}", max_abs(&v));
    // --action-bounds: every executed action within [-1, 1], recorded in the config
    let bounded = dir.path().join("b");
    let mut b = args.clone();
    b.pop();
    b.extend([s(&bounded), "--action-bounds".into()]);
    run(&b, "2");
    let w = json_of(&bounded);
    assert!(max_abs(&w) <= 1.0 + 1e-5, "{}", max_abs(&w));
    assert_eq!(
        w["config"]["action_bounds"]["lo"].as_array().unwrap().len(),
        28
    );
    assert!(v["config"]["action_bounds"].is_null());
    // --block-action: 7 searched values per block, recorded
    let blocky = dir.path().join("c");
    let mut c = args.clone();
    c.pop();
    c.extend([s(&blocky), "--block-action".into()]);
    run(&c, "2");
    let x = json_of(&blocky);
    assert_eq!(x["config"]["block_action"], true);
    assert_eq!(x["config"]["true_state_cem"]["width"], 7);
    assert_eq!(v["config"]["true_state_cem"]["width"], 28);
}

#[test]
fn closed_loop_expert_final_protocol_is_kept() {
    // the earlier set-up (the Python environment's episodes): no redraw, the scripted expert
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a");
    let mut args = closed_loop_args(
        &out,
        "300",
        &[
            "--protocol",
            "expert-final",
            "--demo-steps",
            "40",
            "--no-true-state",
        ],
    );
    args.retain(|a| a != "--slot-sim");
    // one seed, as the Python parity test runs it
    let i = args.iter().position(|a| a == "--seeds").unwrap();
    args[i + 1] = "2".into();
    run(&args, "2");
    let v = json_of(&out);
    assert_eq!(v["config"]["protocol"], "expert-final");
    assert_eq!(v["redraws"], 0);
    let names: Vec<&str> = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["scripted expert", "random actions", "predictor"]);
}

#[test]
fn closed_loop_refuses_bad_settings() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let cases: &[(&str, &[&str], &str)] = &[
        (
            "goal offset longer than every demo",
            &["--goal-offset", "100", "--demo-max-steps", "88"],
            "--goal-offset 100 is longer than every held-out demo",
        ),
        (
            "horizon x block past the budget",
            &["--eval-budget", "8"],
            "longer than --eval-budget 8",
        ),
        ("a repeated seed", &["--seeds", "3,3"], "repeats a seed"),
        (
            "nothing to plan with",
            &["--no-true-state"],
            "nothing to plan with",
        ),
    ];
    for (name, extra, want) in cases {
        let mut args = closed_loop_args(&out, "300", extra);
        if *name == "nothing to plan with" {
            // no predictor and no slot-sim rung either
            let i = args.iter().position(|a| a == "--predictor").unwrap();
            args.drain(i..i + 2);
            args.retain(|a| a != "--slot-sim");
        }
        let o = Command::new(ljepa_bin()).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    // a predictor without the encoder its frames need
    let mut args = closed_loop_args(&out, "300", &[]);
    let i = args.iter().position(|a| a == "--encoder").unwrap();
    args.drain(i..i + 2);
    let o = Command::new(ljepa_bin()).args(&args).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("--predictor needs --encoder"), "{err}");
}

/// Matched pairs by brute force over permutations (the slot counts here are tiny): the
/// permutation minimising the summed squared L2 from goal slot i to predicted slot perm[i].
fn best_permutation(goal: &[Vec<f32>], pred: &[Vec<f32>]) -> Vec<usize> {
    fn perms(n: usize) -> Vec<Vec<usize>> {
        if n == 1 {
            return vec![vec![0]];
        }
        let mut out = vec![];
        for p in perms(n - 1) {
            for i in 0..n {
                let mut q = p.clone();
                q.insert(i, n - 1);
                out.push(q);
            }
        }
        out
    }
    let sq = |a: &[f32], b: &[f32]| -> f64 {
        a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum()
    };
    perms(goal.len())
        .into_iter()
        .min_by(|p, q| {
            let c = |p: &Vec<usize>| -> f64 {
                p.iter()
                    .enumerate()
                    .map(|(i, &j)| sq(&goal[i], &pred[j]))
                    .sum()
            };
            c(p).total_cmp(&c(q))
        })
        .unwrap()
}

#[test]
fn l1_matched_energy_and_slot_weights_match_hand_computed_costs() {
    use candle_core::{Device, Tensor};
    use libero_jepa::models::cjepa::Cjepa;
    use libero_jepa::planning::{CostOptions, Distance, Goal, PlanCost, PlanHistory};
    let model = Cjepa::load(&predictor(), &Device::Cpu).unwrap();
    let c = model.cfg.clone();
    let (n, d) = (c.num_slots, c.slot_dim);
    // unit-norm slots, so that a model's input L2 normalisation leaves them as they are
    let unit = |seed: usize, rows: usize| -> Vec<f32> {
        let mut v: Vec<f32> = (0..rows * d)
            .map(|i| (((i + 7 * seed) * 2654435761usize) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        for r in v.chunks_mut(d) {
            let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt();
            r.iter_mut().for_each(|x| *x /= norm);
        }
        v
    };
    let dev = Device::Cpu;
    let history = PlanHistory {
        slots: Tensor::from_vec(unit(1, n), (1, n, d), &dev).unwrap(),
        actions: None,
        proprio: c.proprio.then(|| {
            Tensor::from_vec(vec![0.1f32; c.proprio_dim], (1, c.proprio_dim), &dev).unwrap()
        }),
    };
    let goal_v = unit(2, n);
    let goal = Goal {
        slots: Tensor::from_vec(goal_v.clone(), (n, d), &dev).unwrap(),
        proprio: None,
    };
    let (k, h, a) = (3, 2, c.action_width());
    let cands = Tensor::from_vec(
        (0..k * h * a)
            .map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0)
            .collect::<Vec<_>>(),
        (k, h, a),
        &dev,
    )
    .unwrap();
    let opts = |distance| CostOptions {
        distance,
        proprio_weight: 0.0,
        ..CostOptions::default()
    };
    let goal_rows: Vec<Vec<f32>> = goal_v.chunks(d).map(|r| r.to_vec()).collect();
    let mse = PlanCost::new(&model, &history, &goal, h, opts(Distance::Mse)).unwrap();
    let s = mse.score(&cands, 2, true).unwrap();
    let pred = s.predicted.unwrap();
    let frames = pred.dim(1).unwrap();
    let l1 = PlanCost::new(&model, &history, &goal, h, opts(Distance::L1Matched)).unwrap();
    let sl1 = l1.score(&cands, 3, false).unwrap();
    let w: Vec<f64> = (0..n).map(|i| [2.0, 0.0, 0.5][i % 3]).collect();
    let weighted = PlanCost::new(&model, &history, &goal, h, opts(Distance::Mse))
        .unwrap()
        .with_slot_weights(w.clone())
        .unwrap();
    let sw = weighted.score(&cands, 1, false).unwrap();
    let ones = PlanCost::new(&model, &history, &goal, h, opts(Distance::Mse))
        .unwrap()
        .with_slot_weights(vec![1.0; n])
        .unwrap();
    assert_eq!(
        ones.score(&cands, 3, false).unwrap().cost,
        s.cost,
        "weights of 1 changed the public cost"
    );
    for ki in 0..k {
        let last: Vec<Vec<f32>> = (0..n)
            .map(|j| {
                pred.get(ki)
                    .unwrap()
                    .get(frames - 1)
                    .unwrap()
                    .get(j)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect();
        let p = best_permutation(&goal_rows, &last);
        let pair = |i: usize, f: &dyn Fn(f32) -> f64| -> f64 {
            goal_rows[i]
                .iter()
                .zip(&last[p[i]])
                .map(|(x, y)| f(x - y))
                .sum()
        };
        let nd = (n * d) as f64;
        let want_mse: f64 = (0..n)
            .map(|i| pair(i, &|x| (x as f64).powi(2)))
            .sum::<f64>()
            / nd;
        let want_l1: f64 = (0..n).map(|i| pair(i, &|x| (x as f64).abs())).sum::<f64>() / nd;
        let want_w: f64 = (0..n)
            .map(|i| w[i] * pair(i, &|x| (x as f64).powi(2)))
            .sum::<f64>()
            / nd;
        let close = |got: f64, want: f64, what: &str| {
            assert!(
                (got - want).abs() <= 1e-5 * want.abs().max(1e-3),
                "{what} candidate {ki}: {got} vs {want}"
            );
        };
        close(s.slot_term[ki], want_mse, "mse");
        close(sl1.slot_term[ki], want_l1, "l1-matched");
        close(sw.slot_term[ki], want_w, "weighted mse");
    }
    // weights need matched pairs: not with the pooled L1
    let pooled = PlanCost::new(&model, &history, &goal, h, opts(Distance::L1Pooled)).unwrap();
    assert!(pooled.with_slot_weights(vec![1.0; n]).is_err());
    let m2 = PlanCost::new(&model, &history, &goal, h, opts(Distance::Mse)).unwrap();
    assert!(m2.with_slot_weights(vec![1.0; n + 1]).is_err());
}

/// `ljepa plan VERB --report R... --out OUT` (combine or join), its output.
fn of_reports(verb: &str, reports: &[&Path], out: &Path) -> std::process::Output {
    let mut a = vec!["plan".to_string(), verb.into()];
    for r in reports {
        a.push("--report".into());
        a.push(s(r));
    }
    a.push("--out".into());
    a.push(s(out));
    Command::new(ljepa_bin()).args(a).output().unwrap()
}

#[test]
fn plan_combine_joins_seeds_into_the_report_of_one_run_and_refuses_what_differs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // one run over seeds 0 and 1, and each seed alone (without the slow slot-sim rung)
    let args = |out: &Path, seeds: &str, extra: &[&str]| {
        let mut e = vec!["--seeds", seeds];
        e.extend_from_slice(extra);
        let mut a = closed_loop_args(out, "300", &e);
        a.retain(|x| x != "--slot-sim");
        a
    };
    run(&args(&d.join("both"), "0,1", &[]), "2");
    run(&args(&d.join("s0"), "0", &[]), "2");
    run(&args(&d.join("s1"), "1", &[]), "1");
    let both = d.join("both");
    assert!(both.join("closed_loop_success.png").exists());
    let combine = |reports: &[&Path], out: &Path| of_reports("combine", reports, out);
    let c = d.join("combined");
    // a folder or its closed_loop.json
    let o = combine(&[&d.join("s0"), &d.join("s1").join("closed_loop.json")], &c);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["closed_loop.md", "closed_loop_success.png"] {
        assert_eq!(
            std::fs::read(both.join(f)).unwrap(),
            std::fs::read(c.join(f)).unwrap(),
            "{f} differs from the one run's"
        );
    }
    let (one, mut joined) = (json_of(&both), json_of(&c));
    let from = joined
        .as_object_mut()
        .unwrap()
        .remove("combined_from")
        .unwrap();
    assert_eq!(from.as_array().unwrap().len(), 2);
    assert_eq!(from[1]["seeds"], serde_json::json!([1]));
    assert_eq!(one, joined, "the combined report is not the one run's");

    // refusals: each names the file or flag and the problem, exit 1
    run(&args(&d.join("other"), "1", &["--samples", "12"]), "2");
    std::fs::create_dir_all(d.join("bad")).unwrap();
    std::fs::write(
        d.join("bad").join("closed_loop.json"),
        "{\"report\": \"plan_eva",
    )
    .unwrap();
    let cases: Vec<(&str, Vec<PathBuf>, PathBuf, &str)> = vec![
        (
            "other settings",
            vec![d.join("s0"), d.join("other")],
            d.join("x1"),
            "settings differ",
        ),
        (
            "a seed twice",
            vec![d.join("s1"), d.join("both")],
            d.join("x2"),
            "seed 1 is in another report too",
        ),
        (
            "out is an input's folder",
            vec![d.join("s0"), d.join("s1")],
            d.join("s0"),
            "write the combined report to another folder",
        ),
        (
            "a truncated report",
            vec![d.join("s0"), d.join("bad")],
            d.join("x3"),
            "not JSON",
        ),
        (
            "a missing report",
            vec![d.join("s0"), d.join("nowhere")],
            d.join("x4"),
            "cannot read",
        ),
        (
            "one report",
            vec![d.join("s0")],
            d.join("x5"),
            "at least two",
        ),
    ];
    for (name, reports, out, want) in cases {
        let r: Vec<&Path> = reports.iter().map(PathBuf::as_path).collect();
        let o = combine(&r, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
        assert!(
            !out.join("closed_loop.md").exists() || name.starts_with("out"),
            "{name}"
        );
    }
    // the refused --out folder still holds its own report
    assert_eq!(
        json_of(&d.join("s0"))["config"]["seeds"],
        serde_json::json!([0])
    );
}

#[test]
fn plan_join_joins_rungs_run_apart_into_the_report_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // one run with every row; the world models and rung (a) in one run, rung (b) in another
    let one: Vec<String> = closed_loop_args(&d.join("one"), "300", &["--seeds", "0"]);
    let mut models = closed_loop_args(&d.join("models"), "300", &["--seeds", "0"]);
    models.retain(|x| x != "--slot-sim");
    let mut slot_sim = closed_loop_args(&d.join("b"), "300", &["--seeds", "0", "--no-true-state"]);
    let p = slot_sim.iter().position(|x| x == "--predictor").unwrap();
    slot_sim.drain(p..p + 2);
    for a in [&one, &models, &slot_sim] {
        run(a, "2");
    }
    let join = |reports: &[&Path], out: &Path| of_reports("join", reports, out);
    // rung (b)'s report first: the rows still come in a run's order
    let j = d.join("joined");
    let o = join(&[&d.join("b"), &d.join("models")], &j);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["closed_loop.md", "closed_loop_success.png"] {
        assert_eq!(
            std::fs::read(d.join("one").join(f)).unwrap(),
            std::fs::read(j.join(f)).unwrap(),
            "{f} differs from the one run's"
        );
    }
    let (whole, mut joined) = (json_of(&d.join("one")), json_of(&j));
    let from = joined
        .as_object_mut()
        .unwrap()
        .remove("joined_from")
        .unwrap();
    assert_eq!(
        from[0]["rows"],
        serde_json::json!([
            "expert replay",
            "random actions",
            "true simulator, slot cost"
        ])
    );
    assert_eq!(whole, joined, "the joined report is not the one run's");
    // the rungs are paired: the slot cost against the true state, the world model against (b)
    let pairs: Vec<(String, String)> = whole["paired"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["a"].as_str().unwrap().into(),
                p["b"].as_str().unwrap().into(),
            )
        })
        .collect();
    let b = "true simulator, slot cost".to_string();
    assert!(
        pairs.contains(&(b.clone(), "true simulator, true-state cost".into())),
        "{pairs:?}"
    );
    assert!(
        pairs.contains(&("predictor".into(), b.clone())),
        "{pairs:?}"
    );

    // refusals, exit 1, naming the problem: a report adding no row; other episodes; a row two
    // reports share whose outcomes differ (the world model under another CEM, same name)
    let mut other_seed =
        closed_loop_args(&d.join("s1"), "300", &["--seeds", "1", "--no-true-state"]);
    other_seed.retain(|x| x != "--slot-sim");
    let mut other_cem =
        closed_loop_args(&d.join("cem"), "300", &["--seeds", "0", "--samples", "12"]);
    other_cem.retain(|x| x != "--slot-sim");
    run(&other_seed, "2");
    run(&other_cem, "2");
    let cases: Vec<(&str, Vec<PathBuf>, PathBuf, &str)> = vec![
        (
            "no new row",
            vec![d.join("one"), d.join("models")],
            d.join("x1"),
            "adds nothing",
        ),
        (
            "other episodes",
            vec![d.join("models"), d.join("s1")],
            d.join("x2"),
            "settings differ",
        ),
        (
            "a shared row differs",
            vec![d.join("models"), d.join("cem")],
            d.join("x3"),
            "\"predictor\" differs from",
        ),
        (
            "out is an input's folder",
            vec![d.join("models"), d.join("b")],
            d.join("b"),
            "write the joined report to another folder",
        ),
    ];
    for (name, reports, out, want) in cases {
        let r: Vec<&Path> = reports.iter().map(PathBuf::as_path).collect();
        let o = join(&r, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
    }
    // the slot folder spelled another way is the same folder: joined (its manifest hash agrees)
    let mut dotted = slot_sim.clone();
    let p = dotted.iter().position(|x| x == "--slots").unwrap();
    dotted[p + 1] = format!("{}/.", dotted[p + 1]);
    let p = dotted.iter().position(|x| x == "--out").unwrap();
    dotted[p + 1] = s(&d.join("b_dot"));
    run(&dotted, "2");
    let o = join(
        &[&d.join("models"), &d.join("b_dot")],
        &d.join("joined_dot"),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // rung (b) at another precision: the first giver's dtype in config, rung (b)'s with its row
    let mut bf16 = slot_sim.clone();
    let p = bf16.iter().position(|x| x == "--out").unwrap();
    bf16[p + 1] = s(&d.join("b16"));
    bf16.extend(["--dtype".into(), "bf16".into()]);
    run(&bf16, "2");
    let j16 = d.join("joined16");
    let o = join(&[&d.join("models"), &d.join("b16")], &j16);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v = json_of(&j16);
    assert_eq!(v["config"]["dtype"], "f32");
    assert_eq!(
        v["config"]["row_settings"][&b]["dtype"], "bf16",
        "{}",
        v["config"]
    );
    let md = std::fs::read_to_string(j16.join("closed_loop.md")).unwrap();
    assert!(
        md.contains("settings of their own: true simulator, slot cost: dtype bf16"),
        "{md}"
    );
}

#[test]
fn plan_recipes_groups_rows_by_seed_with_two_level_intervals() {
    // a closed-loop report written out by hand: four episodes, rows of known successes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rows: [(&str, [bool; 4]); 4] = [
        ("m-s0", [true, true, false, false]),
        ("m-s1", [true, false, false, false]),
        ("base", [false; 4]),
        ("same", [true, false, true, false]),
    ];
    let outcome = |ok: bool| {
        serde_json::json!({"success": ok, "success_step": ok.then_some(3), "final_distance": 0.1,
            "initial_distance": 0.2})
    };
    let report = serde_json::json!({
        "report": "plan_closed_loop",
        "episodes": (0..4).map(|e| serde_json::json!({"seed": 0, "episode": e})).collect::<Vec<_>>(),
        "results": rows.iter().map(|(n, _)| serde_json::json!({"policy": n, "rung": "c"})).collect::<Vec<_>>(),
        "outcomes": rows.iter().map(|(n, s)| serde_json::json!({"policy": n,
            "episodes": s.iter().map(|&ok| outcome(ok)).collect::<Vec<_>>(), "plans": [3, 3, 3, 3]})).collect::<Vec<_>>(),
    });
    let file = d.join("closed_loop.json");
    std::fs::write(&file, serde_json::to_vec(&report).unwrap()).unwrap();
    let recipes = |extra: &[&str]| {
        let mut a: Vec<String> = ["plan", "recipes", "--report", &s(&file), "--out", &s(d)]
            .iter()
            .map(|x| x.to_string())
            .collect();
        a.extend(extra.iter().map(|x| x.to_string()));
        Command::new(ljepa_bin()).args(a).output().unwrap()
    };
    let o = recipes(&[
        "--recipe",
        "m=m-s0,m-s1",
        "--recipe",
        "base=base",
        "--recipe",
        "s=same",
        "--compare",
        "m:base",
        "--compare",
        "s:s",
        "--resamples",
        "500",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("closed_loop_recipes.json")).unwrap())
            .unwrap();
    let f = |x: &serde_json::Value| x.as_f64().unwrap();
    // the recipe's mean: over its seeds of each seed's mean over the episodes, (0.5 + 0.25) / 2
    let m = &v["recipes"][0];
    assert_eq!(m["successes_per_run"], serde_json::json!([2, 1]));
    assert!((f(&m["success_rate"]["mean"]) - 0.375).abs() < 1e-12, "{m}");
    let (lo, hi) = (f(&m["success_rate"]["lo"]), f(&m["success_rate"]["hi"]));
    assert!(lo < 0.375 && 0.375 < hi && lo >= 0.0 && hi <= 1.0, "{m}");
    // a row that never succeeds: 0 with no spread
    let b = &v["recipes"][1]["success_rate"];
    assert_eq!((f(&b["mean"]), f(&b["lo"]), f(&b["hi"])), (0.0, 0.0, 0.0));
    // m − base: every resample is >= 0; s − s: exactly 0
    let p = &v["pairs"][0]["success_difference"];
    assert!(
        (f(&p["mean"]) - 0.375).abs() < 1e-12 && f(&p["lo"]) >= 0.0,
        "{p}"
    );
    let q = &v["pairs"][1]["success_difference"];
    assert_eq!((f(&q["mean"]), f(&q["lo"]), f(&q["hi"])), (0.0, 0.0, 0.0));
    let md = std::fs::read_to_string(d.join("closed_loop_recipes.md")).unwrap();
    assert!(md.contains("| m | 2 | 2 / 1 | 0.375 ["), "{md}");
    // refused by name: a row the report lacks, a pair of unknown recipes, a name given twice
    for (extra, want) in [
        (&["--recipe", "m=m-s0,m-s9"][..], "has no row \"m-s9\""),
        (
            &["--recipe", "m=m-s0", "--compare", "m:zz"][..],
            "no recipe \"zz\"",
        ),
        (
            &["--recipe", "m=m-s0", "--recipe", "m=m-s1"][..],
            "named twice",
        ),
    ] {
        let o = recipes(extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{extra:?}: {err}");
        assert!(err.contains(want), "{extra:?}: {err}");
    }
}
