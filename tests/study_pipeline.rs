//! `just study` (scripts/study.sh) end to end at a tiny size: two task files with two demos per
//! set (the family's four tasks with two each), two seeds, two fine-tuning steps, four head steps,
//! the demo weights. Every stage's output is there, the
//! comparison has every recipe and pair, and a second run resumes: it trains nothing again and
//! writes the same comparison.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use serde_json::Value;

fn study(out: &Path) -> (bool, String) {
    let o = Command::new("bash")
        .arg(root().join("scripts/study.sh"))
        .current_dir(root())
        .env("LJEPA", ljepa_bin())
        .env("OUT", out)
        .env("TASKS", "2")
        .env("FIRST_DEMOS", "2")
        .env("SEEDS", "0 1")
        .env("STEPS", "2")
        .env("BATCH", "2")
        .env("EVAL_EVERY", "2")
        .env("HORIZONS", "1,3")
        .env("RESAMPLES", "100")
        .env("FAMILY_STEPS", "4")
        .env("HEAD_BATCH", "2")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn study_pipeline_runs_end_to_end_at_a_tiny_size_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("study");
    let (ok, err) = study(&out);
    assert!(ok, "scripts/study.sh failed:\n{err}");

    // the splits were checked for leaks, and the test set takes the fine-tuning set's statistics
    assert!(out.join("splits/splits.json").is_file());
    let test = json(&out.join("slots/test/manifest.json"));
    assert_eq!(test["split_role"], "test");
    assert_eq!(test["stats"]["split"], "stats-from");
    let ft = json(&out.join("slots/finetune/manifest.json"));
    assert_eq!(test["stats"]["action"], ft["stats"]["action"]);

    // one run per recipe and seed, all scored on every test trajectory
    let report = json(&out.join("report/report.json"));
    assert_eq!(report["config"]["trajectories"], 4);
    let names: Vec<&str> = report["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "predictor_demo",
            "v6b-s0",
            "v6b-s1",
            "v6e-s0",
            "v6e-s1",
            "v6b-lr5-s0",
            "v6b-lr5-s1"
        ]
    );
    let cmp = json(&out.join("compare/study.json"));
    let recipes: Vec<&str> = cmp["config"]["recipes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(recipes, ["oc-jepa", "v6b", "v6e", "v6b-lr5"]);
    let pairs: Vec<(String, String)> = cmp["config"]["comparisons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_str().unwrap().into(), p[1].as_str().unwrap().into()))
        .collect();
    for want in [("v6e", "v6b"), ("v6e", "v6b-lr5"), ("v6b-lr5", "v6b")] {
        assert!(
            pairs.contains(&(want.0.into(), want.1.into())),
            "{want:?} in {pairs:?}"
        );
    }
    // every pair at every horizon, on Δ and on GT
    assert_eq!(
        cmp["differences"].as_array().unwrap().len(),
        pairs.len() * 2 * 2
    );
    // Figure 3: the head trained on the family's set, swept over the family's test set (its 4
    // tasks × 2 demos) for the start and every run, paired against ground truth per recipe
    let sweep = &cmp["sweep"];
    assert_eq!(sweep["trajectories"], 8);
    assert_eq!(
        sweep["table"].as_array().unwrap().len(),
        recipes.len() * 7,
        "every recipe at every fraction"
    );
    let fam = json(&out.join("slots/family-test/manifest.json"));
    assert_eq!(fam["stats"]["action"], ft["stats"]["action"]);
    for f in [
        "compare/study.md",
        "compare/figure1_delta_vs_horizon.png",
        "compare/figure3_task_match.png",
        "aloe/head.safetensors",
        "figures/figure2.png",
        "timings.tsv",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // a rerun (what a resumed `just study` does after a kill) trains nothing again
    let before = std::fs::read(out.join("runs/v6e-s1/checkpoint.safetensors")).unwrap();
    let (ok, err) = study(&out);
    assert!(ok, "the rerun failed:\n{err}");
    assert_eq!(
        std::fs::read(out.join("runs/v6e-s1/checkpoint.safetensors")).unwrap(),
        before
    );
    assert_eq!(json(&out.join("compare/study.json"))["table"], cmp["table"]);
}
