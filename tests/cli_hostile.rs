//! No panic is reachable from the command line. Every subcommand is driven with malformed inputs
//! and options (missing, empty, truncated, garbage and oversized files, files of the wrong kind,
//! zero-size and NaN tensors, wrong dtypes and shapes, hand-edited manifests, models that do not
//! fit the data, zero, negative, NaN and out-of-range options, outputs that cannot be written).
//! Each must end with exit code 1 (a failure, reported) or 2 (a usage error, from the argument
//! parser), never 101 (a panic), with one `error:` line that names the file or option at fault,
//! and without leaving any file or folder behind that was not there.
//!
//! Every case is a test of its own, named in the table at the end (`cargo test --release --test
//! cli_hostile encode_truncated_encoder_file` runs one). The valid and broken inputs they read are
//! made once per test binary (`fixture`); each case writes its outputs into a folder of its own.

mod common;

use std::collections::{BTreeSet, HashMap};
use std::ffi::OsStr;
use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{OnceLock, RwLock};

use candle_core::{DType, Device, Tensor};
use common::*;

/// Every path under `dir`, files and folders, except what lies under `skip`.
fn listing(dir: &Path, skip: Option<&Path>) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        // a folder that went away while it was listed is not an error here
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for p in entries.flatten().map(|e| e.path()) {
            if p.is_dir() && Some(p.as_path()) != skip {
                stack.push(p.clone());
            }
            out.insert(p);
        }
    }
    out
}

fn save(path: &Path, tensors: &[(&str, Tensor)], meta: Option<HashMap<String, String>>) {
    let t: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
    let bytes = safetensors::serialize(t, meta).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn s(x: impl AsRef<OsStr>) -> String {
    x.as_ref().to_string_lossy().into_owned()
}

/// A command line: each item (a `&str`, `String`, `&Path` or `PathBuf`) as a `String`.
macro_rules! argv {
    ($($x:expr),* $(,)?) => {
        vec![$(s($x)),*]
    };
}

/// `args` with the value that follows `flag` replaced by `value`.
fn with_opt(mut args: Vec<String>, flag: &str, value: impl AsRef<OsStr>) -> Vec<String> {
    let i = args.iter().position(|x| x == flag).unwrap();
    args[i + 1] = s(value);
    args
}

/// `args` without `flag` and its value.
fn without_opt(mut args: Vec<String>, flag: &str) -> Vec<String> {
    let i = args.iter().position(|x| x == flag).unwrap();
    args.drain(i..i + 2);
    args
}

/// Broken files of every sort (made from the valid file `valid`).
struct BadFiles {
    missing: PathBuf,
    empty: PathBuf,
    garbage: PathBuf,
    truncated: PathBuf,
    header_only: PathBuf,
    /// A header length of `u64::MAX / 2`.
    huge_header: PathBuf,
    bad_json: PathBuf,
    a_folder: PathBuf,
}

fn bad_files(dir: &Path, valid: &Path) -> BadFiles {
    let p = |n: &str| dir.join(n);
    std::fs::write(p("empty.safetensors"), b"").unwrap();
    std::fs::write(p("garbage.safetensors"), [0x5a_u8; 100]).unwrap();
    let bytes = std::fs::read(valid).unwrap();
    std::fs::write(p("truncated.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(p("header_only.safetensors"), &bytes[..8]).unwrap();
    let mut huge = (u64::MAX / 2).to_le_bytes().to_vec();
    huge.extend_from_slice(b"{}");
    std::fs::write(p("huge_header.safetensors"), huge).unwrap();
    let mut bad_json = 8u64.to_le_bytes().to_vec();
    bad_json.extend_from_slice(b"{not js}");
    std::fs::write(p("bad_json.safetensors"), bad_json).unwrap();
    std::fs::create_dir_all(p("a_folder.safetensors")).unwrap();
    BadFiles {
        missing: p("missing.safetensors"),
        empty: p("empty.safetensors"),
        garbage: p("garbage.safetensors"),
        truncated: p("truncated.safetensors"),
        header_only: p("header_only.safetensors"),
        huge_header: p("huge_header.safetensors"),
        bad_json: p("bad_json.safetensors"),
        a_folder: p("a_folder.safetensors"),
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), t).unwrap();
        }
    }
}

/// A copy of the slots folder with its manifest edited by `edit`.
fn edited_slots(src: &Path, dst: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    copy_dir(src, dst);
    let path = dst.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    dst.to_path_buf()
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut v = vec![];
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "hdf5") {
            v.push(p);
        }
    }
    v.sort();
    v
}

/// The inputs the cases read, valid and broken, made once per test binary under `base`:
/// `base/inputs` (files), `base/data` (synthetic LIBERO files and their tiny slots),
/// `base/edited` (slot folders with hand-edited manifests) and `base/outs` (one folder per case,
/// for what it writes).
struct Fixture {
    base: PathBuf,
    outs: PathBuf,
    /// Every path under `base` once made, except under `outs`.
    made: BTreeSet<PathBuf>,
    proc_out: String,

    encoder: PathBuf,
    predictor: PathBuf,
    /// The tiny PushT predictor: another layout than the LIBERO one.
    other_layout: PathBuf,
    /// The tiny CLEVRER predictor: no action token.
    video_only: PathBuf,
    ft_init: PathBuf,
    slots: PathBuf,
    data: PathBuf,
    bad: BadFiles,
    nope: PathBuf,

    good_clip: PathBuf,
    nan_frames: PathBuf,
    i64_clip: PathBuf,
    rgb_height_0: PathBuf,
    rgb_width_0: PathBuf,
    rgb_no_frames: PathBuf,
    batched_rgb_no_clips: PathBuf,
    batched_rgb_no_frames: PathBuf,
    rgb_4_channels: PathBuf,
    rgb_rank_3: PathBuf,

    good_input: PathBuf,
    nan_input: PathBuf,
    wrong_d_input: PathBuf,
    no_slots_input: PathBuf,
    no_actions_input: PathBuf,
    empty_batch_input: PathBuf,
    long_input: PathBuf,

    neg_std: PathBuf,
    overlap: PathBuf,
    no_stats: PathBuf,
    escape: PathBuf,
    short_stats: PathBuf,
    broken_json: PathBuf,
    no_manifest: PathBuf,
    bad_hdf5_data: PathBuf,
    empty_data: PathBuf,

    /// An ALOE head over the tiny slots (3 × 16), and one over 5 × 8 slots that do not fit them.
    head: PathBuf,
    other_head: PathBuf,

    p_hist: PathBuf,
    p_goal: PathBuf,
    p_cands: PathBuf,
    goal_other_n: PathBuf,
    goal_no_proprio: PathBuf,
    cands_wide: PathBuf,
    cands_rank2: PathBuf,
    cands_empty: PathBuf,
    hist_long: PathBuf,
    hist_nan: PathBuf,

    /// Study folders (`ljepa study`): a `splits.json` that is not JSON, one of another format
    /// version.
    corrupt_study: PathBuf,
    other_version_study: PathBuf,
    /// A small action-sensitivity report (`ljepa study compare`'s input): one checkpoint `a0`.
    study_report: PathBuf,
}

/// The shared fixture, made by the first case to ask for it; a set-up that failed fails every
/// case with its message (and is not tried again).
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Result<Fixture, String>> = OnceLock::new();
    let made = FIXTURE.get_or_init(|| {
        std::panic::catch_unwind(make_fixture).map_err(|e| {
            e.downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|x| x.to_string()))
                .unwrap_or_default()
        })
    });
    match made {
        Ok(fx) => fx,
        Err(e) => panic!("the shared set-up failed: {e}"),
    }
}

fn make_fixture() -> Fixture {
    let base = shared_test_dir("cases");
    let inp = base.join("inputs");
    let outs = base.join("outs");
    std::fs::create_dir_all(&inp).unwrap();
    std::fs::create_dir_all(&outs).unwrap();
    let dev = Device::Cpu;

    // valid inputs, from which the broken ones are made
    let encoder = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let predictor = fixture_dir("tiny", "report").join("predictor.safetensors");
    let other_layout = fixture_dir("tiny", "predictor").join("pusht/predictor.safetensors");
    let video_only = fixture_dir("tiny", "predictor").join("clevrer/predictor.safetensors");
    let ft_init = root().join("fixtures/finetune/tiny/predictor.safetensors");
    let slots = synth_and_extract_tiny(
        &base.join("data"),
        &[
            "--tasks",
            "2",
            "--demos",
            "12",
            "--min-steps",
            "60",
            "--max-steps",
            "72",
        ],
    );
    let data = base.join("data/data");
    let bad = bad_files(&inp, &predictor);
    let rgb = |name: &str, shape: &[usize]| -> PathBuf {
        let n: usize = shape.iter().product();
        let t = Tensor::from_vec(vec![7u8; n], shape, &dev).unwrap();
        let path = inp.join(name);
        save(&path, &[("rgb", t)], None);
        path
    };
    let good_clip = rgb("clip.safetensors", &[2, 24, 24, 3]);
    let rgb_height_0 = rgb("rgb_height_0.safetensors", &[2, 0, 24, 3]);
    let rgb_width_0 = rgb("rgb_width_0.safetensors", &[2, 24, 0, 3]);
    let rgb_no_frames = rgb("rgb_T__0.safetensors", &[0, 24, 24, 3]);
    let batched_rgb_no_clips = rgb("batched_rgb_B__0.safetensors", &[0, 2, 24, 24, 3]);
    let batched_rgb_no_frames = rgb("batched_rgb_T__0.safetensors", &[2, 0, 24, 24, 3]);
    let rgb_4_channels = rgb("rgb_4_channels.safetensors", &[2, 24, 24, 4]);
    let rgb_rank_3 = rgb("rgb_rank_3.safetensors", &[24, 24, 3]);
    let nan_frames = {
        let path = inp.join("nan_frames.safetensors");
        let mut v = vec![0f32; 2 * 3 * 28 * 28];
        v[5] = f32::NAN;
        save(
            &path,
            &[("frames", Tensor::from_vec(v, (2, 3, 28, 28), &dev).unwrap())],
            None,
        );
        path
    };
    let i64_clip = {
        let path = inp.join("i64_clip.safetensors");
        let t = Tensor::zeros((2, 24, 24, 3), DType::I64, &dev).unwrap();
        save(&path, &[("rgb", t)], None);
        path
    };
    let cfg: libero_jepa::models::cjepa::CjepaConfig =
        libero_jepa::io::LjepaFile::open(&predictor, &dev)
            .unwrap()
            .parse_config()
            .unwrap();
    let (n, d, a, pd) = (
        cfg.num_slots,
        cfg.slot_dim,
        cfg.action_width(),
        cfg.proprio_dim,
    );
    let th = cfg.history;
    let pred_input = |name: &str, slots_shape: &[usize], nan: bool, drop: &str| -> PathBuf {
        let ns: usize = slots_shape.iter().product();
        let mut v = vec![0.1f32; ns];
        if nan && ns > 0 {
            v[0] = f32::NAN;
        }
        let b = slots_shape.first().copied().unwrap_or(1);
        let mut t = vec![
            ("slots", Tensor::from_vec(v, slots_shape, &dev).unwrap()),
            (
                "actions",
                Tensor::zeros((b, th, a), DType::F32, &dev).unwrap(),
            ),
            (
                "proprio",
                Tensor::zeros((b, th, pd), DType::F32, &dev).unwrap(),
            ),
        ];
        t.retain(|(k, _)| *k != drop);
        let path = inp.join(name);
        save(&path, &t, None);
        path
    };
    let good_input = pred_input("input.safetensors", &[1, th, n, d], false, "");
    let nan_input = pred_input("nan_input.safetensors", &[1, th, n, d], true, "");
    let wrong_d_input = pred_input("wrong_d.safetensors", &[1, th, n, d + 1], false, "");
    let no_slots_input = pred_input("no_slots.safetensors", &[1, th, n, d], false, "slots");
    let no_actions_input = pred_input("no_actions.safetensors", &[1, th, n, d], false, "actions");
    let empty_batch_input = pred_input("empty_batch.safetensors", &[0, th, n, d], false, "");
    let long_input = pred_input("long.safetensors", &[1, th + 5, n, d], false, "");

    // hand-edited manifests
    let ed = base.join("edited");
    let neg_std = edited_slots(&slots, &ed.join("neg_std"), |m| {
        m["stats"]["action"]["std"][0] = serde_json::json!(-1.0)
    });
    let overlap = edited_slots(&slots, &ed.join("overlap"), |m| {
        let first = m["tasks"][0]["train"][0].clone();
        m["tasks"][0]["test"].as_array_mut().unwrap().push(first);
    });
    let no_stats = edited_slots(&slots, &ed.join("no_stats"), |m| {
        m.as_object_mut().unwrap().remove("stats");
    });
    let escape = edited_slots(&slots, &ed.join("escape"), |m| {
        m["tasks"][0]["output_file"] = serde_json::json!("../../etc/passwd")
    });
    let short_stats = edited_slots(&slots, &ed.join("short_stats"), |m| {
        m["stats"]["proprio"]["mean"].as_array_mut().unwrap().pop();
    });
    let broken_json = {
        let p = ed.join("broken_json");
        copy_dir(&slots, &p);
        std::fs::write(p.join("manifest.json"), "{\"format\": ").unwrap();
        p
    };
    let no_manifest = {
        let p = ed.join("no_manifest");
        std::fs::create_dir_all(&p).unwrap();
        p
    };
    let bad_hdf5_data = {
        let p = base.join("bad_data/libero_10");
        std::fs::create_dir_all(&p).unwrap();
        let src = std::fs::read(walk(&data).into_iter().next().unwrap()).unwrap();
        std::fs::write(p.join("X_demo.hdf5"), &src[..src.len() / 3]).unwrap();
        p.parent().unwrap().to_path_buf()
    };
    let empty_data = base.join("empty_data");
    std::fs::create_dir_all(&empty_data).unwrap();

    // ALOE heads made here through the library (a fresh head over the tiny slots' 3 × 16, and one
    // over 5 × 8 slots that do not fit them)
    let make_head = |name: &str, num_slots: usize, slot_dim: usize| -> PathBuf {
        use libero_jepa::models::aloe::{Aloe, AloeConfig};
        use libero_jepa::task_match::benchmark::{TaskMatchSpec, CHOICES};
        let cfg = AloeConfig {
            slot_dim,
            num_slots,
            frames: 4,
            input_dim: 6,
            heads: 2,
            layers: 1,
            ffn_dim: 8,
            cls_mlp_dim: 8,
            question_len: 2,
            choice_len: 12,
            answer_vocab: 0,
            dropout: 0.0,
            ln_eps: 1e-5,
            slot_l2norm: true,
            vocab: vec!["<pad>".into(), "a".into()],
        };
        let mut t: Vec<(String, Tensor)> = Aloe::init_tensors(&cfg, 0, &dev)
            .unwrap()
            .into_iter()
            .collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        let spec = TaskMatchSpec {
            question: "a".into(),
            choices: CHOICES,
            instructions: vec![],
        };
        let path = inp.join(name);
        libero_jepa::task_match::head::write_head(&path, &t, &cfg, &spec, &serde_json::json!({}))
            .unwrap();
        path
    };
    let head = make_head("head.safetensors", 3, 16);
    let other_head = make_head("head_5x8.safetensors", 5, 8);

    // plan's histories, goals and candidates
    let plan_file = |name: &str, tensors: Vec<(&str, Tensor)>| -> PathBuf {
        let path = inp.join(name);
        save(&path, &tensors, None);
        path
    };
    let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
    let p_hist = plan_file(
        "plan_history.safetensors",
        vec![
            ("slots", zeros(&[1, n, d])),
            ("actions", zeros(&[1, a])),
            ("proprio", zeros(&[1, pd])),
        ],
    );
    let p_goal = plan_file(
        "plan_goal.safetensors",
        vec![("slots", zeros(&[n, d])), ("proprio", zeros(&[pd]))],
    );
    let p_cands = plan_file(
        "plan_cands.safetensors",
        vec![("actions", zeros(&[3, 5, a]))],
    );
    let goal_other_n = plan_file(
        "goal_other_n.safetensors",
        vec![("slots", zeros(&[n + 1, d])), ("proprio", zeros(&[pd]))],
    );
    let goal_no_proprio = plan_file(
        "goal_no_proprio.safetensors",
        vec![("slots", zeros(&[n, d]))],
    );
    let cands_wide = plan_file(
        "cands_wide.safetensors",
        vec![("actions", zeros(&[3, 5, a + 1]))],
    );
    let cands_rank2 = plan_file("cands_rank2.safetensors", vec![("actions", zeros(&[3, a]))]);
    let cands_empty = plan_file(
        "cands_empty.safetensors",
        vec![("actions", zeros(&[0, 5, a]))],
    );
    let hist_long = plan_file(
        "hist_long.safetensors",
        vec![
            ("slots", zeros(&[th + 1, n, d])),
            ("actions", zeros(&[th + 1, a])),
            ("proprio", zeros(&[th + 1, pd])),
        ],
    );
    let hist_nan = {
        let mut v = vec![0f32; n * d];
        v[3] = f32::NAN;
        plan_file(
            "hist_nan.safetensors",
            vec![
                ("slots", Tensor::from_vec(v, (1, n, d), &dev).unwrap()),
                ("proprio", zeros(&[1, pd])),
            ],
        )
    };

    let study_dir = |name: &str, text: &str| -> PathBuf {
        let dir = inp.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("splits.json"), text).unwrap();
        dir
    };
    let splits = {
        use libero_jepa::data::splits::{SplitManifest, StudySplits};
        let m = SplitManifest::study(&StudySplits::default()).unwrap();
        let mut v = serde_json::to_value(&m).unwrap();
        v["format_version"] = serde_json::json!(99);
        serde_json::to_string_pretty(&v).unwrap()
    };
    let corrupt_study = study_dir(
        "corrupt_study",
        "{\"format\": \"ljepa-splits\", \"sets\": [",
    );
    let other_version_study = study_dir("other_version_study", &splits);
    let study_report = {
        let per_k = serde_json::json!({"1": [0.9, 0.8, 0.7]});
        let conds =
            serde_json::json!({"gt": per_k, "zero": per_k, "random": per_k, "shuffled": per_k});
        let r = serde_json::json!({
            "report": "action_sensitivity",
            "config": {"horizons": [1]},
            "inputs": {},
            "checkpoints": [{"name": "a0"}],
            "per_trajectory": {"persistence": per_k, "checkpoints": {"a0": conds}},
        });
        let p = inp.join("study_report.json");
        std::fs::write(&p, serde_json::to_string(&r).unwrap()).unwrap();
        p
    };

    Fixture {
        made: listing(&base, Some(&outs)),
        proc_out: "/proc/ljepa-test/out".to_string(),
        nope: base.join("nope"),
        base,
        outs,
        encoder,
        predictor,
        other_layout,
        video_only,
        ft_init,
        slots,
        data,
        bad,
        good_clip,
        nan_frames,
        i64_clip,
        rgb_height_0,
        rgb_width_0,
        rgb_no_frames,
        batched_rgb_no_clips,
        batched_rgb_no_frames,
        rgb_4_channels,
        rgb_rank_3,
        good_input,
        nan_input,
        wrong_d_input,
        no_slots_input,
        no_actions_input,
        empty_batch_input,
        long_input,
        neg_std,
        overlap,
        no_stats,
        escape,
        short_stats,
        broken_json,
        no_manifest,
        bad_hdf5_data,
        empty_data,
        head,
        other_head,
        p_hist,
        p_goal,
        p_cands,
        goal_other_n,
        goal_no_proprio,
        cands_wide,
        cands_rank2,
        cands_empty,
        hist_long,
        hist_nan,
        corrupt_study,
        other_version_study,
        study_report,
    }
}

/// One case's view of the fixture, with its own folder for outputs (`o`).
struct Case {
    name: &'static str,
    fx: &'static Fixture,
    dir: PathBuf,
}

/// Once every case has run, and none failed, the fixture's folder is removed (it holds ~200 MB of
/// synthetic LIBERO files); after a failure, or a run of some of the cases, it stays for a look
/// (under cargo's `target/tmp`, emptied by the next run).
impl Drop for Case {
    fn drop(&mut self) {
        static DONE: AtomicUsize = AtomicUsize::new(0);
        static FAILED: AtomicBool = AtomicBool::new(false);
        if std::thread::panicking() {
            FAILED.store(true, Ordering::SeqCst);
        }
        if DONE.fetch_add(1, Ordering::SeqCst) + 1 == CASES.len() && !FAILED.load(Ordering::SeqCst)
        {
            let _ = std::fs::remove_dir_all(&self.base);
        }
    }
}

impl Deref for Case {
    type Target = Fixture;
    fn deref(&self) -> &Fixture {
        self.fx
    }
}

/// Cases that may write outside their own folder (an `--out` elsewhere under the fixture's
/// folder) run alone (a write lock), the others side by side (a read lock): a file such a case
/// writes there, even for a moment, is seen (as left behind) by no case but itself.
static ALONE: RwLock<()> = RwLock::new(());

impl Case {
    fn new(name: &'static str) -> Case {
        let fx = fixture();
        let dir = fx.outs.join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Case { name, fx, dir }
    }

    /// A path in this case's own folder for outputs.
    fn o(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Runs `ljepa args`; panics, naming `command` and `what`, unless it ends with exit code 1
    /// or 2 and without a panic, with one `error:` line, a message that contains `names` and
    /// nothing left behind.
    fn run(&self, command: &str, what: &str, args: Vec<String>, names: &str) {
        let alone = args.windows(2).any(|w| {
            let p = Path::new(&w[1]);
            w[0] == "--out" && p.starts_with(&self.base) && !p.starts_with(&self.dir)
        });
        let problems;
        let err;
        {
            let _shared = (!alone).then(|| ALONE.read().unwrap_or_else(|e| e.into_inner()));
            let _alone = alone.then(|| ALONE.write().unwrap_or_else(|e| e.into_inner()));
            let out = Command::new(ljepa_bin())
                .args(&args)
                .env("RUST_BACKTRACE", "0")
                .output()
                .unwrap();
            err = String::from_utf8_lossy(&out.stderr).into_owned();
            let code = out.status.code();
            let error_lines = err.lines().filter(|l| l.starts_with("error:")).count();
            let mut p = vec![];
            if !matches!(code, Some(1) | Some(2)) {
                p.push(format!("exit {code:?}"));
            }
            if err.contains("panicked") {
                p.push("a panic".into());
            }
            if error_lines != 1 && !(args.is_empty() && code == Some(2)) {
                p.push(format!("{error_lines} `error:` lines"));
            }
            if !err.contains(names) {
                p.push(format!("the message does not name `{names}`"));
            }
            let mut after = listing(&self.base, Some(&self.outs));
            after.extend(listing(&self.dir, None));
            let new: Vec<_> = after.difference(&self.made).collect();
            if !new.is_empty() {
                p.push(format!("left behind {new:?}"));
                for x in new.iter().rev() {
                    let _ = std::fs::remove_file(x).or_else(|_| std::fs::remove_dir_all(x));
                }
            }
            problems = p;
        }
        assert!(
            problems.is_empty(),
            "{} ({command} / {what}): {}\n    args: {args:?}\n    stderr: {}",
            self.name,
            problems.join("; "),
            err.trim_end().replace('\n', "\n            ")
        );
    }

    fn encode(&self, enc: &Path, frames: &Path, extra: &[&str]) -> Vec<String> {
        self.encode_to(enc, frames, &self.o("e.safetensors"), extra)
    }

    fn encode_to(&self, enc: &Path, frames: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv!["encode", "--encoder", enc, "--input", frames, "--out", out];
        v.extend(extra.iter().map(s));
        v
    }

    fn synth(&self, extra: &[&str]) -> Vec<String> {
        let mut v = argv!["synth", "--out", self.o("synth")];
        v.extend(extra.iter().map(s));
        v
    }

    fn extract(&self, enc: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
        self.extract_to(enc, data, &self.o("x"), extra)
    }

    fn extract_to(&self, enc: &Path, data: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "extract",
            "--encoder",
            enc,
            "--data",
            data,
            "--out",
            out,
            "--no-progress"
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn predict(&self, p: &Path, input: &Path) -> Vec<String> {
        self.predict_to(p, input, &self.o("p.safetensors"))
    }

    fn predict_to(&self, p: &Path, input: &Path, out: &Path) -> Vec<String> {
        argv!["predict", "--predictor", p, "--input", input, "--out", out]
    }

    fn report(&self, sl: &Path, p: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "report",
            "--slots",
            sl,
            "--predictor",
            p,
            "--out",
            self.o("r"),
            "--no-progress"
        ];
        if !extra.contains(&"--horizons") {
            v.extend(argv!["--horizons", "1,3"]);
        }
        v.extend(extra.iter().map(s));
        v
    }

    fn rollout(&self, sl: &Path, p: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "rollout",
            "--slots",
            sl,
            "--predictor",
            p,
            "--out",
            self.o("ro.safetensors")
        ];
        if !extra.contains(&"--predict-frames") {
            v.extend(argv!["--predict-frames", "3"]);
        }
        v.extend(extra.iter().map(s));
        v
    }

    fn finetune(&self, init: &Path, sl: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "finetune",
            "--init",
            init,
            "--slots",
            sl,
            "--out",
            self.o("ft"),
            "--preset",
            "v6e",
            "--mask",
            "1",
            "--steps",
            "4",
            "--batch",
            "4",
            "--eval-every",
            "2",
            "--eval-horizon",
            "3",
            "--eval-trajectories",
            "2",
            "--no-progress"
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn aloe_train(&self, sl: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "aloe",
            "train",
            "--slots",
            sl,
            "--out",
            self.o("aloe"),
            "--no-progress",
            "--steps",
            "2"
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn sweep(&self, sl: &Path, h: &Path, p: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "sweep",
            "--slots",
            sl,
            "--aloe",
            h,
            "--predictor",
            p,
            "--out",
            self.o("sw"),
            "--no-progress"
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn score(&self, h: &Path, g: &Path, c: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "plan",
            "score",
            "--predictor",
            &self.predictor,
            "--history",
            h,
            "--goal",
            g,
            "--candidates",
            c,
            "--out",
            self.o("score.safetensors")
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn cem(&self, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "plan",
            "--predictor",
            &self.predictor,
            "--history",
            &self.p_hist,
            "--goal",
            &self.p_goal,
            "--samples",
            "8",
            "--elites",
            "4",
            "--iterations",
            "1",
            "--no-progress",
            "--out",
            self.o("plan.safetensors")
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn plan_eval(&self, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "plan",
            "eval",
            "--slots",
            &self.slots,
            "--predictor",
            &self.predictor,
            "--samples",
            "8",
            "--elites",
            "4",
            "--iterations",
            "1",
            "--no-progress",
            "--out",
            self.o("plan_eval")
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn study_splits(&self, out: &Path, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "study",
            "splits",
            "--out",
            out,
            "--tasks",
            "1",
            "--first-demos",
            "1",
            "--min-steps",
            "8",
            "--max-steps",
            "8",
            "--no-truth",
            "--no-progress"
        ];
        v.extend(extra.iter().map(s));
        v
    }

    fn closed_loop(&self, extra: &[&str]) -> Vec<String> {
        let mut v = argv![
            "plan",
            "closed-loop",
            "--encoder",
            &self.encoder,
            "--slots",
            &self.slots,
            "--predictor",
            &self.predictor,
            "--episodes",
            "2",
            "--samples",
            "8",
            "--elites",
            "4",
            "--iterations",
            "1",
            "--no-progress",
            "--out",
            self.o("closed")
        ];
        v.extend(extra.iter().map(s));
        v
    }
}

/// `name => (command, what, args, names)` rows into `#[test] fn name()`: runs `ljepa args` (built
/// from `$c`, the case's [`Case`]) and checks it as [`Case::run`] does; `what` says what is wrong
/// and `names` is what the error must name (a path or an option). `CASES` lists the names.
macro_rules! hostile_cases {
    ($c:ident; $($name:ident => ($command:expr, $what:expr, $args:expr, $names:expr $(,)?)),* $(,)?) => {
        $(
            #[test]
            fn $name() {
                let $c = &Case::new(stringify!($name));
                let names = String::from($names);
                $c.run($command, $what, $args, &names);
            }
        )*

        const CASES: &[&str] = &[$(stringify!($name)),*];
    };
}

/// `cargo test <case>` runs that case alone: no case's name is a part of another's.
#[test]
fn every_case_name_selects_only_itself() {
    for a in CASES {
        let matching: Vec<_> = CASES.iter().filter(|b| b.contains(a)).collect();
        assert_eq!(
            matching,
            [a],
            "`cargo test {a}` would run more than one case"
        );
    }
}

hostile_cases! { c;
    // ---- inspect
    inspect_missing_file => ("inspect", "missing", argv!["inspect", &c.bad.missing], s(&c.bad.missing)),
    inspect_empty_file => ("inspect", "empty", argv!["inspect", &c.bad.empty], s(&c.bad.empty)),
    inspect_garbage_file => ("inspect", "garbage", argv!["inspect", &c.bad.garbage], s(&c.bad.garbage)),
    inspect_truncated_file => ("inspect", "truncated",
        argv!["inspect", &c.bad.truncated], s(&c.bad.truncated)),
    inspect_header_only_file => ("inspect", "header only",
        argv!["inspect", &c.bad.header_only], s(&c.bad.header_only)),
    inspect_oversized_header_file => ("inspect", "oversized header",
        argv!["inspect", &c.bad.huge_header], s(&c.bad.huge_header)),
    inspect_bad_json_file => ("inspect", "bad header JSON",
        argv!["inspect", &c.bad.bad_json], s(&c.bad.bad_json)),
    inspect_folder_as_file => ("inspect", "a folder",
        argv!["inspect", &c.bad.a_folder], s(&c.bad.a_folder)),
    inspect_clip_not_an_ljepa_file => ("inspect", "a clip (not an ljepa file)",
        argv!["inspect", &c.good_clip], s(&c.good_clip)),

    // ---- encode
    encode_missing_encoder_file => ("encode", "encoder missing",
        c.encode(&c.bad.missing, &c.good_clip, &[]), s(&c.bad.missing)),
    encode_missing_clip_file => ("encode", "clip missing",
        c.encode(&c.encoder, &c.bad.missing, &[]), s(&c.bad.missing)),
    encode_empty_encoder_file => ("encode", "encoder empty",
        c.encode(&c.bad.empty, &c.good_clip, &[]), s(&c.bad.empty)),
    encode_empty_clip_file => ("encode", "clip empty",
        c.encode(&c.encoder, &c.bad.empty, &[]), s(&c.bad.empty)),
    encode_garbage_encoder_file => ("encode", "encoder garbage",
        c.encode(&c.bad.garbage, &c.good_clip, &[]), s(&c.bad.garbage)),
    encode_garbage_clip_file => ("encode", "clip garbage",
        c.encode(&c.encoder, &c.bad.garbage, &[]), s(&c.bad.garbage)),
    encode_truncated_encoder_file => ("encode", "encoder truncated",
        c.encode(&c.bad.truncated, &c.good_clip, &[]), s(&c.bad.truncated)),
    encode_truncated_clip_file => ("encode", "clip truncated",
        c.encode(&c.encoder, &c.bad.truncated, &[]), s(&c.bad.truncated)),
    encode_header_only_encoder_file => ("encode", "encoder header only",
        c.encode(&c.bad.header_only, &c.good_clip, &[]), s(&c.bad.header_only)),
    encode_header_only_clip_file => ("encode", "clip header only",
        c.encode(&c.encoder, &c.bad.header_only, &[]), s(&c.bad.header_only)),
    encode_oversized_header_encoder_file => ("encode", "encoder oversized header",
        c.encode(&c.bad.huge_header, &c.good_clip, &[]), s(&c.bad.huge_header)),
    encode_oversized_header_clip_file => ("encode", "clip oversized header",
        c.encode(&c.encoder, &c.bad.huge_header, &[]), s(&c.bad.huge_header)),
    encode_bad_json_encoder_file => ("encode", "encoder bad header JSON",
        c.encode(&c.bad.bad_json, &c.good_clip, &[]), s(&c.bad.bad_json)),
    encode_bad_json_clip_file => ("encode", "clip bad header JSON",
        c.encode(&c.encoder, &c.bad.bad_json, &[]), s(&c.bad.bad_json)),
    encode_folder_as_encoder_file => ("encode", "encoder a folder",
        c.encode(&c.bad.a_folder, &c.good_clip, &[]), s(&c.bad.a_folder)),
    encode_folder_as_clip_file => ("encode", "clip a folder",
        c.encode(&c.encoder, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    encode_predictor_as_encoder => ("encode", "a predictor as encoder",
        c.encode(&c.predictor, &c.good_clip, &[]), s(&c.predictor)),
    encode_rgb_height_0 => ("encode", "rgb height 0",
        c.encode(&c.encoder, &c.rgb_height_0, &[]), s(&c.rgb_height_0)),
    encode_rgb_width_0 => ("encode", "rgb width 0",
        c.encode(&c.encoder, &c.rgb_width_0, &[]), s(&c.rgb_width_0)),
    encode_rgb_no_frames => ("encode", "rgb T = 0",
        c.encode(&c.encoder, &c.rgb_no_frames, &[]), s(&c.rgb_no_frames)),
    encode_batched_rgb_no_clips => ("encode", "batched rgb B = 0",
        c.encode(&c.encoder, &c.batched_rgb_no_clips, &[]), s(&c.batched_rgb_no_clips)),
    encode_batched_rgb_no_frames => ("encode", "batched rgb T = 0",
        c.encode(&c.encoder, &c.batched_rgb_no_frames, &[]), s(&c.batched_rgb_no_frames)),
    encode_rgb_4_channels => ("encode", "rgb 4 channels",
        c.encode(&c.encoder, &c.rgb_4_channels, &[]), s(&c.rgb_4_channels)),
    encode_rgb_rank_3 => ("encode", "rgb rank 3",
        c.encode(&c.encoder, &c.rgb_rank_3, &[]), s(&c.rgb_rank_3)),
    encode_nan_frames => ("encode", "NaN frames",
        c.encode(&c.encoder, &c.nan_frames, &[]), s(&c.nan_frames)),
    encode_i64_rgb => ("encode", "i64 rgb",
        c.encode(&c.encoder, &c.i64_clip, &[]), s(&c.i64_clip)),
    encode_frame_batch_0 => ("encode", "--frame-batch 0",
        c.encode(&c.encoder, &c.good_clip, &["--frame-batch", "0"]), "--frame-batch"),
    encode_frame_batch_negative => ("encode", "--frame-batch -1",
        c.encode(&c.encoder, &c.good_clip, &["--frame-batch", "-1"]), "--frame-batch"),
    encode_out_under_proc => ("encode", "--out under /proc",
        c.encode_to(&c.encoder, &c.good_clip, Path::new(&c.proc_out), &[]), &c.proc_out),
    encode_out_is_a_folder => ("encode", "--out a folder",
        c.encode_to(&c.encoder, &c.good_clip, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    encode_device_bogus => ("encode", "--device bogus",
        c.encode(&c.encoder, &c.good_clip, &["--device", "tpu"]), "tpu"),

    // ---- synth
    synth_tasks_0 => ("synth", "--tasks 0", c.synth(&["--tasks", "0"]), "--tasks"),
    synth_tasks_101 => ("synth", "--tasks 101", c.synth(&["--tasks", "101"]), "--tasks"),
    synth_tasks_1000 => ("synth", "--tasks 1000", c.synth(&["--tasks", "1000"]), "--tasks"),
    synth_tasks_negative => ("synth", "--tasks -1", c.synth(&["--tasks", "-1"]), "--tasks"),
    synth_demos_0 => ("synth", "--demos 0", c.synth(&["--demos", "0"]), "--demos"),
    synth_image_size_0 => ("synth", "--image-size 0",
        c.synth(&["--image-size", "0"]), "--image-size"),
    synth_image_size_100000 => ("synth", "--image-size 100000",
        c.synth(&["--image-size", "100000"]), "--image-size"),
    synth_min_steps_0 => ("synth", "--min-steps 0",
        c.synth(&["--min-steps", "0"]), "--min-steps"),
    synth_max_steps_below_min_steps => ("synth", "--max-steps below --min-steps",
        c.synth(&["--min-steps", "40", "--max-steps", "20"]), "--max-steps"),
    synth_variant_bogus => ("synth", "--variant bogus",
        c.synth(&["--variant", "bogus"]), "--variant"),
    synth_seed_nan => ("synth", "--seed NaN", c.synth(&["--seed", "NaN"]), "--seed"),
    synth_out_under_proc => ("synth", "--out under /proc",
        argv!["synth", "--out", &c.proc_out, "--tasks", "1", "--demos", "1"], "/proc/ljepa-test"),

    // ---- extract
    extract_missing_encoder_file => ("extract", "encoder missing",
        c.extract(&c.bad.missing, &c.data, &[]), s(&c.bad.missing)),
    extract_empty_encoder_file => ("extract", "encoder empty",
        c.extract(&c.bad.empty, &c.data, &[]), s(&c.bad.empty)),
    extract_garbage_encoder_file => ("extract", "encoder garbage",
        c.extract(&c.bad.garbage, &c.data, &[]), s(&c.bad.garbage)),
    extract_truncated_encoder_file => ("extract", "encoder truncated",
        c.extract(&c.bad.truncated, &c.data, &[]), s(&c.bad.truncated)),
    extract_header_only_encoder_file => ("extract", "encoder header only",
        c.extract(&c.bad.header_only, &c.data, &[]), s(&c.bad.header_only)),
    extract_oversized_header_encoder_file => ("extract", "encoder oversized header",
        c.extract(&c.bad.huge_header, &c.data, &[]), s(&c.bad.huge_header)),
    extract_bad_json_encoder_file => ("extract", "encoder bad header JSON",
        c.extract(&c.bad.bad_json, &c.data, &[]), s(&c.bad.bad_json)),
    extract_folder_as_encoder_file => ("extract", "encoder a folder",
        c.extract(&c.bad.a_folder, &c.data, &[]), s(&c.bad.a_folder)),
    extract_predictor_as_encoder => ("extract", "a predictor as encoder",
        c.extract(&c.predictor, &c.data, &[]), s(&c.predictor)),
    extract_data_missing => ("extract", "--data missing",
        c.extract(&c.encoder, &c.nope, &[]), s(&c.nope)),
    extract_data_is_a_file => ("extract", "--data a file",
        c.extract(&c.encoder, &c.good_clip, &[]), s(&c.good_clip)),
    extract_data_without_task_files => ("extract", "--data without task files",
        c.extract(&c.encoder, &c.empty_data, &[]), s(&c.empty_data)),
    extract_truncated_task_file => ("extract", "a truncated task file",
        c.extract(&c.encoder, &c.bad_hdf5_data, &[]), "X_demo.hdf5"),
    extract_out_is_data => ("extract", "--out is --data",
        c.extract_to(&c.encoder, &c.data, &c.data, &[]), "--out"),
    extract_out_under_proc => ("extract", "--out under /proc",
        c.extract_to(&c.encoder, &c.data, Path::new(&c.proc_out), &[]), &c.proc_out),
    extract_frameskip_0 => ("extract", "--frameskip 0",
        c.extract(&c.encoder, &c.data, &["--frameskip", "0"]), "--frameskip"),
    extract_frameskip_1000 => ("extract", "--frameskip 1000",
        c.extract(&c.encoder, &c.data, &["--frameskip", "1000"]), "frameskip 1000"),
    extract_batch_0 => ("extract", "--batch 0",
        c.extract(&c.encoder, &c.data, &["--batch", "0"]), "--batch"),
    extract_split_role_bogus => ("extract", "--split-role bogus",
        c.extract(&c.encoder, &c.data, &["--split-role", "bogus"]), "--split-role"),
    extract_shard_3_of_2 => ("extract", "--shard 3/2",
        c.extract(&c.encoder, &c.data, &["--shard", "3/2"]), "--shard"),
    extract_shard_not_a_fraction => ("extract", "--shard x",
        c.extract(&c.encoder, &c.data, &["--shard", "x"]), "--shard"),
    extract_shard_0_of_0 => ("extract", "--shard 0/0",
        c.extract(&c.encoder, &c.data, &["--shard", "0/0"]), "--shard"),
    extract_action_offset_2 => ("extract", "--action-offset 2",
        c.extract(&c.encoder, &c.data, &["--action-offset", "2"]), "--action-offset"),
    extract_flip_bogus => ("extract", "--flip bogus",
        c.extract(&c.encoder, &c.data, &["--flip", "bogus"]), "--flip"),

    // ---- predict
    predict_missing_predictor_file => ("predict", "predictor missing",
        c.predict(&c.bad.missing, &c.good_input), s(&c.bad.missing)),
    predict_missing_input_file => ("predict", "input missing",
        c.predict(&c.predictor, &c.bad.missing), s(&c.bad.missing)),
    predict_empty_predictor_file => ("predict", "predictor empty",
        c.predict(&c.bad.empty, &c.good_input), s(&c.bad.empty)),
    predict_empty_input_file => ("predict", "input empty",
        c.predict(&c.predictor, &c.bad.empty), s(&c.bad.empty)),
    predict_garbage_predictor_file => ("predict", "predictor garbage",
        c.predict(&c.bad.garbage, &c.good_input), s(&c.bad.garbage)),
    predict_garbage_input_file => ("predict", "input garbage",
        c.predict(&c.predictor, &c.bad.garbage), s(&c.bad.garbage)),
    predict_truncated_predictor_file => ("predict", "predictor truncated",
        c.predict(&c.bad.truncated, &c.good_input), s(&c.bad.truncated)),
    predict_truncated_input_file => ("predict", "input truncated",
        c.predict(&c.predictor, &c.bad.truncated), s(&c.bad.truncated)),
    predict_header_only_predictor_file => ("predict", "predictor header only",
        c.predict(&c.bad.header_only, &c.good_input), s(&c.bad.header_only)),
    predict_header_only_input_file => ("predict", "input header only",
        c.predict(&c.predictor, &c.bad.header_only), s(&c.bad.header_only)),
    predict_oversized_header_predictor_file => ("predict", "predictor oversized header",
        c.predict(&c.bad.huge_header, &c.good_input), s(&c.bad.huge_header)),
    predict_oversized_header_input_file => ("predict", "input oversized header",
        c.predict(&c.predictor, &c.bad.huge_header), s(&c.bad.huge_header)),
    predict_bad_json_predictor_file => ("predict", "predictor bad header JSON",
        c.predict(&c.bad.bad_json, &c.good_input), s(&c.bad.bad_json)),
    predict_bad_json_input_file => ("predict", "input bad header JSON",
        c.predict(&c.predictor, &c.bad.bad_json), s(&c.bad.bad_json)),
    predict_folder_as_predictor_file => ("predict", "predictor a folder",
        c.predict(&c.bad.a_folder, &c.good_input), s(&c.bad.a_folder)),
    predict_folder_as_input_file => ("predict", "input a folder",
        c.predict(&c.predictor, &c.bad.a_folder), s(&c.bad.a_folder)),
    predict_encoder_as_predictor => ("predict", "an encoder as predictor",
        c.predict(&c.encoder, &c.good_input), s(&c.encoder)),
    predict_nan_slots => ("predict", "NaN slots",
        c.predict(&c.predictor, &c.nan_input), s(&c.nan_input)),
    predict_slots_of_another_width => ("predict", "slots of another width",
        c.predict(&c.predictor, &c.wrong_d_input), s(&c.wrong_d_input)),
    predict_no_slots_tensor => ("predict", "no slots tensor",
        c.predict(&c.predictor, &c.no_slots_input), s(&c.no_slots_input)),
    predict_no_actions_tensor => ("predict", "no actions tensor",
        c.predict(&c.predictor, &c.no_actions_input), s(&c.no_actions_input)),
    predict_batch_of_0 => ("predict", "a batch of 0",
        c.predict(&c.predictor, &c.empty_batch_input), s(&c.empty_batch_input)),
    predict_history_too_long => ("predict", "a history too long",
        c.predict(&c.predictor, &c.long_input), s(&c.long_input)),
    predict_out_under_proc => ("predict", "--out under /proc",
        c.predict_to(&c.predictor, &c.good_input, Path::new(&c.proc_out)), &c.proc_out),

    // ---- report
    report_slots_no_manifest => ("report", "no manifest",
        c.report(&c.no_manifest, &c.predictor, &[]), s(&c.no_manifest)),
    report_slots_manifest_not_json => ("report", "manifest not JSON",
        c.report(&c.broken_json, &c.predictor, &[]), s(&c.broken_json)),
    report_slots_negative_std => ("report", "negative std",
        c.report(&c.neg_std, &c.predictor, &[]), s(&c.neg_std)),
    report_slots_train_test_overlap => ("report", "train/test overlap",
        c.report(&c.overlap, &c.predictor, &[]), s(&c.overlap)),
    report_slots_no_statistics => ("report", "no statistics",
        c.report(&c.no_stats, &c.predictor, &[]), s(&c.no_stats)),
    report_slots_output_file_outside_folder => ("report", "output_file outside the folder",
        c.report(&c.escape, &c.predictor, &[]), s(&c.escape)),
    report_slots_statistics_of_wrong_width => ("report", "statistics of the wrong width",
        c.report(&c.short_stats, &c.predictor, &[]), s(&c.short_stats)),
    report_slots_folder_missing => ("report", "slots folder missing",
        c.report(&c.nope, &c.predictor, &[]), s(&c.nope)),
    report_missing_predictor_file => ("report", "predictor missing",
        c.report(&c.slots, &c.bad.missing, &[]), s(&c.bad.missing)),
    report_empty_predictor_file => ("report", "predictor empty",
        c.report(&c.slots, &c.bad.empty, &[]), s(&c.bad.empty)),
    report_garbage_predictor_file => ("report", "predictor garbage",
        c.report(&c.slots, &c.bad.garbage, &[]), s(&c.bad.garbage)),
    report_truncated_predictor_file => ("report", "predictor truncated",
        c.report(&c.slots, &c.bad.truncated, &[]), s(&c.bad.truncated)),
    report_header_only_predictor_file => ("report", "predictor header only",
        c.report(&c.slots, &c.bad.header_only, &[]), s(&c.bad.header_only)),
    report_oversized_header_predictor_file => ("report", "predictor oversized header",
        c.report(&c.slots, &c.bad.huge_header, &[]), s(&c.bad.huge_header)),
    report_bad_json_predictor_file => ("report", "predictor bad header JSON",
        c.report(&c.slots, &c.bad.bad_json, &[]), s(&c.bad.bad_json)),
    report_folder_as_predictor_file => ("report", "predictor a folder",
        c.report(&c.slots, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    report_predictor_of_another_layout => ("report", "a predictor of another layout",
        c.report(&c.slots, &c.other_layout, &[]), s(&c.other_layout)),
    report_bootstrap_0 => ("report", "--bootstrap 0",
        c.report(&c.slots, &c.predictor, &["--bootstrap", "0"]), "--bootstrap"),
    report_trajectories_0 => ("report", "--trajectories 0",
        c.report(&c.slots, &c.predictor, &["--trajectories", "0"]), "--trajectories"),
    report_trajectories_1 => ("report", "--trajectories 1",
        c.report(&c.slots, &c.predictor, &["--trajectories", "1"]), "--trajectories"),
    report_batch_0 => ("report", "--batch 0",
        c.report(&c.slots, &c.predictor, &["--batch", "0"]), "--batch"),
    report_stride_0 => ("report", "--stride 0",
        c.report(&c.slots, &c.predictor, &["--stride", "0"]), "--stride"),
    report_stride_99 => ("report", "--stride 99",
        c.report(&c.slots, &c.predictor, &["--stride", "99"]), "--stride"),
    report_horizons_0 => ("report", "--horizons 0",
        c.report(&c.slots, &c.predictor, &["--horizons", "0"]), "horizons"),
    report_horizons_100000 => ("report", "--horizons 100000",
        c.report(&c.slots, &c.predictor, &["--horizons", "100000"]), "frames"),
    report_horizons_not_a_number => ("report", "--horizons x",
        c.report(&c.slots, &c.predictor, &["--horizons", "x"]), "--horizons"),
    report_seed_negative => ("report", "--seed -1",
        c.report(&c.slots, &c.predictor, &["--seed", "-1"]), "--seed"),
    report_device_bogus => ("report", "--device bogus",
        c.report(&c.slots, &c.predictor, &["--device", "tpu"]), "tpu"),
    report_out_under_proc => ("report", "--out under /proc",
        with_opt(c.report(&c.slots, &c.predictor, &[]), "--out", &c.proc_out), &c.proc_out),

    // ---- rollout
    rollout_slots_no_manifest => ("rollout", "no manifest",
        c.rollout(&c.no_manifest, &c.predictor, &[]), s(&c.no_manifest)),
    rollout_slots_manifest_not_json => ("rollout", "manifest not JSON",
        c.rollout(&c.broken_json, &c.predictor, &[]), s(&c.broken_json)),
    rollout_slots_negative_std => ("rollout", "negative std",
        c.rollout(&c.neg_std, &c.predictor, &[]), s(&c.neg_std)),
    rollout_slots_train_test_overlap => ("rollout", "train/test overlap",
        c.rollout(&c.overlap, &c.predictor, &[]), s(&c.overlap)),
    rollout_slots_no_statistics => ("rollout", "no statistics",
        c.rollout(&c.no_stats, &c.predictor, &[]), s(&c.no_stats)),
    rollout_slots_output_file_outside_folder => ("rollout", "output_file outside the folder",
        c.rollout(&c.escape, &c.predictor, &[]), s(&c.escape)),
    rollout_slots_statistics_of_wrong_width => ("rollout", "statistics of the wrong width",
        c.rollout(&c.short_stats, &c.predictor, &[]), s(&c.short_stats)),
    rollout_slots_folder_missing => ("rollout", "slots folder missing",
        c.rollout(&c.nope, &c.predictor, &[]), s(&c.nope)),
    rollout_missing_predictor_file => ("rollout", "predictor missing",
        c.rollout(&c.slots, &c.bad.missing, &[]), s(&c.bad.missing)),
    rollout_empty_predictor_file => ("rollout", "predictor empty",
        c.rollout(&c.slots, &c.bad.empty, &[]), s(&c.bad.empty)),
    rollout_garbage_predictor_file => ("rollout", "predictor garbage",
        c.rollout(&c.slots, &c.bad.garbage, &[]), s(&c.bad.garbage)),
    rollout_truncated_predictor_file => ("rollout", "predictor truncated",
        c.rollout(&c.slots, &c.bad.truncated, &[]), s(&c.bad.truncated)),
    rollout_header_only_predictor_file => ("rollout", "predictor header only",
        c.rollout(&c.slots, &c.bad.header_only, &[]), s(&c.bad.header_only)),
    rollout_oversized_header_predictor_file => ("rollout", "predictor oversized header",
        c.rollout(&c.slots, &c.bad.huge_header, &[]), s(&c.bad.huge_header)),
    rollout_bad_json_predictor_file => ("rollout", "predictor bad header JSON",
        c.rollout(&c.slots, &c.bad.bad_json, &[]), s(&c.bad.bad_json)),
    rollout_folder_as_predictor_file => ("rollout", "predictor a folder",
        c.rollout(&c.slots, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    rollout_predictor_of_another_layout => ("rollout", "a predictor of another layout",
        c.rollout(&c.slots, &c.other_layout, &[]), s(&c.other_layout)),
    rollout_predict_frames_0 => ("rollout", "--predict-frames 0",
        c.rollout(&c.slots, &c.predictor, &["--predict-frames", "0"]), "--predict-frames"),
    rollout_trajectories_0 => ("rollout", "--trajectories 0",
        c.rollout(&c.slots, &c.predictor, &["--trajectories", "0"]), "--trajectories"),
    rollout_shuffled_condition_trajectories_1 => ("rollout", "--condition shuffled --trajectories 1",
        c.rollout(&c.slots, &c.predictor, &["--condition", "shuffled", "--trajectories", "1"]),
        "--trajectories"),
    rollout_batch_0 => ("rollout", "--batch 0",
        c.rollout(&c.slots, &c.predictor, &["--batch", "0"]), "--batch"),
    rollout_stride_0 => ("rollout", "--stride 0",
        c.rollout(&c.slots, &c.predictor, &["--stride", "0"]), "--stride"),
    rollout_stride_99 => ("rollout", "--stride 99",
        c.rollout(&c.slots, &c.predictor, &["--stride", "99"]), "--stride"),
    rollout_predict_frames_100000 => ("rollout", "--predict-frames 100000",
        c.rollout(&c.slots, &c.predictor, &["--predict-frames", "100000"]), "frames"),
    rollout_split_bogus => ("rollout", "--split bogus",
        c.rollout(&c.slots, &c.predictor, &["--split", "bogus"]), "--split"),
    rollout_condition_bogus => ("rollout", "--condition bogus",
        c.rollout(&c.slots, &c.predictor, &["--condition", "bogus"]), "--condition"),
    rollout_out_under_proc => ("rollout", "--out under /proc",
        with_opt(c.rollout(&c.slots, &c.predictor, &[]), "--out", &c.proc_out), &c.proc_out),

    // ---- finetune
    finetune_missing_init_file => ("finetune", "init missing",
        c.finetune(&c.bad.missing, &c.slots, &[]), s(&c.bad.missing)),
    finetune_empty_init_file => ("finetune", "init empty",
        c.finetune(&c.bad.empty, &c.slots, &[]), s(&c.bad.empty)),
    finetune_garbage_init_file => ("finetune", "init garbage",
        c.finetune(&c.bad.garbage, &c.slots, &[]), s(&c.bad.garbage)),
    finetune_truncated_init_file => ("finetune", "init truncated",
        c.finetune(&c.bad.truncated, &c.slots, &[]), s(&c.bad.truncated)),
    finetune_header_only_init_file => ("finetune", "init header only",
        c.finetune(&c.bad.header_only, &c.slots, &[]), s(&c.bad.header_only)),
    finetune_oversized_header_init_file => ("finetune", "init oversized header",
        c.finetune(&c.bad.huge_header, &c.slots, &[]), s(&c.bad.huge_header)),
    finetune_bad_json_init_file => ("finetune", "init bad header JSON",
        c.finetune(&c.bad.bad_json, &c.slots, &[]), s(&c.bad.bad_json)),
    finetune_folder_as_init_file => ("finetune", "init a folder",
        c.finetune(&c.bad.a_folder, &c.slots, &[]), s(&c.bad.a_folder)),
    finetune_encoder_as_init => ("finetune", "an encoder as init",
        c.finetune(&c.encoder, &c.slots, &[]), s(&c.encoder)),
    finetune_predictor_of_another_layout => ("finetune", "a predictor of another layout",
        c.finetune(&c.other_layout, &c.slots, &[]), s(&c.other_layout)),
    finetune_slots_no_manifest => ("finetune", "no manifest",
        c.finetune(&c.ft_init, &c.no_manifest, &[]), s(&c.no_manifest)),
    finetune_slots_manifest_not_json => ("finetune", "manifest not JSON",
        c.finetune(&c.ft_init, &c.broken_json, &[]), s(&c.broken_json)),
    finetune_slots_negative_std => ("finetune", "negative std",
        c.finetune(&c.ft_init, &c.neg_std, &[]), s(&c.neg_std)),
    finetune_slots_train_test_overlap => ("finetune", "train/test overlap",
        c.finetune(&c.ft_init, &c.overlap, &[]), s(&c.overlap)),
    finetune_slots_no_statistics => ("finetune", "no statistics",
        c.finetune(&c.ft_init, &c.no_stats, &[]), s(&c.no_stats)),
    finetune_slots_output_file_outside_folder => ("finetune", "output_file outside the folder",
        c.finetune(&c.ft_init, &c.escape, &[]), s(&c.escape)),
    finetune_slots_statistics_of_wrong_width => ("finetune", "statistics of the wrong width",
        c.finetune(&c.ft_init, &c.short_stats, &[]), s(&c.short_stats)),
    finetune_slots_folder_missing => ("finetune", "slots folder missing",
        c.finetune(&c.ft_init, &c.nope, &[]), s(&c.nope)),
    finetune_inv_hidden_0 => ("finetune", "--inv-hidden 0",
        c.finetune(&c.ft_init, &c.slots, &["--inverse-dynamics", "0.05", "--inv-hidden", "0"]),
        "--inv-hidden"),
    finetune_batch_0 => ("finetune", "--batch 0",
        c.finetune(&c.ft_init, &c.slots, &["--batch", "0"]), "--batch"),
    finetune_batch_1_with_contrastive_loss => ("finetune", "--batch 1 with the contrastive loss",
        c.finetune(&c.ft_init, &c.slots, &["--batch", "1"]), "--batch"),
    finetune_batch_100000 => ("finetune", "--batch 100000",
        c.finetune(&c.ft_init, &c.slots, &["--batch", "100000"]), "--batch"),
    finetune_steps_0 => ("finetune", "--steps 0",
        c.finetune(&c.ft_init, &c.slots, &["--steps", "0"]), "--steps"),
    finetune_lr_0 => ("finetune", "--lr 0",
        c.finetune(&c.ft_init, &c.slots, &["--lr", "0"]), "learning rates"),
    finetune_lr_nan => ("finetune", "--lr NaN",
        c.finetune(&c.ft_init, &c.slots, &["--lr", "NaN"]), "--lr"),
    finetune_lr_inf => ("finetune", "--lr inf",
        c.finetune(&c.ft_init, &c.slots, &["--lr", "inf"]), "--lr"),
    finetune_action_lr_negative => ("finetune", "--action-lr -1",
        c.finetune(&c.ft_init, &c.slots, &["--action-lr", "-1"]), "learning rates"),
    finetune_weight_decay_nan => ("finetune", "--weight-decay NaN",
        c.finetune(&c.ft_init, &c.slots, &["--weight-decay", "NaN"]), "--weight-decay"),
    finetune_weight_decay_negative => ("finetune", "--weight-decay -1",
        c.finetune(&c.ft_init, &c.slots, &["--weight-decay", "-1"]), "--weight-decay"),
    finetune_margin_0 => ("finetune", "--margin 0",
        c.finetune(&c.ft_init, &c.slots, &["--margin", "0"]), "--margin"),
    finetune_contrastive_negative => ("finetune", "--contrastive -1",
        c.finetune(&c.ft_init, &c.slots, &["--contrastive", "-1"]), "loss weights"),
    finetune_ema_1 => ("finetune", "--ema 1",
        c.finetune(&c.ft_init, &c.slots, &["--ema", "1"]), "--ema"),
    finetune_ema_nan => ("finetune", "--ema NaN",
        c.finetune(&c.ft_init, &c.slots, &["--ema", "NaN"]), "--ema"),
    finetune_eval_every_0 => ("finetune", "--eval-every 0",
        c.finetune(&c.ft_init, &c.slots, &["--eval-every", "0"]), "--eval-every"),
    finetune_eval_horizon_0 => ("finetune", "--eval-horizon 0",
        c.finetune(&c.ft_init, &c.slots, &["--eval-horizon", "0"]), "--eval-horizon"),
    finetune_eval_horizon_100000 => ("finetune", "--eval-horizon 100000",
        c.finetune(&c.ft_init, &c.slots, &["--eval-horizon", "100000"]), "--eval-horizon"),
    finetune_eval_trajectories_1 => ("finetune", "--eval-trajectories 1",
        c.finetune(&c.ft_init, &c.slots, &["--eval-trajectories", "1"]), "--eval-trajectories"),
    finetune_clip_0 => ("finetune", "--clip 0",
        c.finetune(&c.ft_init, &c.slots, &["--clip", "0"]), "--clip"),
    finetune_clip_nan => ("finetune", "--clip NaN",
        c.finetune(&c.ft_init, &c.slots, &["--clip", "NaN"]), "--clip"),
    finetune_warmup_past_steps => ("finetune", "--warmup past --steps",
        c.finetune(&c.ft_init, &c.slots, &["--warmup", "10"]), "--warmup"),
    finetune_mask_99 => ("finetune", "--mask 99",
        c.finetune(&c.ft_init, &c.slots, &["--mask", "99"]), "--mask"),
    finetune_preset_bogus => ("finetune", "--preset bogus",
        c.finetune(&c.ft_init, &c.slots, &["--preset", "bogus"]), "--preset"),
    finetune_schedule_bogus => ("finetune", "--schedule bogus",
        c.finetune(&c.ft_init, &c.slots, &["--schedule", "bogus"]), "--schedule"),
    finetune_eval_ema_without_ema => ("finetune", "--eval-ema without an EMA",
        c.finetune(&c.ft_init, &c.slots, &["--eval-ema", "--ema", "0"]), "--eval-ema"),
    finetune_device_bogus => ("finetune", "--device bogus",
        c.finetune(&c.ft_init, &c.slots, &["--device", "tpu"]), "tpu"),
    finetune_out_under_proc => ("finetune", "--out under /proc",
        with_opt(c.finetune(&c.ft_init, &c.slots, &[]), "--out", &c.proc_out), &c.proc_out),

    // ---- aloe train
    aloe_train_slots_no_manifest => ("aloe train", "no manifest",
        c.aloe_train(&c.no_manifest, &[]), s(&c.no_manifest)),
    aloe_train_slots_manifest_not_json => ("aloe train", "manifest not JSON",
        c.aloe_train(&c.broken_json, &[]), s(&c.broken_json)),
    aloe_train_slots_negative_std => ("aloe train", "negative std",
        c.aloe_train(&c.neg_std, &[]), s(&c.neg_std)),
    aloe_train_slots_train_test_overlap => ("aloe train", "train/test overlap",
        c.aloe_train(&c.overlap, &[]), s(&c.overlap)),
    aloe_train_slots_no_statistics => ("aloe train", "no statistics",
        c.aloe_train(&c.no_stats, &[]), s(&c.no_stats)),
    aloe_train_slots_output_file_outside_folder => ("aloe train", "output_file outside the folder",
        c.aloe_train(&c.escape, &[]), s(&c.escape)),
    aloe_train_slots_statistics_of_wrong_width => ("aloe train", "statistics of the wrong width",
        c.aloe_train(&c.short_stats, &[]), s(&c.short_stats)),
    aloe_train_slots_folder_missing => ("aloe train", "slots folder missing",
        c.aloe_train(&c.nope, &[]), s(&c.nope)),
    aloe_train_missing_init_file => ("aloe train", "--init missing",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.missing)]), s(&c.bad.missing)),
    aloe_train_empty_init_file => ("aloe train", "--init empty",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.empty)]), s(&c.bad.empty)),
    aloe_train_garbage_init_file => ("aloe train", "--init garbage",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.garbage)]), s(&c.bad.garbage)),
    aloe_train_truncated_init_file => ("aloe train", "--init truncated",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.truncated)]), s(&c.bad.truncated)),
    aloe_train_header_only_init_file => ("aloe train", "--init header only",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.header_only)]), s(&c.bad.header_only)),
    aloe_train_oversized_header_init_file => ("aloe train", "--init oversized header",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.huge_header)]), s(&c.bad.huge_header)),
    aloe_train_bad_json_init_file => ("aloe train", "--init bad header JSON",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.bad_json)]), s(&c.bad.bad_json)),
    aloe_train_folder_as_init_file => ("aloe train", "--init a folder",
        c.aloe_train(&c.slots, &["--init", &s(&c.bad.a_folder)]), s(&c.bad.a_folder)),
    aloe_train_init_of_another_kind => ("aloe train", "--init of another kind",
        c.aloe_train(&c.slots, &["--init", &s(&c.predictor)]), "aloe_head"),
    aloe_train_init_with_a_shape_option => ("aloe train", "--init with a shape option",
        c.aloe_train(&c.slots, &["--init", &s(&c.head), "--layers", "2"]), "--init"),
    aloe_train_init_over_other_slots => ("aloe train", "--init over other slots",
        c.aloe_train(&c.slots, &["--init", &s(&c.other_head)]), s(&c.other_head)),
    aloe_train_too_few_instructions => ("aloe train", "two tasks (fewer than four instructions)",
        c.aloe_train(&c.slots, &[]), "distinct instructions"),
    aloe_train_steps_0 => ("aloe train", "--steps 0",
        c.aloe_train(&c.slots, &["--steps", "0"]), "--steps"),
    aloe_train_batch_0 => ("aloe train", "--batch 0",
        c.aloe_train(&c.slots, &["--batch", "0"]), "--batch"),
    aloe_train_lr_0 => ("aloe train", "--lr 0", c.aloe_train(&c.slots, &["--lr", "0"]), "--lr"),
    aloe_train_lr_nan => ("aloe train", "--lr NaN",
        c.aloe_train(&c.slots, &["--lr", "NaN"]), "--lr"),
    aloe_train_weight_decay_negative => ("aloe train", "--weight-decay -1",
        c.aloe_train(&c.slots, &["--weight-decay", "-1"]), "--weight-decay"),
    aloe_train_clip_0 => ("aloe train", "--clip 0",
        c.aloe_train(&c.slots, &["--clip", "0"]), "--clip"),
    aloe_train_ema_1 => ("aloe train", "--ema 1", c.aloe_train(&c.slots, &["--ema", "1"]), "--ema"),
    aloe_train_warmup_past_the_run => ("aloe train", "--warmup past the run",
        c.aloe_train(&c.slots, &["--warmup", "5"]), "--warmup"),
    aloe_train_eval_every_0 => ("aloe train", "--eval-every 0",
        c.aloe_train(&c.slots, &["--eval-every", "0"]), "--eval-every"),
    aloe_train_eval_batch_0 => ("aloe train", "--eval-batch 0",
        c.aloe_train(&c.slots, &["--eval-batch", "0"]), "--eval-batch"),
    aloe_train_question_without_words => ("aloe train", "--question without words",
        c.aloe_train(&c.slots, &["--question", " ? "]), "--question"),
    aloe_train_frames_0 => ("aloe train", "--frames 0",
        c.aloe_train(&c.slots, &["--frames", "0"]), "--frames"),
    aloe_train_layers_0 => ("aloe train", "--layers 0",
        c.aloe_train(&c.slots, &["--layers", "0"]), "--layers"),
    aloe_train_dropout_1 => ("aloe train", "--dropout 1",
        c.aloe_train(&c.slots, &["--dropout", "1"]), "--dropout"),
    aloe_train_schedule_bogus => ("aloe train", "--schedule bogus",
        c.aloe_train(&c.slots, &["--schedule", "bogus"]), "--schedule"),
    aloe_train_seed_negative => ("aloe train", "--seed -1",
        c.aloe_train(&c.slots, &["--seed", "-1"]), "--seed"),
    aloe_train_device_bogus => ("aloe train", "--device bogus",
        c.aloe_train(&c.slots, &["--device", "tpu"]), "tpu"),

    // ---- sweep
    sweep_slots_no_manifest => ("sweep", "no manifest",
        c.sweep(&c.no_manifest, &c.head, &c.predictor, &[]), s(&c.no_manifest)),
    sweep_slots_manifest_not_json => ("sweep", "manifest not JSON",
        c.sweep(&c.broken_json, &c.head, &c.predictor, &[]), s(&c.broken_json)),
    sweep_slots_negative_std => ("sweep", "negative std",
        c.sweep(&c.neg_std, &c.head, &c.predictor, &[]), s(&c.neg_std)),
    sweep_slots_train_test_overlap => ("sweep", "train/test overlap",
        c.sweep(&c.overlap, &c.head, &c.predictor, &[]), s(&c.overlap)),
    sweep_slots_no_statistics => ("sweep", "no statistics",
        c.sweep(&c.no_stats, &c.head, &c.predictor, &[]), s(&c.no_stats)),
    sweep_slots_output_file_outside_folder => ("sweep", "output_file outside the folder",
        c.sweep(&c.escape, &c.head, &c.predictor, &[]), s(&c.escape)),
    sweep_slots_statistics_of_wrong_width => ("sweep", "statistics of the wrong width",
        c.sweep(&c.short_stats, &c.head, &c.predictor, &[]), s(&c.short_stats)),
    sweep_slots_folder_missing => ("sweep", "slots folder missing",
        c.sweep(&c.nope, &c.head, &c.predictor, &[]), s(&c.nope)),
    sweep_missing_head_file => ("sweep", "head missing",
        c.sweep(&c.slots, &c.bad.missing, &c.predictor, &[]), s(&c.bad.missing)),
    sweep_missing_predictor_file => ("sweep", "predictor missing",
        c.sweep(&c.slots, &c.head, &c.bad.missing, &[]), s(&c.bad.missing)),
    sweep_empty_head_file => ("sweep", "head empty",
        c.sweep(&c.slots, &c.bad.empty, &c.predictor, &[]), s(&c.bad.empty)),
    sweep_empty_predictor_file => ("sweep", "predictor empty",
        c.sweep(&c.slots, &c.head, &c.bad.empty, &[]), s(&c.bad.empty)),
    sweep_garbage_head_file => ("sweep", "head garbage",
        c.sweep(&c.slots, &c.bad.garbage, &c.predictor, &[]), s(&c.bad.garbage)),
    sweep_garbage_predictor_file => ("sweep", "predictor garbage",
        c.sweep(&c.slots, &c.head, &c.bad.garbage, &[]), s(&c.bad.garbage)),
    sweep_truncated_head_file => ("sweep", "head truncated",
        c.sweep(&c.slots, &c.bad.truncated, &c.predictor, &[]), s(&c.bad.truncated)),
    sweep_truncated_predictor_file => ("sweep", "predictor truncated",
        c.sweep(&c.slots, &c.head, &c.bad.truncated, &[]), s(&c.bad.truncated)),
    sweep_header_only_head_file => ("sweep", "head header only",
        c.sweep(&c.slots, &c.bad.header_only, &c.predictor, &[]), s(&c.bad.header_only)),
    sweep_header_only_predictor_file => ("sweep", "predictor header only",
        c.sweep(&c.slots, &c.head, &c.bad.header_only, &[]), s(&c.bad.header_only)),
    sweep_oversized_header_head_file => ("sweep", "head oversized header",
        c.sweep(&c.slots, &c.bad.huge_header, &c.predictor, &[]), s(&c.bad.huge_header)),
    sweep_oversized_header_predictor_file => ("sweep", "predictor oversized header",
        c.sweep(&c.slots, &c.head, &c.bad.huge_header, &[]), s(&c.bad.huge_header)),
    sweep_bad_json_head_file => ("sweep", "head bad header JSON",
        c.sweep(&c.slots, &c.bad.bad_json, &c.predictor, &[]), s(&c.bad.bad_json)),
    sweep_bad_json_predictor_file => ("sweep", "predictor bad header JSON",
        c.sweep(&c.slots, &c.head, &c.bad.bad_json, &[]), s(&c.bad.bad_json)),
    sweep_folder_as_head_file => ("sweep", "head a folder",
        c.sweep(&c.slots, &c.bad.a_folder, &c.predictor, &[]), s(&c.bad.a_folder)),
    sweep_folder_as_predictor_file => ("sweep", "predictor a folder",
        c.sweep(&c.slots, &c.head, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    sweep_head_of_another_kind => ("sweep", "a head of another kind",
        c.sweep(&c.slots, &c.predictor, &c.predictor, &[]), "aloe_head"),
    sweep_head_over_other_slots => ("sweep", "a head over other slots",
        c.sweep(&c.slots, &c.other_head, &c.predictor, &[]), s(&c.other_head)),
    sweep_predictor_of_another_layout => ("sweep", "a predictor of another layout",
        c.sweep(&c.slots, &c.head, &c.other_layout, &[]), s(&c.other_layout)),
    sweep_too_few_instructions => ("sweep", "two tasks (fewer than four instructions)",
        c.sweep(&c.slots, &c.head, &c.predictor, &[]), "distinct instructions"),
    sweep_fractions_1 => ("sweep", "--fractions 1",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "1"]), "--fractions"),
    sweep_fractions_0 => ("sweep", "--fractions 0",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "0"]), "--fractions"),
    sweep_fractions_negative => ("sweep", "--fractions -0.5",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "-0.5"]), "--fractions"),
    sweep_fractions_nan => ("sweep", "--fractions NaN",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "NaN"]), "--fractions"),
    sweep_fractions_repeated => ("sweep", "--fractions twice",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "0.5,0.5"]), "--fractions"),
    sweep_fractions_not_a_number => ("sweep", "--fractions x",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--fractions", "x"]), "--fractions"),
    sweep_trajectories_0 => ("sweep", "--trajectories 0",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--trajectories", "0"]), "--trajectories"),
    sweep_bootstrap_0 => ("sweep", "--bootstrap 0",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--bootstrap", "0"]), "--bootstrap"),
    sweep_batch_0 => ("sweep", "--batch 0",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--batch", "0"]), "--batch"),
    sweep_stride_0 => ("sweep", "--stride 0",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--stride", "0"]), "--stride"),
    sweep_stride_99 => ("sweep", "--stride 99",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--stride", "99"]), "--stride"),
    sweep_device_bogus => ("sweep", "--device bogus",
        c.sweep(&c.slots, &c.head, &c.predictor, &["--device", "tpu"]), "tpu"),

    // ---- plan score
    plan_score_goal_with_another_slot_count => ("plan score", "a goal with another slot count",
        c.score(&c.p_hist, &c.goal_other_n, &c.p_cands, &[]), s(&c.goal_other_n)),
    plan_score_goal_without_proprio => ("plan score", "a goal without proprio",
        c.score(&c.p_hist, &c.goal_no_proprio, &c.p_cands, &[]), s(&c.goal_no_proprio)),
    plan_score_candidates_of_wrong_action_width => ("plan score",
        "candidates of the wrong action width",
        c.score(&c.p_hist, &c.p_goal, &c.cands_wide, &[]), s(&c.cands_wide)),
    plan_score_candidates_without_horizon_axis => ("plan score",
        "candidates without a horizon axis",
        c.score(&c.p_hist, &c.p_goal, &c.cands_rank2, &[]), s(&c.cands_rank2)),
    plan_score_zero_candidates => ("plan score", "zero candidates",
        c.score(&c.p_hist, &c.p_goal, &c.cands_empty, &[]), s(&c.cands_empty)),
    plan_score_history_longer_than_window => ("plan score", "a history longer than the window",
        c.score(&c.hist_long, &c.p_goal, &c.p_cands, &[]), s(&c.hist_long)),
    plan_score_nan_history => ("plan score", "a NaN history",
        c.score(&c.hist_nan, &c.p_goal, &c.p_cands, &[]), s(&c.hist_nan)),
    plan_score_negative_proprio_weight => ("plan score", "a negative proprio weight",
        c.score(&c.p_hist, &c.p_goal, &c.p_cands, &["--proprio-weight", "-1"]), "proprio weight"),
    plan_score_unknown_distance => ("plan score", "an unknown distance",
        c.score(&c.p_hist, &c.p_goal, &c.p_cands, &["--distance", "l2"]), "--distance"),
    plan_score_batch_0 => ("plan score", "--batch 0",
        c.score(&c.p_hist, &c.p_goal, &c.p_cands, &["--batch", "0"]), "--batch"),
    plan_score_video_only_predictor => ("plan score", "a video-only predictor",
        with_opt(c.score(&c.p_hist, &c.p_goal, &c.p_cands, &[]), "--predictor", &c.video_only),
        "action token"),
    plan_score_missing_candidates_file => ("plan score", "candidates: missing",
        c.score(&c.p_hist, &c.p_goal, &c.bad.missing, &[]), s(&c.bad.missing)),
    plan_score_missing_goal_file => ("plan score", "goal: missing",
        c.score(&c.p_hist, &c.bad.missing, &c.p_cands, &[]), s(&c.bad.missing)),
    plan_score_empty_candidates_file => ("plan score", "candidates: empty",
        c.score(&c.p_hist, &c.p_goal, &c.bad.empty, &[]), s(&c.bad.empty)),
    plan_score_empty_goal_file => ("plan score", "goal: empty",
        c.score(&c.p_hist, &c.bad.empty, &c.p_cands, &[]), s(&c.bad.empty)),
    plan_score_garbage_candidates_file => ("plan score", "candidates: garbage",
        c.score(&c.p_hist, &c.p_goal, &c.bad.garbage, &[]), s(&c.bad.garbage)),
    plan_score_garbage_goal_file => ("plan score", "goal: garbage",
        c.score(&c.p_hist, &c.bad.garbage, &c.p_cands, &[]), s(&c.bad.garbage)),
    plan_score_truncated_candidates_file => ("plan score", "candidates: truncated",
        c.score(&c.p_hist, &c.p_goal, &c.bad.truncated, &[]), s(&c.bad.truncated)),
    plan_score_truncated_goal_file => ("plan score", "goal: truncated",
        c.score(&c.p_hist, &c.bad.truncated, &c.p_cands, &[]), s(&c.bad.truncated)),
    plan_score_header_only_candidates_file => ("plan score", "candidates: header only",
        c.score(&c.p_hist, &c.p_goal, &c.bad.header_only, &[]), s(&c.bad.header_only)),
    plan_score_header_only_goal_file => ("plan score", "goal: header only",
        c.score(&c.p_hist, &c.bad.header_only, &c.p_cands, &[]), s(&c.bad.header_only)),
    plan_score_oversized_header_candidates_file => ("plan score", "candidates: oversized header",
        c.score(&c.p_hist, &c.p_goal, &c.bad.huge_header, &[]), s(&c.bad.huge_header)),
    plan_score_oversized_header_goal_file => ("plan score", "goal: oversized header",
        c.score(&c.p_hist, &c.bad.huge_header, &c.p_cands, &[]), s(&c.bad.huge_header)),
    plan_score_bad_json_candidates_file => ("plan score", "candidates: bad header JSON",
        c.score(&c.p_hist, &c.p_goal, &c.bad.bad_json, &[]), s(&c.bad.bad_json)),
    plan_score_bad_json_goal_file => ("plan score", "goal: bad header JSON",
        c.score(&c.p_hist, &c.bad.bad_json, &c.p_cands, &[]), s(&c.bad.bad_json)),
    plan_score_folder_as_candidates_file => ("plan score", "candidates: a folder",
        c.score(&c.p_hist, &c.p_goal, &c.bad.a_folder, &[]), s(&c.bad.a_folder)),
    plan_score_folder_as_goal_file => ("plan score", "goal: a folder",
        c.score(&c.p_hist, &c.bad.a_folder, &c.p_cands, &[]), s(&c.bad.a_folder)),

    // ---- plan (CEM)
    plan_samples_1 => ("plan", "--samples 1", c.cem(&["--samples", "1"]), "--samples"),
    plan_elites_1 => ("plan", "--elites 1", c.cem(&["--elites", "1"]), "--elites"),
    plan_elites_above_samples => ("plan", "--elites above --samples",
        c.cem(&["--elites", "9"]), "--elites"),
    plan_iterations_0 => ("plan", "--iterations 0",
        c.cem(&["--iterations", "0"]), "--iterations"),
    plan_horizon_0 => ("plan", "--horizon 0", c.cem(&["--horizon", "0"]), "--horizon"),
    plan_init_std_0 => ("plan", "--init-std 0", c.cem(&["--init-std", "0"]), "--init-std"),
    plan_init_std_nan => ("plan", "--init-std NaN",
        c.cem(&["--init-std", "NaN"]), "--init-std"),
    plan_seed_negative => ("plan", "--seed -1", c.cem(&["--seed", "-1"]), "--seed"),
    plan_slots_missing => ("plan", "--slots missing",
        c.cem(&["--slots", "/nonexistent/slots"]), "/nonexistent/slots"),
    plan_no_goal => ("plan", "no --goal", without_opt(c.cem(&[]), "--goal"), "--goal"),
    plan_goal_with_another_slot_count => ("plan", "a goal with another slot count",
        with_opt(c.cem(&[]), "--goal", &c.goal_other_n), s(&c.goal_other_n)),
    plan_out_under_a_file => ("plan", "an output in a missing folder's file",
        with_opt(c.cem(&[]), "--out", c.p_cands.join("plan.safetensors")),
        s(c.p_cands.join("plan.safetensors"))),

    // ---- plan eval
    plan_eval_horizon_beyond_the_demo => ("plan eval", "a horizon beyond the demo",
        c.plan_eval(&["--horizon", "999"]), s(c.slots.join("manifest.json"))),
    plan_eval_windows_0 => ("plan eval", "--windows 0",
        c.plan_eval(&["--windows", "0"]), "--windows"),
    plan_eval_history_frames_0 => ("plan eval", "--history-frames 0",
        c.plan_eval(&["--history-frames", "0"]), "--history-frames"),
    plan_eval_history_frames_beyond_window => ("plan eval", "--history-frames beyond the window",
        c.plan_eval(&["--history-frames", "99", "--horizon", "99"]), s(&c.predictor)),
    plan_eval_bootstrap_0 => ("plan eval", "--bootstrap 0",
        c.plan_eval(&["--bootstrap", "0"]), "--bootstrap"),
    plan_eval_elites_1 => ("plan eval", "--elites 1",
        c.plan_eval(&["--elites", "1"]), "--elites"),
    plan_eval_predictor_of_another_layout => ("plan eval", "a predictor of another layout",
        with_opt(c.plan_eval(&[]), "--predictor", &c.other_layout), s(&c.other_layout)),

    // ---- plan closed-loop
    plan_closed_loop_episodes_0 => ("plan closed-loop", "--episodes 0",
        c.closed_loop(&["--episodes", "0"]), "--episodes"),
    plan_closed_loop_tolerance_0 => ("plan closed-loop", "--tolerance 0",
        c.closed_loop(&["--tolerance", "0"]), "--tolerance"),
    plan_closed_loop_receding_above_horizon => ("plan closed-loop", "--receding above the horizon",
        c.closed_loop(&["--receding", "9"]), "--receding"),
    plan_closed_loop_strip_episode_out_of_range => ("plan closed-loop",
        "--strip-episode out of range",
        c.closed_loop(&["--strip-episode", "6"]), "--strip-episode"),
    plan_closed_loop_image_size_4 => ("plan closed-loop", "--image-size 4",
        c.closed_loop(&["--image-size", "4"]), "--image-size"),
    plan_closed_loop_eval_budget_0 => ("plan closed-loop", "--eval-budget 0",
        c.closed_loop(&["--eval-budget", "0"]), "--eval-budget"),
    plan_closed_loop_missing_encoder_file => ("plan closed-loop", "encoder: missing",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.missing), s(&c.bad.missing)),
    plan_closed_loop_empty_encoder_file => ("plan closed-loop", "encoder: empty",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.empty), s(&c.bad.empty)),
    plan_closed_loop_garbage_encoder_file => ("plan closed-loop", "encoder: garbage",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.garbage), s(&c.bad.garbage)),
    plan_closed_loop_truncated_encoder_file => ("plan closed-loop", "encoder: truncated",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.truncated), s(&c.bad.truncated)),
    plan_closed_loop_header_only_encoder_file => ("plan closed-loop", "encoder: header only",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.header_only), s(&c.bad.header_only)),
    plan_closed_loop_oversized_header_encoder_file => ("plan closed-loop",
        "encoder: oversized header",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.huge_header), s(&c.bad.huge_header)),
    plan_closed_loop_bad_json_encoder_file => ("plan closed-loop", "encoder: bad header JSON",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.bad_json), s(&c.bad.bad_json)),
    plan_closed_loop_folder_as_encoder_file => ("plan closed-loop", "encoder: a folder",
        with_opt(c.closed_loop(&[]), "--encoder", &c.bad.a_folder), s(&c.bad.a_folder)),

    // ---- plan combine
    plan_combine_missing_report => ("plan combine", "report: missing",
        argv!["plan", "combine", "--report", &c.bad.missing, "--report", &c.bad.missing,
            "--out", c.o("combined")], s(&c.bad.missing)),
    plan_combine_empty_report => ("plan combine", "report: empty",
        argv!["plan", "combine", "--report", &c.bad.empty, "--report", &c.bad.empty,
            "--out", c.o("combined")], s(&c.bad.empty)),
    plan_combine_garbage_report => ("plan combine", "report: garbage",
        argv!["plan", "combine", "--report", &c.bad.garbage, "--report", &c.bad.garbage,
            "--out", c.o("combined")], s(&c.bad.garbage)),
    plan_combine_folder_without_report => ("plan combine", "report: a folder without one",
        argv!["plan", "combine", "--report", &c.bad.a_folder, "--report", &c.bad.a_folder,
            "--out", c.o("combined")], s(&c.bad.a_folder)),
    plan_combine_report_of_another_kind => ("plan combine", "report: a slot manifest",
        argv!["plan", "combine", "--report", c.slots.join("manifest.json"),
            "--report", c.slots.join("manifest.json"), "--out", c.o("combined")],
        s(c.slots.join("manifest.json"))),
    plan_combine_one_report => ("plan combine", "one report only",
        argv!["plan", "combine", "--report", &c.bad.missing, "--out", c.o("combined")],
        "--report"),

    // ---- plan join
    plan_join_missing_report => ("plan join", "report: missing",
        argv!["plan", "join", "--report", &c.bad.missing, "--report", &c.bad.missing,
            "--out", c.o("joined")], s(&c.bad.missing)),
    plan_join_garbage_report => ("plan join", "report: garbage",
        argv!["plan", "join", "--report", &c.bad.garbage, "--report", &c.bad.garbage,
            "--out", c.o("joined")], s(&c.bad.garbage)),
    plan_join_report_of_another_kind => ("plan join", "report: a slot manifest",
        argv!["plan", "join", "--report", c.slots.join("manifest.json"),
            "--report", c.slots.join("manifest.json"), "--out", c.o("joined")],
        s(c.slots.join("manifest.json"))),
    plan_join_one_report => ("plan join", "one report only",
        argv!["plan", "join", "--report", &c.bad.missing, "--out", c.o("joined")],
        "--report"),

    // ---- plan recipes
    plan_recipes_missing_report => ("plan recipes", "report: missing",
        argv!["plan", "recipes", "--report", &c.bad.missing, "--recipe", "a=b",
            "--out", c.o("recipes")], s(&c.bad.missing)),
    plan_recipes_garbage_report => ("plan recipes", "report: garbage",
        argv!["plan", "recipes", "--report", &c.bad.garbage, "--recipe", "a=b",
            "--out", c.o("recipes")], s(&c.bad.garbage)),
    plan_recipes_empty_run_name => ("plan recipes", "--recipe with an empty row name",
        argv!["plan", "recipes", "--report", &c.bad.missing, "--recipe", "a=b,",
            "--out", c.o("recipes")], "--recipe"),
    plan_recipes_resamples_0 => ("plan recipes", "--resamples 0",
        argv!["plan", "recipes", "--report", &c.bad.missing, "--recipe", "a=b",
            "--resamples", "0", "--out", c.o("recipes")], "--resamples"),

    // ---- study
    study_splits_out_parent_missing => ("study splits", "--out's parent missing",
        c.study_splits(&c.nope.join("study"), &[]), s(&c.nope)),
    study_splits_out_under_proc => ("study splits", "--out under /proc",
        c.study_splits(Path::new(&c.proc_out), &[]), "/proc/ljepa-test"),
    study_splits_out_is_a_file => ("study splits", "--out a file",
        c.study_splits(&c.good_clip, &[]), s(&c.good_clip)),
    study_splits_resume_from_corrupt_manifest => ("study splits", "--out holds a corrupt splits.json",
        c.study_splits(&c.corrupt_study, &[]), s(c.corrupt_study.join("splits.json"))),
    study_splits_resume_from_other_format_version => ("study splits",
        "--out holds a splits.json of another format version",
        c.study_splits(&c.other_version_study, &[]), "format_version 99"),
    study_splits_tasks_0 => ("study splits", "--tasks 0",
        c.study_splits(&c.o("st"), &["--tasks", "0"]), "--tasks"),
    study_splits_tasks_101 => ("study splits", "--tasks 101",
        c.study_splits(&c.o("st"), &["--tasks", "101"]), "--tasks"),
    study_splits_test_demos_0 => ("study splits", "--test-demos 0",
        c.study_splits(&c.o("st"), &["--test-demos", "0"]), "--test-demos"),
    study_splits_first_demos_0 => ("study splits", "--first-demos 0",
        c.study_splits(&c.o("st"), &["--first-demos", "0"]), "--first-demos"),
    study_splits_max_steps_below_min_steps => ("study splits", "--max-steps below --min-steps",
        c.study_splits(&c.o("st"), &["--max-steps", "4"]), "--max-steps"),
    study_splits_seed_on_a_committed_stream => ("study splits",
        "--seed 100: the fine-tuning set on the demo predictor's streams",
        c.study_splits(&c.o("st"), &["--seed", "100"]), "--seed 100"),
    study_splits_seed_overflows => ("study splits", "--seed u64::MAX (seed + 200 overflows)",
        c.study_splits(&c.o("st"), &["--seed", "18446744073709551615"]), "too large"),
    study_check_leaks_missing_manifest => ("study check-leaks", "--splits missing",
        argv!["study", "check-leaks", "--splits", &c.bad.missing], s(&c.bad.missing)),
    study_check_leaks_folder_as_manifest => ("study check-leaks", "--splits a folder",
        argv!["study", "check-leaks", "--splits", &c.bad.a_folder], s(&c.bad.a_folder)),
    study_check_leaks_corrupt_manifest => ("study check-leaks", "a corrupt splits.json",
        argv!["study", "check-leaks", "--splits", c.corrupt_study.join("splits.json")],
        s(c.corrupt_study.join("splits.json"))),
    study_check_leaks_other_format_version => ("study check-leaks",
        "a splits.json of another format version",
        argv!["study", "check-leaks", "--splits", c.other_version_study.join("splits.json")],
        "format_version 99"),
    study_check_leaks_not_a_manifest => ("study check-leaks", "a slots manifest as --splits",
        argv!["study", "check-leaks", "--splits", c.slots.join("manifest.json")],
        s(c.slots.join("manifest.json"))),

    study_compare_missing_report => ("study compare", "--report missing",
        argv!["study", "compare", "--report", &c.bad.missing, "--recipe", "v6b=a0"], s(&c.bad.missing)),
    study_compare_folder_as_report => ("study compare", "--report a folder",
        argv!["study", "compare", "--report", &c.bad.a_folder, "--recipe", "v6b=a0"], s(&c.bad.a_folder)),
    study_compare_slots_manifest_as_report => ("study compare", "a slots manifest as --report",
        argv!["study", "compare", "--report", c.slots.join("manifest.json"), "--recipe", "v6b=a0"],
        "not an action-sensitivity report"),
    study_compare_unknown_run => ("study compare", "a recipe run the report does not hold",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b=a0,a9"], "\"a9\""),
    study_compare_recipe_without_runs => ("study compare", "--recipe without =RUN",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b"], "NAME=RUN"),
    study_compare_pair_without_colon => ("study compare", "--compare without A:B",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b=a0", "--compare", "v6b"], "A:B"),
    study_compare_unknown_pair => ("study compare", "--compare naming no recipe",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b=a0", "--compare", "v6b:v6e"],
        "no recipe named \"v6e\""),
    study_compare_zero_resamples => ("study compare", "--resamples 0",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b=a0", "--resamples", "0"],
        "--resamples"),
    study_compare_out_under_proc => ("study compare", "--out under /proc",
        argv!["study", "compare", "--report", &c.study_report, "--recipe", "v6b=a0", "--out", &c.proc_out],
        "/proc/ljepa-test"),
    extract_stats_from_missing => ("extract", "--stats-from missing",
        c.extract(&c.encoder, &c.data, &["--stats-from", c.nope.to_str().unwrap()]), s(&c.nope)),
    extract_stats_from_without_manifest => ("extract", "--stats-from a folder without manifest.json",
        c.extract(&c.encoder, &c.data, &["--stats-from", c.no_manifest.to_str().unwrap()]), "--stats-from"),
    extract_stats_from_broken_manifest => ("extract", "--stats-from a folder whose manifest is not JSON",
        c.extract(&c.encoder, &c.data, &["--stats-from", c.broken_json.to_str().unwrap()]), s(&c.broken_json)),

    // ---- no subcommand
    no_subcommand => ("(none)", "no subcommand", vec![], "Usage"),
    unknown_subcommand => ("(none)", "an unknown subcommand", argv!["train"], "train"),
}
