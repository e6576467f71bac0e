//! `report::study::compare` (`ljepa study compare`) on hand-made action-sensitivity reports:
//! the table's numbers are the recipes' means over seeds and trajectories, a known difference
//! between recipes is resolved and a null one is not, and bad reports or recipes are refused with
//! messages that name the problem.

use std::path::Path;

use libero_jepa::report::study::{compare, CompareOptions, Recipe};
use serde_json::{json, Value};

const HORIZONS: [usize; 2] = [1, 5];

/// A checkpoint's (gt, zero) cos@k as a function of (trajectory, horizon).
type Values<'a> = &'a dyn Fn(usize, usize) -> (f64, f64);

/// A report with `t` trajectories: per checkpoint, (gt, zero) at every horizon as functions of
/// the trajectory index; random and shuffled equal zero's, persistence 0.5 + 0.01·i.
fn report(t: usize, cks: &[(&str, Values)]) -> Value {
    let mut per = serde_json::Map::new();
    for (name, f) in cks {
        let mut conds = serde_json::Map::new();
        for (ci, c) in ["gt", "zero", "random", "shuffled"].iter().enumerate() {
            let mut by_k = serde_json::Map::new();
            for &k in &HORIZONS {
                let v: Vec<f64> = (0..t)
                    .map(|i| {
                        let (g, z) = f(i, k);
                        if ci == 0 {
                            g
                        } else {
                            z
                        }
                    })
                    .collect();
                by_k.insert(k.to_string(), json!(v));
            }
            conds.insert(c.to_string(), Value::Object(by_k));
        }
        per.insert(name.to_string(), Value::Object(conds));
    }
    let pers: serde_json::Map<String, Value> = HORIZONS
        .iter()
        .map(|k| {
            let v: Vec<f64> = (0..t).map(|i| 0.5 + 0.01 * i as f64).collect();
            (k.to_string(), json!(v))
        })
        .collect();
    json!({
        "report": "action_sensitivity",
        "config": {"horizons": HORIZONS},
        "inputs": {"manifest_sha256": "00"},
        "checkpoints": cks.iter().map(|(n, _)| json!({"name": n})).collect::<Vec<_>>(),
        "per_trajectory": {"persistence": pers, "checkpoints": per},
    })
}

fn write(dir: &Path, v: &Value) -> std::path::PathBuf {
    let p = dir.join("report.json");
    std::fs::write(&p, serde_json::to_string(v).unwrap()).unwrap();
    p
}

fn recipe(name: &str, runs: &[&str]) -> Recipe {
    Recipe {
        name: name.into(),
        runs: runs.iter().map(|s| s.to_string()).collect(),
    }
}

fn opts(report: &Path, recipes: Vec<Recipe>, comparisons: &[(&str, &str)]) -> CompareOptions {
    CompareOptions {
        report: report.to_path_buf(),
        recipes,
        comparisons: comparisons
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect(),
        sweep: None,
        resamples: 400,
        seed: 0,
        out: None,
    }
}

fn row<'a>(json: &'a Value, recipe: &str, k: usize) -> &'a Value {
    json["table"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["recipe"] == recipe && r["horizon"] == k)
        .unwrap()
}

fn diff<'a>(json: &'a Value, a: &str, b: &str, k: usize) -> &'a Value {
    json["differences"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["a"] == a && d["b"] == b && d["horizon"] == k && d["quantity"] == "delta_zero")
        .unwrap()
}

/// A deterministic, trajectory-dependent wobble in [-0.01, 0.01].
fn wobble(i: usize, salt: usize) -> f64 {
    (((i * 7919 + salt * 104_729) % 201) as f64 - 100.0) * 1e-4
}

#[test]
fn study_compare_table_is_the_recipes_means_over_seeds_and_trajectories() {
    let tmp = tempfile::tempdir().unwrap();
    let t = 8;
    let start = |i: usize, k: usize| (0.9 + wobble(i, k), 0.88 + wobble(i, k + 1));
    let s0 = |i: usize, _k: usize| (0.95 + wobble(i, 3), 0.90);
    let s1 = |i: usize, _k: usize| (0.93 + wobble(i, 4), 0.90);
    let path = write(
        tmp.path(),
        &report(t, &[("start", &start), ("v6b-s0", &s0), ("v6b-s1", &s1)]),
    );
    let out = compare(&opts(
        &path,
        vec![
            recipe("oc-jepa", &["start"]),
            recipe("v6b", &["v6b-s0", "v6b-s1"]),
        ],
        &[],
    ))
    .unwrap();
    let mean = |f: &dyn Fn(usize) -> f64| (0..t).map(f).sum::<f64>() / t as f64;
    for &k in &HORIZONS {
        let r = &row(&out.json, "v6b", k)["estimates"];
        // by hand: the mean over both seeds and every trajectory
        let gt = 0.5 * (mean(&|i| s0(i, k).0) + mean(&|i| s1(i, k).0));
        assert!((r["gt"]["mean"].as_f64().unwrap() - gt).abs() < 1e-12);
        assert!((r["delta_zero"]["mean"].as_f64().unwrap() - (gt - 0.90)).abs() < 1e-12);
        let pers = mean(&|i| 0.5 + 0.01 * i as f64);
        assert!((r["persistence"]["mean"].as_f64().unwrap() - pers).abs() < 1e-12);
        assert!((r["gt_minus_persistence"]["mean"].as_f64().unwrap() - (gt - pers)).abs() < 1e-12);
        // every interval holds its mean, and counts the pairing unit
        for q in ["gt", "zero", "delta_zero", "gt_minus_persistence"] {
            let e = &r[q];
            let (lo, m, hi) = (
                e["lo"].as_f64().unwrap(),
                e["mean"].as_f64().unwrap(),
                e["hi"].as_f64().unwrap(),
            );
            assert!(lo <= m + 1e-12 && m <= hi + 1e-12, "{q}: {lo} {m} {hi}");
            assert_eq!(e["trajectories"], t);
        }
        assert_eq!(r["gt"]["seeds_a"], 2);
        // a constant has no spread: zero's interval is the point
        assert_eq!(r["zero"]["lo"], r["zero"]["hi"]);
        let start_row = &row(&out.json, "oc-jepa", k);
        assert_eq!(start_row["seeds"], 1);
    }
    // the markdown has one table per horizon and names every recipe
    for k in HORIZONS {
        assert!(out.markdown.contains(&format!("## Horizon k = {k}")));
    }
    assert!(out.markdown.contains("| v6b | 2 |"));
}

#[test]
fn study_compare_resolves_a_known_difference_and_not_a_null_one() {
    let tmp = tempfile::tempdir().unwrap();
    let t = 60;
    // v6e's Δ is v6b's + 0.05 on every trajectory (with noise per seed); v6b-lr5's is v6b's
    let base = |i: usize, s: usize| 0.9 + wobble(i, s);
    let mk = |shift: f64, s: usize| move |i: usize, _k: usize| (base(i, s) + shift, 0.85);
    let (b0, b1, b2) = (mk(0.0, 1), mk(0.0, 2), mk(0.0, 3));
    let (e0, e1, e2) = (mk(0.05, 1), mk(0.05, 2), mk(0.05, 3));
    let path = write(
        tmp.path(),
        &report(
            t,
            &[
                ("b0", &b0),
                ("b1", &b1),
                ("b2", &b2),
                ("e0", &e0),
                ("e1", &e1),
                ("e2", &e2),
                ("l0", &b0),
                ("l1", &b1),
                ("l2", &b2),
            ],
        ),
    );
    let out = compare(&opts(
        &path,
        vec![
            recipe("v6b", &["b0", "b1", "b2"]),
            recipe("v6e", &["e0", "e1", "e2"]),
            recipe("v6b-lr5", &["l0", "l1", "l2"]),
        ],
        &[("v6e", "v6b"), ("v6b-lr5", "v6b"), ("v6b", "v6e")],
    ))
    .unwrap();
    for &k in &HORIZONS {
        let d = diff(&out.json, "v6e", "v6b", k);
        let m = d["difference"]["mean"].as_f64().unwrap();
        assert!((m - 0.05).abs() < 1e-12, "{m}");
        assert_eq!(d["supports"], "a > b");
        assert_eq!(diff(&out.json, "v6b", "v6e", k)["supports"], "a < b");
        let n = diff(&out.json, "v6b-lr5", "v6b", k);
        assert_eq!(n["difference"]["mean"].as_f64().unwrap(), 0.0);
        let (lo, hi) = (
            n["difference"]["lo"].as_f64().unwrap(),
            n["difference"]["hi"].as_f64().unwrap(),
        );
        assert!(lo <= 0.0 && hi >= 0.0, "{lo} {hi}");
        assert!(n["supports"].as_str().unwrap().starts_with("not resolved"));
        assert_eq!(d["difference"]["seeds_a"], 3);
        // the same pair on GT cos@k: v6e's GT is v6b's + 0.05 too (its Zero is the same)
        let g = out.json["differences"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| {
                d["a"] == "v6e" && d["b"] == "v6b" && d["horizon"] == k && d["quantity"] == "gt"
            })
            .unwrap();
        assert!((g["difference"]["mean"].as_f64().unwrap() - 0.05).abs() < 1e-12);
        assert_eq!(g["supports"], "a > b");
        assert_eq!(d["difference"]["trajectories"], t);
    }
    assert!(out.markdown.contains("| v6e | v6b |"));
}

#[test]
fn study_compare_writes_its_outputs_and_they_do_not_depend_on_the_recipe_order() {
    let tmp = tempfile::tempdir().unwrap();
    let a = |i: usize, k: usize| (0.9 + wobble(i, k), 0.8 + wobble(i, 7));
    let b = |i: usize, k: usize| (0.92 + wobble(i, k + 2), 0.8);
    let path = write(tmp.path(), &report(12, &[("a0", &a), ("b0", &b)]));
    let mut o = opts(
        &path,
        vec![recipe("A", &["a0"]), recipe("B", &["b0"])],
        &[("B", "A")],
    );
    o.out = Some(tmp.path().join("out"));
    let first = compare(&o).unwrap();
    for f in ["study.json", "study.md", "figure1_delta_vs_horizon.png"] {
        assert!(tmp.path().join("out").join(f).is_file(), "{f}");
    }
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("out/study.json")).unwrap())
            .unwrap();
    assert_eq!(written, first.json);
    o.recipes.reverse();
    o.out = None;
    let second = compare(&o).unwrap();
    // each number has its own stream, named by recipe position: a recipe's own row may move,
    // but the pair's difference is the pair's (its stream is the pair's position)
    assert_eq!(
        diff(&first.json, "B", "A", 1)["difference"],
        diff(&second.json, "B", "A", 1)["difference"]
    );
}

#[test]
fn study_compare_refuses_bad_reports_and_recipes_naming_the_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let a = |i: usize, _k: usize| (0.9 + wobble(i, 1), 0.8);
    let good = report(4, &[("a0", &a), ("a1", &a)]);
    let path = write(tmp.path(), &good);
    let err = |o: CompareOptions| compare(&o).err().unwrap().to_string();

    let e = err(opts(&path, vec![recipe("v6b", &["a0", "nope"])], &[]));
    assert!(e.contains("\"nope\"") && e.contains("a0"), "{e}");
    let e = err(opts(
        &path,
        vec![recipe("v6b", &["a0"]), recipe("v6e", &["a0"])],
        &[],
    ));
    assert!(e.contains("given twice"), "{e}");
    let e = err(opts(&path, vec![recipe("v6b", &["a0"])], &[("v6b", "v6e")]));
    assert!(e.contains("no recipe named \"v6e\""), "{e}");
    let e = err(opts(
        &path,
        vec![recipe("v6b", &["a0"]), recipe("v6b", &["a1"])],
        &[],
    ));
    assert!(e.contains("named twice"), "{e}");

    // a NaN where a number should be, named by checkpoint, condition, horizon and trajectory
    let mut nan = good.clone();
    nan["per_trajectory"]["checkpoints"]["a1"]["zero"]["5"][2] = Value::Null;
    let p = write(&tmp.path().join(""), &nan);
    let e = err(opts(&p, vec![recipe("v6b", &["a0", "a1"])], &[]));
    assert!(
        e.contains("a1.zero") && e.contains("horizon 5") && e.contains("trajectory 2"),
        "{e}"
    );
    // another report kind; a truncated file; a missing file
    let mut other = good.clone();
    other["report"] = json!("horizon_sweep");
    let p = write(tmp.path(), &other);
    let e = err(opts(&p, vec![recipe("v6b", &["a0"])], &[]));
    assert!(e.contains("not an action-sensitivity report"), "{e}");
    let text = serde_json::to_string(&good).unwrap();
    std::fs::write(&p, &text[..text.len() / 2]).unwrap();
    let e = err(opts(&p, vec![recipe("v6b", &["a0"])], &[]));
    assert!(
        e.contains(p.to_str().unwrap()) && e.contains("not JSON"),
        "{e}"
    );
    let missing = tmp.path().join("missing.json");
    let e = err(opts(&missing, vec![recipe("v6b", &["a0"])], &[]));
    assert!(e.contains(missing.to_str().unwrap()), "{e}");
    // trajectories missing at one horizon
    let mut short = good.clone();
    short["per_trajectory"]["checkpoints"]["a0"]["gt"]["1"] = json!([0.9, 0.9]);
    let p = write(tmp.path(), &short);
    let e = err(opts(&p, vec![recipe("v6b", &["a0"])], &[]));
    assert!(e.contains("a0.gt") && e.contains("horizon 1"), "{e}");
}

/// A sweep over `t` trajectories with fractions 0.5 and 0.8: trajectory i's answer is i % 4;
/// `right(name, f, i)` says whether the checkpoint's logits put the answer first.
fn sweep(t: usize, names: &[&str], right: &dyn Fn(&str, f64, usize) -> bool) -> Value {
    let logits = |ok: bool, i: usize| -> Value {
        let ans = i % 4;
        let mut l = vec![0.0f64; 4];
        // wrong: a distractor ties the answer (a tie counts as wrong) or beats it
        l[ans] = if ok { 2.0 } else { 1.0 };
        l[(ans + 1) % 4] = if ok || i.is_multiple_of(2) { 1.0 } else { 3.0 };
        json!(l)
    };
    let fr = [0.5, 0.8];
    let mut cks = serde_json::Map::new();
    for n in names {
        let mut by_f = serde_json::Map::new();
        for f in fr {
            by_f.insert(
                format!("{f}"),
                json!((0..t)
                    .map(|i| logits(right(n, f, i), i))
                    .collect::<Vec<_>>()),
            );
        }
        cks.insert(n.to_string(), Value::Object(by_f));
    }
    json!({
        "report": "horizon_sweep",
        "config": {"fractions": fr, "chance": 0.25},
        "inputs": {"head": {"file": "head.safetensors", "sha256": "00"}, "manifest_sha256": "00"},
        "trajectories": (0..t).map(|i| json!({"answer": i % 4, "observed": {"0.5": 5, "0.8": 8}})).collect::<Vec<_>>(),
        "logits": {
            "ground_truth": (0..t).map(|i| logits(!i.is_multiple_of(10), i)).collect::<Vec<_>>(),
            "checkpoints": cks,
        },
    })
}

#[test]
fn study_compare_sweep_is_accuracy_per_recipe_paired_against_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let t = 40;
    let a = |i: usize, _k: usize| (0.9 + wobble(i, 1), 0.8);
    let rpath = write(tmp.path(), &report(4, &[("s", &a), ("e0", &a), ("e1", &a)]));
    // the start is right on half the trajectories at f = 0.5; e0 and e1 wherever GT is, at 0.8
    let right = |n: &str, f: f64, i: usize| match (n, f) {
        ("s", 0.5) => i.is_multiple_of(2),
        (_, 0.8) => !i.is_multiple_of(10),
        _ => i.is_multiple_of(4),
    };
    let spath = tmp.path().join("sweep.json");
    std::fs::write(
        &spath,
        serde_json::to_string(&sweep(t, &["s", "e0", "e1"], &right)).unwrap(),
    )
    .unwrap();
    let mut o = opts(
        &rpath,
        vec![recipe("oc-jepa", &["s"]), recipe("v6e", &["e0", "e1"])],
        &[("v6e", "oc-jepa")],
    );
    o.sweep = Some(spath.clone());
    o.out = Some(tmp.path().join("out"));
    let out = compare(&o).unwrap();
    let sw = &out.json["sweep"];
    assert_eq!(sw["trajectories"], t);
    assert!((sw["ground_truth"]["mean"].as_f64().unwrap() - 0.9).abs() < 1e-12);
    let row = |r: &str, f: f64| {
        sw["table"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["recipe"] == r && x["fraction"].as_f64() == Some(f))
            .unwrap()
            .clone()
    };
    let s5 = row("oc-jepa", 0.5);
    assert!((s5["accuracy"]["mean"].as_f64().unwrap() - 0.5).abs() < 1e-12);
    assert!((s5["minus_ground_truth"]["mean"].as_f64().unwrap() + 0.4).abs() < 1e-12);
    assert_eq!(s5["supports"], "a < b");
    assert!((s5["predicted_percent"].as_f64().unwrap() - 50.0).abs() < 1e-9);
    // equal to ground truth on every trajectory: the difference is exactly 0, not resolved
    let e8 = row("v6e", 0.8);
    assert_eq!(e8["minus_ground_truth"]["mean"].as_f64().unwrap(), 0.0);
    assert_eq!(e8["minus_ground_truth"]["lo"].as_f64().unwrap(), 0.0);
    assert!(e8["supports"].as_str().unwrap().starts_with("not resolved"));
    // the pair on the sweep at 0.5: v6e right on 1 trajectory in 4, the start on 1 in 2
    let pair = sw["differences"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["a"] == "v6e" && d["b"] == "oc-jepa" && d["fraction"].as_f64() == Some(0.5))
        .unwrap()
        .clone();
    assert!((pair["difference"]["mean"].as_f64().unwrap() + 0.25).abs() < 1e-12);
    assert_eq!(pair["supports"], "a < b");
    assert!(tmp.path().join("out/figure3_task_match.png").is_file());
    assert!(out.markdown.contains("## Figure 3"));

    // a recipe the sweep did not score is named
    let mut bad = sweep(t, &["s", "e0"], &right);
    std::fs::write(&spath, serde_json::to_string(&bad).unwrap()).unwrap();
    o.out = None;
    let e = compare(&o).err().unwrap().to_string();
    assert!(e.contains("\"e1\"") && e.contains("sweep"), "{e}");
    // a NaN logit is named by checkpoint, fraction and trajectory
    bad["logits"]["checkpoints"]["e0"]["0.8"][3][1] = Value::Null;
    bad["logits"]["checkpoints"]["e1"] = bad["logits"]["checkpoints"]["e0"].clone();
    std::fs::write(&spath, serde_json::to_string(&bad).unwrap()).unwrap();
    let e = compare(&o).err().unwrap().to_string();
    assert!(e.contains("e0.0.8") && e.contains("trajectory 3"), "{e}");
    // an action-sensitivity report given as the sweep
    o.sweep = Some(rpath.clone());
    let e = compare(&o).err().unwrap().to_string();
    assert!(e.contains("not a horizon sweep"), "{e}");
}
