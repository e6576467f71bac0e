//! `ljepa extract` on synthetic LIBERO files with the tiny encoder: the outputs (checked with
//! h5py against the sources), the slots (against the encoder run directly), shards, bad files,
//! skipping finished work, and kill -9 at arbitrary moments followed by a resume.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::Device;
use libero_jepa::data::extract::{demo_seed, kept_frames, shard_indices, test_count, Shard};
use libero_jepa::data::libero::{Flip, TaskFile};
use libero_jepa::data::preprocess::preprocess_rgb;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::util::seeded_normal;
use ndarray::Array3;

fn encoder() -> PathBuf {
    common::fixture_dir("tiny", "encoder").join("encoder_hf.safetensors")
}

/// Synthetic data, written by a child process: HDF5 opens files without O_CLOEXEC, so a file
/// written inside this (multi-threaded) test process could leak its lock into a child that
/// another test spawns at that moment.
fn synth(dir: &Path, tasks: usize) -> PathBuf {
    let data = dir.join("data");
    let t = tasks.to_string();
    let (ok, _, err) = common::run_ljepa(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--tasks",
        &t,
        "--demos",
        "11",
        "--seed",
        "1",
        "--min-steps",
        "9",
        "--max-steps",
        "26",
    ]);
    assert!(ok, "{err}");
    data
}

fn extract_args<'a>(data: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "extract",
        "--encoder",
        encoder().to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
        "--batch",
        "5",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn extract(data: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let args = extract_args(data, out, extra);
    let (ok, _, err) = common::run_ljepa(&args.iter().map(String::as_str).collect::<Vec<_>>());
    (ok, err)
}

/// Every file under `dir` (relative path → bytes).
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(dir, dir, &mut m);
    m
}

/// Relative paths of the files under `dir` while another process may be writing there: entries
/// that vanish between listing and looking (a temporary file renamed into place) are skipped,
/// and nothing is read.
fn live_file_names(dir: &Path) -> Vec<String> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(d) else {
            return; // the folder itself went away
        };
        for e in entries.flatten() {
            let p = e.path();
            match std::fs::metadata(&p) {
                Ok(m) if m.is_dir() => walk(root, &p, out),
                Ok(_) => out.push(p.strip_prefix(root).unwrap().display().to_string()),
                Err(_) => {}
            }
        }
    }
    let mut v = vec![];
    walk(dir, dir, &mut v);
    v
}

fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    assert_eq!(
        ta.keys().collect::<Vec<_>>(),
        tb.keys().collect::<Vec<_>>(),
        "different files"
    );
    for (k, v) in &ta {
        assert!(
            v == &tb[k],
            "{k} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

const OUTPUT_CHECK: &str = r#"
import sys, os, json, glob, math
import h5py, numpy as np
data, out = sys.argv[1], sys.argv[2]
K = 4
m = json.load(open(os.path.join(out, "manifest.json")))
assert m["format"] == "ljepa-slots-manifest" and m["format_version"] == 1
assert m["frameskip"] == K and m["action_dim"] == 28 and m["proprio_dim"] == 8 and m["flip"] == "vertical" and m["action_offset"] == "auto"
assert m["num_slots"] == 3 and m["slot_dim"] == 16 and m["seed"] == 0
srcs = sorted(os.path.relpath(p, data) for p in glob.glob(os.path.join(data, "*", "*.hdf5")))
assert [t["source_file"] for t in m["tasks"]] == srcs, ([t["source_file"] for t in m["tasks"]], srcs)
acts, props = [], []
for t in m["tasks"]:
    src = h5py.File(os.path.join(data, t["source_file"]), "r")
    o = h5py.File(os.path.join(out, t["output_file"]), "r")
    for a in ["encoder_sha256", "encoder_config", "encoder_file", "source_file", "source_sha256", "task_name", "language", "flip"]:
        assert isinstance(o.attrs[a], str), a
    assert int(o.attrs["frameskip"]) == K and int(o.attrs["seed"]) == 0 and o.attrs["format"] == "ljepa-slots"
    assert o.attrs["source_file"] == t["source_file"]
    assert o.attrs["language"] == t["language"] == json.loads(src["data"].attrs["problem_info"])["language_instruction"]
    json.loads(o.attrs["encoder_config"])
    keys = sorted(src["data"].keys(), key=lambda k: int(k[5:]))
    assert sorted(o["data"].keys(), key=lambda k: int(k[5:])) == keys
    n = len(keys); n_test = min(math.ceil(n * 0.1), n - 1)
    assert t["test"] == [int(k[5:]) for k in keys[n - n_test:]] and t["train"] == [int(k[5:]) for k in keys[:n - n_test]]
    # released files: actions from kept frame f to f+K are steps f+1 .. f+K (offset by variant)
    off = t["action_offset"]
    assert off == 1 and int(o.attrs["action_offset"]) == 1 and o.attrs["action_offset_setting"] == "auto"
    for k in keys:
        s, g = src["data"][k], o["data"][k]
        T = s["actions"].shape[0]; Tp = (T - off) // K
        assert g["slots"].shape == (Tp, 3, 16) and g["slots"].dtype == np.float32, g["slots"].shape
        assert np.isfinite(g["slots"][()]).all()
        fi = g["frame_index"][()]
        np.testing.assert_array_equal(fi, np.arange(Tp) * K)
        a = s["actions"][()]
        want = np.stack([a[f + off:f + off + K].reshape(-1) for f in fi]).astype(np.float32)
        assert g["actions"].shape == (Tp, 28) and g["actions"].dtype == np.float32
        np.testing.assert_array_equal(g["actions"][()], want)
        ob = s["obs"]
        p = np.hstack([ob["ee_pos"][()], ob["ee_ori"][()], ob["gripper_states"][()]])[fi].astype(np.float32)
        np.testing.assert_array_equal(g["proprio"][()], p)
        assert g.attrs["source_demo"] == k and int(g.attrs["demo_index"]) == int(k[5:])
        assert int(g.attrs["num_samples"]) == T and int(g.attrs["num_frames"]) == Tp
        split = "test" if int(k[5:]) in t["test"] else "train"
        assert g.attrs["split"] == split
        if split == "train":
            acts.append(g["actions"][()].astype(np.float64)); props.append(g["proprio"][()].astype(np.float64))
acts, props = np.concatenate(acts), np.concatenate(props)
st = m["stats"]
assert st["action"]["count"] == len(acts) and st["proprio"]["count"] == len(props)
np.testing.assert_allclose(st["action"]["mean"], acts.mean(0), rtol=1e-9, atol=1e-12)
np.testing.assert_allclose(st["action"]["std"], acts.std(0), rtol=1e-6, atol=1e-9)
np.testing.assert_allclose(st["proprio"]["mean"], props.mean(0), rtol=1e-9, atol=1e-12)
np.testing.assert_allclose(st["proprio"]["std"], props.std(0), rtol=1e-6, atol=1e-9)
assert m["totals"]["demos"] == sum(t["num_demos"] for t in m["tasks"])
print("outputs ok")
"#;

#[test]
fn outputs_and_manifest_per_h5py() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 2);
    let out = dir.path().join("out");
    let (ok, err) = extract(&data, &out, &[]);
    assert!(ok, "{err}");
    assert!(
        err.contains("frames/s") && err.contains("backbone"),
        "no summary: {err}"
    );
    let script = dir.path().join("check.py");
    std::fs::write(&script, OUTPUT_CHECK).unwrap();
    let o = Command::new(common::python())
        .arg(&script)
        .arg(&data)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "h5py check failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!out.join(".partial").exists(), "partial files left behind");
}

#[test]
fn slots_equal_the_encoder_run_directly() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1);
    let out = dir.path().join("out");
    let (ok, err) = extract(&data, &out, &["--seed", "7"]);
    assert!(ok, "{err}");
    let src = std::fs::read_dir(data.join("libero_10"))
        .unwrap()
        .map(|e| e.unwrap().path())
        // the task file, not its ground-truth side file (.truth.h5)
        .find(|p| p.extension().is_some_and(|x| x == "hdf5"))
        .unwrap();
    let rel = src.strip_prefix(&data).unwrap().display().to_string();
    let task = TaskFile::open(&src).unwrap();
    let model = VideoSaur::load(&encoder(), &Device::Cpu).unwrap();
    let c = &model.cfg;
    let o = hdf5::File::open(out.join(&rel)).unwrap();
    for d in [&task.demos[0], &task.demos[10]] {
        // released files: offset 1 by variant
        let frames = kept_frames(d.len, 4, 1);
        let demo = task.read_demo(d, &frames, Flip::Vertical).unwrap();
        let x = preprocess_rgb(
            &demo.rgb,
            (frames.len(), 128, 128),
            c.image_size,
            c.image_mean,
            c.image_std,
            &Device::Cpu,
        )
        .unwrap()
        .unsqueeze(0)
        .unwrap();
        let name = src.file_name().unwrap().to_str().unwrap();
        let noise = seeded_normal(
            demo_seed(7, name, d.index),
            &[1, c.num_slots, c.slot_dim],
            &Device::Cpu,
        )
        .unwrap();
        let want = model
            .encode(&x, &noise, EncodeOptions::default())
            .unwrap()
            .slots
            .squeeze(0)
            .unwrap();
        let got: Array3<f32> = o
            .dataset(&format!("data/{}/slots", d.key))
            .unwrap()
            .read()
            .unwrap();
        let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let diff = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert_eq!(got.len(), want.len());
        assert!(diff < 1e-5, "{}: slots differ by {diff}", d.key);
    }
    // the seed reaches the noise: another seed gives other slots
    let out2 = dir.path().join("out2");
    assert!(extract(&data, &out2, &["--seed", "8"]).0);
    let a: Vec<f32> = o.dataset("data/demo_0/slots").unwrap().read_raw().unwrap();
    let b: Vec<f32> = hdf5::File::open(out2.join(&rel))
        .unwrap()
        .dataset("data/demo_0/slots")
        .unwrap()
        .read_raw()
        .unwrap();
    assert_ne!(a, b);
    // the output folder may not be the data folder
    let (ok, err) = extract(&data, &data, &[]);
    assert!(!ok && err.contains("is the data folder"), "{err}");
}

#[test]
fn shards_partition_every_file_exactly_once() {
    for n in 0..23 {
        for count in 1..7 {
            let mut seen = vec![0; n];
            for index in 0..count {
                for i in shard_indices(n, Shard { index, count }) {
                    seen[i] += 1;
                }
            }
            assert!(seen.iter().all(|&c| c == 1), "n={n} N={count}: {seen:?}");
        }
    }
    assert!(
        "3/3".parse::<Shard>().is_err()
            && "1/0".parse::<Shard>().is_err()
            && "x".parse::<Shard>().is_err()
    );
    assert_eq!(
        "2/5".parse::<Shard>().unwrap(),
        Shard { index: 2, count: 5 }
    );
    assert_eq!(test_count(50), 5);
    assert_eq!(test_count(11), 2);
    assert_eq!(test_count(1), 0);

    // Three task files, two shards into one folder: the manifest appears with the last shard,
    // and everything equals a single unsharded run.
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 3);
    let single = dir.path().join("single");
    assert!(extract(&data, &single, &[]).0);
    let out = dir.path().join("sharded");
    let (ok, err) = extract(&data, &out, &["--shard", "1/2"]);
    assert!(ok, "{err}");
    assert!(
        !out.join("manifest.json").exists(),
        "manifest written before all shards finished"
    );
    let outputs = |d: &Path| tree(d).keys().filter(|k| k.ends_with(".hdf5")).count();
    assert_eq!(outputs(&out), 1);
    let (ok, err) = extract(&data, &out, &["--shard", "0/2"]);
    assert!(ok, "{err}");
    assert_eq!(outputs(&out), 3);
    assert!(out.join("manifest.json").exists());
    assert_same_tree(&single, &out);
}

#[test]
fn bad_files_are_reported_and_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 2);
    let bad1 =
        data.join("libero_90/KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet_demo.hdf5");
    std::fs::write(&bad1, b"truncated download").unwrap();
    let good = std::fs::read_dir(data.join("libero_10"))
        .unwrap()
        .map(|e| e.unwrap().path())
        // the task file, not its ground-truth side file (.truth.h5)
        .find(|p| p.extension().is_some_and(|x| x == "hdf5"))
        .unwrap();
    let bad2 = data.join("libero_90/KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5");
    std::fs::copy(&good, &bad2).unwrap();
    // edited in a child process, for the same reason as in `synth`
    let st = Command::new(common::python())
        .args(["-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'a'); del f['data/demo_4/actions']; f.close()"])
        .arg(&bad2)
        .status()
        .unwrap();
    assert!(st.success());
    let out = dir.path().join("out");
    let (ok, err) = extract(&data, &out, &[]);
    assert!(!ok, "must exit non-zero");
    assert!(err.contains("2 task file(s) failed"), "{err}");
    assert!(
        err.contains("KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet_demo.hdf5"),
        "{err}"
    );
    assert!(
        err.contains("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5") && err.contains("data/demo_4"),
        "{err}"
    );
    let t = tree(&out);
    let done: Vec<&String> = t.keys().filter(|k| k.ends_with(".hdf5")).collect();
    assert_eq!(done.len(), 2, "the good files must be processed: {done:?}");
    assert!(!out.join("manifest.json").exists());
    // once the bad files are gone, a rerun only builds the manifest
    std::fs::remove_file(&bad1).unwrap();
    std::fs::remove_file(&bad2).unwrap();
    let (ok, err) = extract(&data, &out, &[]);
    assert!(ok, "{err}");
    assert!(err.contains("0 done now, 2 already done"), "{err}");
    assert!(out.join("manifest.json").exists());
}

#[test]
fn finished_files_are_kept_unless_forced_and_settings_never_mix() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1);
    let out = dir.path().join("out");
    assert!(extract(&data, &out, &[]).0);
    let first = tree(&out);
    let f = out.join(first.keys().find(|k| k.ends_with(".hdf5")).unwrap());
    let mtime = std::fs::metadata(&f).unwrap().modified().unwrap();
    let (ok, err) = extract(&data, &out, &[]);
    assert!(ok && err.contains("0 done now, 1 already done"), "{err}");
    assert_eq!(
        std::fs::metadata(&f).unwrap().modified().unwrap(),
        mtime,
        "a finished file was rewritten"
    );
    let (ok, err) = extract(&data, &out, &["--force"]);
    assert!(ok && err.contains("1 done now"), "{err}");
    assert_eq!(tree(&out), first, "a forced redo must give the same bytes");
    // another seed into the same folder is refused instead of silently mixing
    let (ok, err) = extract(&data, &out, &["--seed", "3"]);
    assert!(!ok && err.contains("made with other settings"), "{err}");
}

fn spawn(data: &Path, out: &Path, pause_ms: u64, log: &Path) -> Child {
    let pause = pause_ms.to_string();
    let args = extract_args(data, out, &["--pause-per-demo-ms", &pause]);
    Command::new(common::ljepa_bin())
        .args(&args)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::new();
    let mut esc = false;
    for c in s.chars() {
        match (esc, c) {
            (false, '\x1b') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => out.push(c),
        }
    }
    out
}

fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "gave up waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// SIGKILL (`kill -9`); panics if the child had already finished, which would void the test.
fn kill9(mut c: Child, when: &str) {
    assert!(
        c.try_wait().unwrap().is_none(),
        "the run finished before the kill {when}"
    );
    c.kill().unwrap();
    let st = c.wait().unwrap();
    assert!(!st.success(), "killed run reported success");
}

#[test]
fn kill_9_at_any_moment_then_resume_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 3);
    let reference = dir.path().join("reference");
    let (ok, err) = extract(&data, &reference, &[]);
    assert!(ok, "{err}");

    let out = dir.path().join("out");
    // polled while the extraction runs, so through `live_file_names` (a full `tree` read raced
    // with files being renamed into place)
    let finished = |out: &Path| -> usize {
        live_file_names(out)
            .iter()
            .filter(|k| k.ends_with(".hdf5") && !k.starts_with(".partial"))
            .count()
    };
    let partials = |out: &Path| -> usize {
        live_file_names(&out.join(".partial"))
            .iter()
            .filter(|k| k.ends_with(".safetensors"))
            .count()
    };
    // 1. killed in the middle of the first task file, after some demos are finished
    let log = dir.path().join("log.txt");
    let c = spawn(&data, &out, 40, &log);
    wait_for("the first finished demo", || partials(&out) >= 2);
    kill9(c, "inside the first task");
    assert_eq!(finished(&out), 0);
    let kept = partials(&out);
    // 2. resumed, killed right after the first task file went into place
    let c = spawn(&data, &out, 40, &log);
    wait_for("the first finished task file", || {
        finished(&out) >= 1
            && std::fs::read_to_string(&log)
                .unwrap_or_default()
                .contains("task done")
    });
    kill9(c, "after the first task");
    // the demos finished before the first kill were taken over, not encoded again
    let text = strip_ansi(&std::fs::read_to_string(&log).unwrap());
    let resumed: usize = text
        .lines()
        .find(|l| l.contains("task done"))
        .and_then(|l| l.split("resumed_demos=").nth(1))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no task-done line in {text}"));
    assert!(
        resumed >= kept.min(11) && resumed > 0,
        "resumed {resumed} of {kept} finished demos"
    );
    // 3. resumed, killed at arbitrary moments (partial writes of demos or outputs included)
    for ms in [150u64, 420, 90] {
        let c = spawn(&data, &out, 40, &log);
        std::thread::sleep(Duration::from_millis(ms));
        if finished(&out) == 3 {
            break;
        }
        kill9(c, "at an arbitrary moment");
    }
    // 4. the rerun finishes the job
    let (ok, err) = extract(&data, &out, &[]);
    assert!(ok, "{err}");
    assert!(err.contains("already done"), "{err}");
    assert!(!out.join(".partial").exists(), "partial files left behind");
    let stray: Vec<String> = tree(&out)
        .into_keys()
        .filter(|k| k.ends_with(".tmp"))
        .collect();
    assert!(stray.is_empty(), "temporaries left behind: {stray:?}");
    assert_same_tree(&reference, &out);
}

#[test]
fn openvla_re_renders_extract_with_their_demo_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (ok, _, err) = common::run_ljepa(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--tasks",
        "1",
        "--demos",
        "5",
        "--variant",
        "openvla",
        "--min-steps",
        "8",
        "--max-steps",
        "12",
        "--image-size",
        "64",
    ]);
    assert!(ok, "{err}");
    let out = dir.path().join("out");
    let (ok, err) = extract(&data, &out, &["--flip", "rotate180"]);
    assert!(ok, "{err}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let t = &m["tasks"][0];
    // demos 0, 1, 2, 4, 5 (3 was dropped by the re-render): the last one by number is the test demo
    assert_eq!(t["train"], serde_json::json!([0, 1, 2, 4]));
    assert_eq!(t["test"], serde_json::json!([5]));
    assert_eq!(t["language_stored"], "");
    assert_eq!(m["flip"], "rotate180");
    // a re-render records the observation before stepping: offset 0 by variant
    assert_eq!(t["action_offset"], 0);
    assert_eq!(m["action_offset"], "auto");
    // an explicit offset overrides the variant, and is recorded as the setting
    let out1 = dir.path().join("out1");
    let (ok, err) = extract(
        &data,
        &out1,
        &["--flip", "rotate180", "--action-offset", "1"],
    );
    assert!(ok, "{err}");
    let m1: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out1.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(m1["tasks"][0]["action_offset"], 1);
    assert_eq!(m1["action_offset"], 1);
}

/// Every point where the job makes progress durable (each demo's cache file before and after its
/// rename, each task file before and after its rename and after its caches are cleared, the
/// manifest), crashed at (abort: no clean-up, as under kill -9), then rerun: the rerun ends
/// with the same bytes as an uninterrupted run and nothing else in the folder. The point after
/// the last demo's cache of a task, before the task file is renamed, is the one where a rerun
/// used to panic (every demo cached, so the encoder was never loaded).
#[test]
fn crashed_at_every_durable_point_then_rerun_ends_identical() {
    let crashing = common::crash_points_bin();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (ok, _, err) = common::run_ljepa(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--tasks",
        "2",
        "--demos",
        "3",
        "--seed",
        "1",
        "--min-steps",
        "9",
        "--max-steps",
        "14",
    ]);
    assert!(ok, "{err}");
    let reference = dir.path().join("reference");
    let log = dir.path().join("points.log");
    let o = Command::new(&crashing)
        .args(extract_args(&data, &reference, &[]))
        .env("LJEPA_CRASH_LOG", &log)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let points: Vec<String> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    assert!(
        points.iter().any(|p| p == "renamed:demo_2.safetensors#1")
            && points
                .iter()
                .filter(|p| p.starts_with("write:") && p.ends_with(".hdf5#1"))
                .count()
                == 2
            && points.iter().any(|p| p == "write:manifest.json#1"),
        "{points:?}"
    );
    for point in &points {
        let out = dir.path().join("out");
        let o = Command::new(&crashing)
            .args(extract_args(&data, &out, &[]))
            .env("LJEPA_CRASH_AT", point)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{point}: the run did not crash there");
        let (ok, err) = extract(&data, &out, &[]);
        assert!(ok, "{point}: the rerun failed: {err}");
        assert_same_tree(&reference, &out);
        std::fs::remove_dir_all(&out).unwrap();
    }
}

/// Two runs into one output folder: the second leaves the task the first is working on alone
/// (its lock names the first run's process), does the other, and the folder ends as one run's.
#[test]
fn concurrent_runs_into_one_folder_leave_each_other_alone() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 2);
    let reference = dir.path().join("reference");
    let (ok, err) = extract(&data, &reference, &[]);
    assert!(ok, "{err}");
    let out = dir.path().join("out");
    let log = dir.path().join("first.log");
    let mut first = spawn(&data, &out, 150, &log);
    wait_for("the first run's first cached demo", || {
        live_file_names(&out.join(".partial"))
            .iter()
            .any(|k| k.ends_with(".safetensors"))
    });
    let (ok, err) = extract(&data, &out, &[]);
    assert!(ok, "{err}");
    assert!(
        err.contains("1 left to another run") && err.contains(&format!("pid {}", first.id())),
        "{err}"
    );
    let st = first.wait().unwrap();
    assert!(
        st.success(),
        "the first run failed: {}",
        std::fs::read_to_string(&log).unwrap()
    );
    assert_same_tree(&reference, &out);
}
