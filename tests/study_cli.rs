//! `ljepa study splits` / `ljepa study check-leaks` end to end on a tiny study, and `ljepa
//! extract --split-role` on the folders it writes: a study's test set extracted as a whole is
//! all test, its fine-tuning set all train, and the default split is untouched.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use libero_jepa::data::slots::Manifest;
use libero_jepa::data::splits::{Role, SplitManifest, SET_RECORD, SPLITS_NAME};
use serde_json::Value;

/// Runs `ljepa args`; (exit code, stderr).
fn ljepa(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(ljepa_bin())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Two tasks, two demos per set (three test demos): the study's sets (finetune, test; aloe and
/// family-test with the family's four tasks) and the committed weights' sets cut to their first
/// three demos (`--first-demos 3`).
fn tiny_splits(out: &Path) -> Vec<String> {
    [
        "study",
        "splits",
        "--out",
        p(out),
        "--tasks",
        "2",
        "--finetune-demos",
        "2",
        "--aloe-demos",
        "2",
        "--test-demos",
        "3",
        "--family-test-demos",
        "2",
        "--min-steps",
        "24",
        "--max-steps",
        "32",
        "--first-demos",
        "3",
        "--no-truth",
        "--no-progress",
    ]
    .map(String::from)
    .to_vec()
}

fn run(args: &[String]) -> (Option<i32>, String) {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    ljepa(&a)
}

/// Every file under `dir` (relative path → bytes).
fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let path = e.path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(dir).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

#[test]
fn study_splits_writes_a_clean_study_and_check_leaks_finds_a_planted_leak() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("study");
    // the committed weights' sets written too (`--with-committed`): the leak checks below read
    // them instead of synthesising them each time
    let splits_cmd = || {
        let mut a = tiny_splits(&out);
        a.push("--with-committed".into());
        a
    };
    let (code, err) = run(&splits_cmd());
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("7 written, 0 already there"), "{err}");
    assert!(err.contains("0 leak(s) found"), "{err}");

    // the manifest: every role, the study's sizes, the committed sets cut to three demos
    let m = SplitManifest::read(&out.join(SPLITS_NAME)).unwrap();
    let set = |role: Role| m.sets_of(role).next().unwrap();
    assert_eq!(
        [Role::Finetune, Role::Aloe, Role::Test].map(|r| (set(r).synth.tasks, set(r).synth.demos)),
        [(2, 2), (4, 2), (2, 3)]
    );
    assert_eq!(set(Role::Encoder).synth.demos, 3);
    assert_eq!(set(Role::Predictor).synth.demos, 3);
    // one folder per study set, holding the set's task files and its record; nothing else
    let mut top: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    top.sort();
    assert_eq!(
        top,
        [
            "aloe",
            "encoder-train",
            "encoder-val",
            "family-test",
            "finetune",
            "predictor-pretrain",
            SPLITS_NAME,
            "test"
        ]
    );
    for role in Role::ALL {
        for s in m.sets_of(role) {
            for stream in &s.streams {
                assert!(
                    out.join(&s.name).join(&stream.file).is_file(),
                    "{}",
                    stream.file
                );
            }
            assert!(out.join(&s.name).join(SET_RECORD).is_file());
        }
    }

    // a rerun writes nothing; another size in the same folder is refused, naming the manifest
    let before = tree(&out);
    let (code, err) = run(&splits_cmd());
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("0 written, 7 already there"), "{err}");
    assert_eq!(tree(&out), before, "a rerun rewrote files");
    let mut other = splits_cmd();
    let i = other.iter().position(|a| a == "--test-demos").unwrap();
    other[i + 1] = "2".into();
    let (code, err) = run(&other);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains(p(&out.join(SPLITS_NAME))), "{err}");
    assert!(err.contains("another split manifest"), "{err}");
    // a set interrupted mid-write (its partial folder) is written again on resume
    std::fs::rename(out.join("aloe"), out.join(".partial-aloe")).unwrap();
    let (code, err) = run(&splits_cmd());
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("1 written, 6 already there"), "{err}");
    assert_eq!(tree(&out), before);

    // check-leaks alone: the summary
    let splits = out.join(SPLITS_NAME);
    let (code, err) = ljepa(&["study", "check-leaks", "--splits", p(&splits)]);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("14 test demos checked against 5 training sets"),
        "{err}"
    );
    assert!(err.contains("0 leak(s) found"), "{err}");

    // plant a leak: the test set's first task file copied over the fine-tuning set's file of the
    // same task (same name: the sets have the same tasks at the same positions)
    let file = &set(Role::Test).streams[0].file;
    std::fs::copy(out.join("test").join(file), out.join("finetune").join(file)).unwrap();
    let (code, err) = ljepa(&["study", "check-leaks", "--splits", p(&splits)]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("3 leak(s) found"), "{err}");
    let named = format!("test/{file} demo_0 is in the finetune set as finetune/{file} demo_0");
    assert!(err.contains(&named), "{err}");
    assert!(err.contains("the same actions"), "{err}");
    assert!(err.contains(p(&splits)), "{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1);
    // `study splits` checks too, and fails the same way (the set's record is unchanged)
    let (code, err) = run(&splits_cmd());
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains(&named), "{err}");
}

fn extract(data: &Path, out: &Path, extra: &[&str]) -> (Option<i32>, String) {
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let mut args = vec![
        "extract",
        "--encoder",
        p(&enc),
        "--data",
        p(data),
        "--out",
        p(out),
        "--no-progress",
    ];
    args.extend_from_slice(extra);
    ljepa(&args)
}

fn manifest_json(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn extract_split_role_test_and_train_take_every_demo_and_the_default_is_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("study");
    let (code, err) = run(&tiny_splits(&study));
    assert_eq!(code, Some(0), "{err}");
    let test_data = study.join("test");

    // the default and `--split-role both`: the same bytes, and today's rule (1 of 3 demos)
    let (default, both) = (tmp.path().join("default"), tmp.path().join("both"));
    let (code, err) = extract(&test_data, &default, &[]);
    assert_eq!(code, Some(0), "{err}");
    let (code, err) = extract(&test_data, &both, &["--split-role", "both"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(tree(&default), tree(&both));
    let d = manifest_json(&default);
    assert!(d.get("split_role").is_none(), "the default records no role");
    assert!(d["split_rule"]
        .as_str()
        .unwrap()
        .starts_with("per task, the last ceil(0.1"));
    assert_eq!(d["stats"]["split"], "train");
    for t in d["tasks"].as_array().unwrap() {
        assert_eq!(
            (t["train"].clone(), t["test"].clone()),
            (serde_json::json!([0, 1]), serde_json::json!([2]))
        );
    }
    // no output file of the default has the attribute
    for (rel, _) in tree(&default) {
        if rel.extension().is_some_and(|e| e == "hdf5") {
            let f = hdf5::File::open(default.join(&rel)).unwrap();
            assert!(f.attr("split_role").is_err(), "{}", rel.display());
        }
    }

    // --split-role test: every demo is test, recorded; the statistics are the test demos' own
    let test = tmp.path().join("test");
    let (code, err) = extract(&test_data, &test, &["--split-role", "test"]);
    assert_eq!(code, Some(0), "{err}");
    let t = manifest_json(&test);
    assert_eq!(t["split_role"], "test");
    assert_eq!(t["stats"]["split"], "test");
    assert_eq!(t["totals"]["test_demos"], 6);
    assert_eq!(t["totals"]["train_demos"], 0);
    let m = Manifest::open(&test).unwrap();
    for task in &m.tasks {
        assert_eq!(
            (task.train.clone(), task.test.clone()),
            (vec![], vec![0, 1, 2])
        );
    }
    assert!(m.action_stats.std.iter().all(|s| s.is_finite() && *s > 0.0));
    // the slots themselves are those of the default extraction (the role changes no number)
    for task in &m.tasks {
        let a = hdf5::File::open(default.join(&task.file)).unwrap();
        let b = hdf5::File::open(test.join(&task.file)).unwrap();
        for demo in 0..3 {
            let read = |f: &hdf5::File| -> Vec<f32> {
                f.dataset(&format!("data/demo_{demo}/slots"))
                    .unwrap()
                    .read_raw()
                    .unwrap()
            };
            assert_eq!(read(&a), read(&b));
        }
    }

    // --split-role train on the fine-tuning set: every demo is train
    let train = tmp.path().join("train");
    let (code, err) = extract(&study.join("finetune"), &train, &["--split-role", "train"]);
    assert_eq!(code, Some(0), "{err}");
    let m = Manifest::open(&train).unwrap();
    assert_eq!(m.raw["split_role"], "train");
    for task in &m.tasks {
        assert_eq!(
            (task.train.clone(), task.test.clone()),
            (vec![0, 1], vec![])
        );
    }

    // a folder of one role is not finished with another: its files are refused
    let (code, err) = extract(&test_data, &default, &["--split-role", "test"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("other settings"), "{err}");
}

#[test]
fn extract_stats_from_gives_a_test_set_the_fine_tuning_sets_statistics() {
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("study");
    let (code, err) = run(&tiny_splits(&study));
    assert_eq!(code, Some(0), "{err}");
    let finetune = tmp.path().join("finetune");
    let (code, err) = extract(&study.join("finetune"), &finetune, &[]);
    assert_eq!(code, Some(0), "{err}");
    let own = tmp.path().join("own");
    let (code, err) = extract(&study.join("test"), &own, &["--split-role", "test"]);
    assert_eq!(code, Some(0), "{err}");
    let taken = tmp.path().join("taken");
    let (code, err) = extract(
        &study.join("test"),
        &taken,
        &["--split-role", "test", "--stats-from", p(&finetune)],
    );
    assert_eq!(code, Some(0), "{err}");

    let (f, o, t) = (
        manifest_json(&finetune),
        manifest_json(&own),
        manifest_json(&taken),
    );
    // the statistics are the fine-tuning set's, bit for bit, with where they came from
    assert_eq!(t["stats"]["action"], f["stats"]["action"]);
    assert_eq!(t["stats"]["proprio"], f["stats"]["proprio"]);
    assert_ne!(t["stats"]["action"], o["stats"]["action"]);
    assert_eq!(t["stats"]["split"], "stats-from");
    assert_eq!(t["stats"]["from"]["split"], "train");
    let fm = Manifest::open(&finetune).unwrap();
    assert_eq!(t["stats"]["from"]["manifest_sha256"], fm.sha256.as_str());
    // and they are what a reader of the test folder normalises with; nothing else changed
    let m = Manifest::open(&taken).unwrap();
    assert_eq!(m.action_stats.mean, fm.action_stats.mean);
    assert_eq!(m.proprio_stats.std, fm.proprio_stats.std);
    assert_eq!(t["tasks"], o["tasks"]);

    // a source of another frameskip cannot normalise these actions: refused, naming it
    let k2 = tmp.path().join("k2");
    let (code, err) = extract(&study.join("finetune"), &k2, &["--frameskip", "2"]);
    assert_eq!(code, Some(0), "{err}");
    let refused = tmp.path().join("refused");
    let (code, err) = extract(
        &study.join("test"),
        &refused,
        &["--split-role", "test", "--stats-from", p(&k2)],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("frameskip 2") && err.contains(p(&k2)), "{err}");
    assert!(!refused.join("manifest.json").exists());
    // and a folder with no manifest is named
    let (code, err) = extract(
        &study.join("test"),
        &refused,
        &["--split-role", "test", "--stats-from", p(&study)],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--stats-from"), "{err}");
}
