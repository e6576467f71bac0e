//! No panic is reachable from the command line. Every subcommand is driven with a table of
//! malformed inputs and options (missing, empty, truncated, garbage and oversized files, files of
//! the wrong kind, zero-size and NaN tensors, wrong dtypes and shapes, hand-edited manifests,
//! models that do not fit the data, zero, negative, NaN and out-of-range options, outputs that
//! cannot be written). Each must end with exit code 1 (a failure, reported) or 2 (a usage
//! error, from the argument parser), never 101 (a panic), with one `error:` line that names the
//! file or option at fault, and without leaving any file or folder behind that was not there.

mod common;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use common::*;

struct Case {
    command: &'static str,
    what: String,
    args: Vec<String>,
    /// What the error must name (a path or an option).
    names: String,
}

/// Every path under `dir`, files and folders.
fn listing(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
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

fn s(x: impl AsRef<std::ffi::OsStr>) -> String {
    x.as_ref().to_string_lossy().into_owned()
}

/// Broken files of every sort, by name.
fn bad_files(dir: &Path, valid: &Path) -> Vec<(&'static str, PathBuf)> {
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
    vec![
        ("missing", p("missing.safetensors")),
        ("empty", p("empty.safetensors")),
        ("garbage", p("garbage.safetensors")),
        ("truncated", p("truncated.safetensors")),
        ("header only", p("header_only.safetensors")),
        ("oversized header", p("huge_header.safetensors")),
        ("bad header JSON", p("bad_json.safetensors")),
        ("a folder", p("a_folder.safetensors")),
    ]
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

#[test]
fn malformed_inputs_and_options_never_panic_and_leave_nothing_behind() {
    let root_dir = tempfile::tempdir().unwrap();
    let base = root_dir.path();
    let inp = base.join("inputs");
    let outs = base.join("outs");
    std::fs::create_dir_all(&inp).unwrap();
    std::fs::create_dir_all(&outs).unwrap();
    let dev = Device::Cpu;

    // valid inputs, from which the broken ones are made
    let encoder = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let predictor = fixture_dir("tiny", "report").join("predictor.safetensors");
    let other_layout = fixture_dir("tiny", "predictor").join("pusht/predictor.safetensors");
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
    let wrong_dtype_clip = {
        let path = inp.join("i64_clip.safetensors");
        let t = Tensor::zeros((2, 24, 24, 3), DType::I64, &dev).unwrap();
        save(&path, &[("rgb", t)], None);
        path
    };
    let cfg: libero_jepa::models::cjepa::CjepaConfig =
        libero_jepa::checkpoint::LjepaFile::open(&predictor, &dev)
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

    let o = |name: &str| outs.join(name);
    let proc_out = "/proc/ljepa-test/out".to_string();
    let mut cases: Vec<Case> = vec![];
    let mut add = |command: &'static str, what: &str, args: Vec<String>, names: String| {
        cases.push(Case {
            command,
            what: what.to_string(),
            args,
            names,
        })
    };

    // ---- inspect
    for (what, f) in &bad {
        add("inspect", what, vec!["inspect".into(), s(f)], s(f));
    }
    add(
        "inspect",
        "a clip (not an ljepa file)",
        vec!["inspect".into(), s(&good_clip)],
        s(&good_clip),
    );

    // ---- encode
    let encode = |enc: &Path, frames: &Path, out: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "encode".into(),
            "--encoder".into(),
            s(enc),
            "--frames".into(),
            s(frames),
            "--out".into(),
            s(out),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, f) in &bad {
        add(
            "encode",
            &format!("encoder {what}"),
            encode(f, &good_clip, &o("e.safetensors"), &[]),
            s(f),
        );
        add(
            "encode",
            &format!("clip {what}"),
            encode(&encoder, f, &o("e.safetensors"), &[]),
            s(f),
        );
    }
    add(
        "encode",
        "a predictor as encoder",
        encode(&predictor, &good_clip, &o("e.safetensors"), &[]),
        s(&predictor),
    );
    for (what, shape) in [
        ("rgb height 0", vec![2usize, 0, 24, 3]),
        ("rgb width 0", vec![2, 24, 0, 3]),
        ("rgb T = 0", vec![0, 24, 24, 3]),
        ("batched rgb B = 0", vec![0, 2, 24, 24, 3]),
        ("batched rgb T = 0", vec![2, 0, 24, 24, 3]),
        ("rgb 4 channels", vec![2, 24, 24, 4]),
        ("rgb rank 3", vec![24, 24, 3]),
    ] {
        let f = rgb(
            &format!("{}.safetensors", what.replace(' ', "_").replace('=', "")),
            &shape,
        );
        add(
            "encode",
            what,
            encode(&encoder, &f, &o("e.safetensors"), &[]),
            s(&f),
        );
    }
    add(
        "encode",
        "NaN frames",
        encode(&encoder, &nan_frames, &o("e.safetensors"), &[]),
        s(&nan_frames),
    );
    add(
        "encode",
        "i64 rgb",
        encode(&encoder, &wrong_dtype_clip, &o("e.safetensors"), &[]),
        s(&wrong_dtype_clip),
    );
    add(
        "encode",
        "--frame-batch 0",
        encode(
            &encoder,
            &good_clip,
            &o("e.safetensors"),
            &["--frame-batch", "0"],
        ),
        "--frame-batch".into(),
    );
    add(
        "encode",
        "--frame-batch -1",
        encode(
            &encoder,
            &good_clip,
            &o("e.safetensors"),
            &["--frame-batch", "-1"],
        ),
        "--frame-batch".into(),
    );
    add(
        "encode",
        "--out under /proc",
        encode(&encoder, &good_clip, Path::new(&proc_out), &[]),
        proc_out.clone(),
    );
    add(
        "encode",
        "--out a folder",
        encode(&encoder, &good_clip, &inp.join("a_folder.safetensors"), &[]),
        s(inp.join("a_folder.safetensors")),
    );
    add(
        "encode",
        "--device bogus",
        encode(
            &encoder,
            &good_clip,
            &o("e.safetensors"),
            &["--device", "tpu"],
        ),
        "tpu".into(),
    );

    // ---- synth
    let synth = |extra: &[&str]| -> Vec<String> {
        let mut v = vec!["synth".into(), "--out".into(), s(o("synth"))];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, extra, names) in [
        ("--tasks 0", vec!["--tasks", "0"], "--tasks"),
        ("--tasks 101", vec!["--tasks", "101"], "--tasks"),
        ("--tasks 1000", vec!["--tasks", "1000"], "--tasks"),
        ("--tasks -1", vec!["--tasks", "-1"], "--tasks"),
        ("--demos 0", vec!["--demos", "0"], "--demos"),
        ("--image-size 0", vec!["--image-size", "0"], "--image-size"),
        (
            "--image-size 100000",
            vec!["--image-size", "100000"],
            "--image-size",
        ),
        ("--min-steps 0", vec!["--min-steps", "0"], "--min-steps"),
        (
            "--max-steps below --min-steps",
            vec!["--min-steps", "40", "--max-steps", "20"],
            "--max-steps",
        ),
        ("--variant bogus", vec!["--variant", "bogus"], "--variant"),
        ("--seed NaN", vec!["--seed", "NaN"], "--seed"),
    ] {
        add("synth", what, synth(&extra), names.into());
    }
    add(
        "synth",
        "--out under /proc",
        vec![
            "synth".into(),
            "--out".into(),
            proc_out.clone(),
            "--tasks".into(),
            "1".into(),
            "--demos".into(),
            "1".into(),
        ],
        "/proc/ljepa-test".into(),
    );

    // ---- extract
    let extract = |enc: &Path, data: &Path, out: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "extract".into(),
            "--encoder".into(),
            s(enc),
            "--data".into(),
            s(data),
            "--out".into(),
            s(out),
            "--no-progress".into(),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, f) in &bad {
        add(
            "extract",
            &format!("encoder {what}"),
            extract(f, &data, &o("x"), &[]),
            s(f),
        );
    }
    add(
        "extract",
        "a predictor as encoder",
        extract(&predictor, &data, &o("x"), &[]),
        s(&predictor),
    );
    add(
        "extract",
        "--data missing",
        extract(&encoder, &base.join("nope"), &o("x"), &[]),
        s(base.join("nope")),
    );
    add(
        "extract",
        "--data a file",
        extract(&encoder, &good_clip, &o("x"), &[]),
        s(&good_clip),
    );
    add(
        "extract",
        "--data without task files",
        extract(&encoder, &empty_data, &o("x"), &[]),
        s(&empty_data),
    );
    add(
        "extract",
        "a truncated task file",
        extract(&encoder, &bad_hdf5_data, &o("x"), &[]),
        "X_demo.hdf5".into(),
    );
    add(
        "extract",
        "--out is --data",
        extract(&encoder, &data, &data, &[]),
        "--out".into(),
    );
    add(
        "extract",
        "--out under /proc",
        extract(&encoder, &data, Path::new(&proc_out), &[]),
        proc_out.clone(),
    );
    for (what, extra, names) in [
        ("--frameskip 0", vec!["--frameskip", "0"], "--frameskip"),
        (
            "--frameskip 1000",
            vec!["--frameskip", "1000"],
            "frameskip 1000",
        ),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        ("--shard 3/2", vec!["--shard", "3/2"], "--shard"),
        ("--shard x", vec!["--shard", "x"], "--shard"),
        ("--shard 0/0", vec!["--shard", "0/0"], "--shard"),
        (
            "--action-offset 2",
            vec!["--action-offset", "2"],
            "--action-offset",
        ),
        ("--flip bogus", vec!["--flip", "bogus"], "--flip"),
    ] {
        add(
            "extract",
            what,
            extract(&encoder, &data, &o("x"), &extra),
            names.into(),
        );
    }

    // ---- predict
    let predict = |p: &Path, input: &Path, out: &Path| -> Vec<String> {
        vec![
            "predict".into(),
            "--predictor".into(),
            s(p),
            "--input".into(),
            s(input),
            "--out".into(),
            s(out),
        ]
    };
    for (what, f) in &bad {
        add(
            "predict",
            &format!("predictor {what}"),
            predict(f, &good_input, &o("p.safetensors")),
            s(f),
        );
        add(
            "predict",
            &format!("input {what}"),
            predict(&predictor, f, &o("p.safetensors")),
            s(f),
        );
    }
    add(
        "predict",
        "an encoder as predictor",
        predict(&encoder, &good_input, &o("p.safetensors")),
        s(&encoder),
    );
    add(
        "predict",
        "NaN slots",
        predict(&predictor, &nan_input, &o("p.safetensors")),
        s(&nan_input),
    );
    add(
        "predict",
        "slots of another width",
        predict(&predictor, &wrong_d_input, &o("p.safetensors")),
        s(&wrong_d_input),
    );
    add(
        "predict",
        "no slots tensor",
        predict(&predictor, &no_slots_input, &o("p.safetensors")),
        s(&no_slots_input),
    );
    add(
        "predict",
        "no actions tensor",
        predict(&predictor, &no_actions_input, &o("p.safetensors")),
        s(&no_actions_input),
    );
    add(
        "predict",
        "a batch of 0",
        predict(&predictor, &empty_batch_input, &o("p.safetensors")),
        s(&empty_batch_input),
    );
    add(
        "predict",
        "a history too long",
        predict(&predictor, &long_input, &o("p.safetensors")),
        s(&long_input),
    );
    add(
        "predict",
        "--out under /proc",
        predict(&predictor, &good_input, Path::new(&proc_out)),
        proc_out.clone(),
    );

    // ---- report and rollout: the same bad slot folders and predictors
    let report = |sl: &Path, p: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "report".into(),
            "--slots".into(),
            s(sl),
            "--predictor".into(),
            s(p),
            "--out".into(),
            s(o("r")),
            "--no-progress".into(),
            "--horizons".into(),
            "1,3".into(),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let rollout = |sl: &Path, p: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "rollout".into(),
            "--slots".into(),
            s(sl),
            "--predictor".into(),
            s(p),
            "--out".into(),
            s(o("ro.safetensors")),
        ];
        if !extra.contains(&"--steps") {
            v.extend(["--steps".to_string(), "3".to_string()]);
        }
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let bad_slots: Vec<(&str, PathBuf)> = vec![
        ("no manifest", no_manifest.clone()),
        ("manifest not JSON", broken_json.clone()),
        ("negative std", neg_std.clone()),
        ("train/test overlap", overlap.clone()),
        ("no statistics", no_stats.clone()),
        ("output_file outside the folder", escape.clone()),
        ("statistics of the wrong width", short_stats.clone()),
        ("slots folder missing", base.join("nope")),
    ];
    for (what, sl) in &bad_slots {
        add("report", what, report(sl, &predictor, &[]), s(sl));
        add("rollout", what, rollout(sl, &predictor, &[]), s(sl));
    }
    for (what, f) in &bad {
        add(
            "report",
            &format!("predictor {what}"),
            report(&slots, f, &[]),
            s(f),
        );
        add(
            "rollout",
            &format!("predictor {what}"),
            rollout(&slots, f, &[]),
            s(f),
        );
    }
    add(
        "report",
        "a predictor of another layout",
        report(&slots, &other_layout, &[]),
        s(&other_layout),
    );
    add(
        "rollout",
        "a predictor of another layout",
        rollout(&slots, &other_layout, &[]),
        s(&other_layout),
    );
    for (what, extra, names) in [
        ("--bootstrap 0", vec!["--bootstrap", "0"], "--bootstrap"),
        (
            "--trajectories 0",
            vec!["--trajectories", "0"],
            "--trajectories",
        ),
        (
            "--trajectories 1",
            vec!["--trajectories", "1"],
            "--trajectories",
        ),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        ("--stride 0", vec!["--stride", "0"], "--stride"),
        ("--stride 99", vec!["--stride", "99"], "--stride"),
        ("--horizons 0", vec!["--horizons", "0"], "horizons"),
        ("--horizons 100000", vec!["--horizons", "100000"], "frames"),
        ("--horizons x", vec!["--horizons", "x"], "--horizons"),
        ("--seed -1", vec!["--seed", "-1"], "--seed"),
        ("--device bogus", vec!["--device", "tpu"], "tpu"),
    ] {
        add(
            "report",
            what,
            report(&slots, &predictor, &extra),
            names.into(),
        );
    }
    add(
        "report",
        "--out under /proc",
        {
            let mut v = report(&slots, &predictor, &[]);
            let i = v.iter().position(|x| x == "--out").unwrap();
            v[i + 1] = proc_out.clone();
            v
        },
        proc_out.clone(),
    );
    for (what, extra, names) in [
        ("--steps 0", vec!["--steps", "0"], "--steps"),
        (
            "--trajectories 0",
            vec!["--trajectories", "0"],
            "--trajectories",
        ),
        (
            "--condition shuffled --trajectories 1",
            vec!["--condition", "shuffled", "--trajectories", "1"],
            "--trajectories",
        ),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        ("--stride 0", vec!["--stride", "0"], "--stride"),
        ("--stride 99", vec!["--stride", "99"], "--stride"),
        ("--steps 100000", vec!["--steps", "100000"], "frames"),
        ("--split bogus", vec!["--split", "bogus"], "--split"),
        (
            "--condition bogus",
            vec!["--condition", "bogus"],
            "--condition",
        ),
    ] {
        add(
            "rollout",
            what,
            rollout(&slots, &predictor, &extra),
            names.into(),
        );
    }
    add(
        "rollout",
        "--out under /proc",
        {
            let mut v = rollout(&slots, &predictor, &[]);
            let i = v.iter().position(|x| x == "--out").unwrap();
            v[i + 1] = proc_out.clone();
            v
        },
        proc_out.clone(),
    );

    // ---- finetune
    let ft_init = root().join("fixtures/finetune/tiny/predictor.safetensors");
    let finetune = |init: &Path, sl: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "finetune".into(),
            "--init".into(),
            s(init),
            "--slots".into(),
            s(sl),
            "--out".into(),
            s(o("ft")),
            "--preset".into(),
            "v6e".into(),
            "--mask".into(),
            "1".into(),
            "--steps".into(),
            "4".into(),
            "--batch".into(),
            "4".into(),
            "--eval-every".into(),
            "2".into(),
            "--eval-horizon".into(),
            "3".into(),
            "--eval-trajectories".into(),
            "2".into(),
            "--no-progress".into(),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, f) in &bad {
        add(
            "finetune",
            &format!("init {what}"),
            finetune(f, &slots, &[]),
            s(f),
        );
    }
    add(
        "finetune",
        "an encoder as init",
        finetune(&encoder, &slots, &[]),
        s(&encoder),
    );
    add(
        "finetune",
        "a predictor of another layout",
        finetune(&other_layout, &slots, &[]),
        s(&other_layout),
    );
    for (what, sl) in &bad_slots {
        add("finetune", what, finetune(&ft_init, sl, &[]), s(sl));
    }
    for (what, extra, names) in [
        (
            "--inv-hidden 0",
            vec!["--inverse-dynamics", "0.05", "--inv-hidden", "0"],
            "--inv-hidden",
        ),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        (
            "--batch 1 with the contrastive loss",
            vec!["--batch", "1"],
            "--batch",
        ),
        ("--batch 100000", vec!["--batch", "100000"], "--batch"),
        ("--steps 0", vec!["--steps", "0"], "--steps"),
        ("--lr 0", vec!["--lr", "0"], "learning rates"),
        ("--lr NaN", vec!["--lr", "NaN"], "--lr"),
        ("--lr inf", vec!["--lr", "inf"], "--lr"),
        (
            "--action-lr -1",
            vec!["--action-lr", "-1"],
            "learning rates",
        ),
        (
            "--weight-decay NaN",
            vec!["--weight-decay", "NaN"],
            "--weight-decay",
        ),
        (
            "--weight-decay -1",
            vec!["--weight-decay", "-1"],
            "--weight-decay",
        ),
        ("--margin 0", vec!["--margin", "0"], "--margin"),
        (
            "--contrastive -1",
            vec!["--contrastive", "-1"],
            "loss weights",
        ),
        ("--ema 1", vec!["--ema", "1"], "--ema"),
        ("--ema NaN", vec!["--ema", "NaN"], "--ema"),
        ("--eval-every 0", vec!["--eval-every", "0"], "--eval-every"),
        (
            "--eval-horizon 0",
            vec!["--eval-horizon", "0"],
            "--eval-horizon",
        ),
        (
            "--eval-horizon 100000",
            vec!["--eval-horizon", "100000"],
            "--eval-horizon",
        ),
        (
            "--eval-trajectories 1",
            vec!["--eval-trajectories", "1"],
            "--eval-trajectories",
        ),
        ("--clip 0", vec!["--clip", "0"], "--clip"),
        ("--clip NaN", vec!["--clip", "NaN"], "--clip"),
        ("--warmup past --steps", vec!["--warmup", "10"], "--warmup"),
        ("--mask 99", vec!["--mask", "99"], "--mask"),
        ("--preset bogus", vec!["--preset", "bogus"], "--preset"),
        (
            "--schedule bogus",
            vec!["--schedule", "bogus"],
            "--schedule",
        ),
        (
            "--eval-ema without an EMA",
            vec!["--eval-ema", "--ema", "0"],
            "--eval-ema",
        ),
        ("--device bogus", vec!["--device", "tpu"], "tpu"),
    ] {
        add(
            "finetune",
            what,
            finetune(&ft_init, &slots, &extra),
            names.into(),
        );
    }
    add(
        "finetune",
        "--out under /proc",
        {
            let mut v = finetune(&ft_init, &slots, &[]);
            let i = v.iter().position(|x| x == "--out").unwrap();
            v[i + 1] = proc_out.clone();
            v
        },
        proc_out.clone(),
    );
    // ---- aloe train and sweep: heads made here through the library (a fresh head over the
    // tiny slots' 3 × 16, and one over 5 × 8 slots that do not fit them)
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
    let aloe_train = |sl: &Path, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["aloe", "train", "--slots"]
            .iter()
            .map(|x| x.to_string())
            .collect();
        v.extend([
            s(sl),
            "--out".into(),
            s(o("aloe")),
            "--no-progress".into(),
            "--steps".into(),
            "2".into(),
        ]);
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let sweep = |sl: &Path, h: &Path, p: &Path, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = vec![
            "sweep".into(),
            "--slots".into(),
            s(sl),
            "--aloe".into(),
            s(h),
        ];
        v.extend([
            "--predictor".into(),
            s(p),
            "--out".into(),
            s(o("sw")),
            "--no-progress".into(),
        ]);
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, sl) in &bad_slots {
        add("aloe train", what, aloe_train(sl, &[]), s(sl));
        add("sweep", what, sweep(sl, &head, &predictor, &[]), s(sl));
    }
    for (what, f) in &bad {
        add(
            "aloe train",
            &format!("--init {what}"),
            aloe_train(&slots, &["--init", &s(f)]),
            s(f),
        );
        add(
            "sweep",
            &format!("head {what}"),
            sweep(&slots, f, &predictor, &[]),
            s(f),
        );
        add(
            "sweep",
            &format!("predictor {what}"),
            sweep(&slots, &head, f, &[]),
            s(f),
        );
    }
    add(
        "aloe train",
        "--init of another kind",
        aloe_train(&slots, &["--init", &s(&predictor)]),
        "aloe_head".into(),
    );
    add(
        "aloe train",
        "--init with a shape option",
        aloe_train(&slots, &["--init", &s(&head), "--layers", "2"]),
        "--init".into(),
    );
    add(
        "aloe train",
        "--init over other slots",
        aloe_train(&slots, &["--init", &s(&other_head)]),
        s(&other_head),
    );
    add(
        "aloe train",
        "two tasks (fewer than four instructions)",
        aloe_train(&slots, &[]),
        "distinct instructions".into(),
    );
    for (what, extra, names) in [
        ("--steps 0", vec!["--steps", "0"], "--steps"),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        ("--lr 0", vec!["--lr", "0"], "--lr"),
        ("--lr NaN", vec!["--lr", "NaN"], "--lr"),
        (
            "--weight-decay -1",
            vec!["--weight-decay", "-1"],
            "--weight-decay",
        ),
        ("--clip 0", vec!["--clip", "0"], "--clip"),
        ("--ema 1", vec!["--ema", "1"], "--ema"),
        ("--warmup past the run", vec!["--warmup", "5"], "--warmup"),
        ("--eval-every 0", vec!["--eval-every", "0"], "--eval-every"),
        ("--eval-batch 0", vec!["--eval-batch", "0"], "--eval-batch"),
        (
            "--question without words",
            vec!["--question", " ? "],
            "--question",
        ),
        ("--frames 0", vec!["--frames", "0"], "--frames"),
        ("--layers 0", vec!["--layers", "0"], "--layers"),
        ("--dropout 1", vec!["--dropout", "1"], "--dropout"),
        (
            "--schedule bogus",
            vec!["--schedule", "bogus"],
            "--schedule",
        ),
        ("--seed -1", vec!["--seed", "-1"], "--seed"),
        ("--device bogus", vec!["--device", "tpu"], "tpu"),
    ] {
        add("aloe train", what, aloe_train(&slots, &extra), names.into());
    }
    add(
        "sweep",
        "a head of another kind",
        sweep(&slots, &predictor, &predictor, &[]),
        "aloe_head".into(),
    );
    add(
        "sweep",
        "a head over other slots",
        sweep(&slots, &other_head, &predictor, &[]),
        s(&other_head),
    );
    add(
        "sweep",
        "a predictor of another layout",
        sweep(&slots, &head, &other_layout, &[]),
        s(&other_layout),
    );
    add(
        "sweep",
        "two tasks (fewer than four instructions)",
        sweep(&slots, &head, &predictor, &[]),
        "distinct instructions".into(),
    );
    for (what, extra, names) in [
        ("--fractions 1", vec!["--fractions", "1"], "--fractions"),
        ("--fractions 0", vec!["--fractions", "0"], "--fractions"),
        (
            "--fractions -0.5",
            vec!["--fractions", "-0.5"],
            "--fractions",
        ),
        ("--fractions NaN", vec!["--fractions", "NaN"], "--fractions"),
        (
            "--fractions twice",
            vec!["--fractions", "0.5,0.5"],
            "--fractions",
        ),
        ("--fractions x", vec!["--fractions", "x"], "--fractions"),
        (
            "--trajectories 0",
            vec!["--trajectories", "0"],
            "--trajectories",
        ),
        ("--bootstrap 0", vec!["--bootstrap", "0"], "--bootstrap"),
        ("--batch 0", vec!["--batch", "0"], "--batch"),
        ("--stride 0", vec!["--stride", "0"], "--stride"),
        ("--stride 99", vec!["--stride", "99"], "--stride"),
        ("--device bogus", vec!["--device", "tpu"], "tpu"),
    ] {
        add(
            "sweep",
            what,
            sweep(&slots, &head, &predictor, &extra),
            names.into(),
        );
    }

    // ---- plan, plan score, plan eval, plan closed-loop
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
    let score = |h: &Path, g: &Path, c: &Path, extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "plan".into(),
            "score".into(),
            "--predictor".into(),
            s(&predictor),
            "--history".into(),
            s(h),
            "--goal".into(),
            s(g),
            "--candidates".into(),
            s(c),
            "--out".into(),
            s(outs.join("score.safetensors")),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    add(
        "plan score",
        "a goal with another slot count",
        score(&p_hist, &goal_other_n, &p_cands, &[]),
        s(&goal_other_n),
    );
    add(
        "plan score",
        "a goal without proprio",
        score(&p_hist, &goal_no_proprio, &p_cands, &[]),
        s(&goal_no_proprio),
    );
    add(
        "plan score",
        "candidates of the wrong action width",
        score(&p_hist, &p_goal, &cands_wide, &[]),
        s(&cands_wide),
    );
    add(
        "plan score",
        "candidates without a horizon axis",
        score(&p_hist, &p_goal, &cands_rank2, &[]),
        s(&cands_rank2),
    );
    add(
        "plan score",
        "zero candidates",
        score(&p_hist, &p_goal, &cands_empty, &[]),
        s(&cands_empty),
    );
    add(
        "plan score",
        "a history longer than the window",
        score(&hist_long, &p_goal, &p_cands, &[]),
        s(&hist_long),
    );
    add(
        "plan score",
        "a NaN history",
        score(&hist_nan, &p_goal, &p_cands, &[]),
        s(&hist_nan),
    );
    add(
        "plan score",
        "a negative proprio weight",
        score(&p_hist, &p_goal, &p_cands, &["--proprio-weight", "-1"]),
        "proprio weight".into(),
    );
    add(
        "plan score",
        "an unknown distance",
        score(&p_hist, &p_goal, &p_cands, &["--distance", "l2"]),
        "--distance".into(),
    );
    add(
        "plan score",
        "--batch 0",
        score(&p_hist, &p_goal, &p_cands, &["--batch", "0"]),
        "--batch".into(),
    );
    add(
        "plan score",
        "a video-only predictor",
        {
            let mut v = score(&p_hist, &p_goal, &p_cands, &[]);
            v[3] = s(fixture_dir("tiny", "predictor").join("clevrer/predictor.safetensors"));
            v
        },
        "action token".into(),
    );
    for (what, f) in &bad {
        add(
            "plan score",
            &format!("candidates: {what}"),
            score(&p_hist, &p_goal, f, &[]),
            s(f),
        );
        add(
            "plan score",
            &format!("goal: {what}"),
            score(&p_hist, f, &p_cands, &[]),
            s(f),
        );
    }
    let cem = |extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "plan".into(),
            "--predictor".into(),
            s(&predictor),
            "--history".into(),
            s(&p_hist),
            "--goal".into(),
            s(&p_goal),
            "--samples".into(),
            "8".into(),
            "--elites".into(),
            "4".into(),
            "--iterations".into(),
            "1".into(),
            "--no-progress".into(),
            "--out".into(),
            s(outs.join("plan.safetensors")),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, extra, names) in [
        ("--samples 1", vec!["--samples", "1"], "--samples"),
        ("--elites 1", vec!["--elites", "1"], "--elites"),
        (
            "--elites above --samples",
            vec!["--elites", "9"],
            "--elites",
        ),
        ("--iterations 0", vec!["--iterations", "0"], "--iterations"),
        ("--horizon 0", vec!["--horizon", "0"], "--horizon"),
        ("--init-std 0", vec!["--init-std", "0"], "--init-std"),
        ("--init-std NaN", vec!["--init-std", "NaN"], "--init-std"),
        ("--seed -1", vec!["--seed", "-1"], "--seed"),
        (
            "--slots missing",
            vec!["--slots", "/nonexistent/slots"],
            "/nonexistent/slots",
        ),
    ] {
        add("plan", what, cem(&extra), names.into());
    }
    add(
        "plan",
        "no --goal",
        {
            let mut v = cem(&[]);
            let i = v.iter().position(|x| x == "--goal").unwrap();
            v.drain(i..i + 2);
            v
        },
        "--goal".into(),
    );
    add(
        "plan",
        "a goal with another slot count",
        {
            let mut v = cem(&[]);
            let i = v.iter().position(|x| x == "--goal").unwrap();
            v[i + 1] = s(&goal_other_n);
            v
        },
        s(&goal_other_n),
    );
    add(
        "plan",
        "an output in a missing folder's file",
        {
            let mut v = cem(&[]);
            let l = v.len();
            v[l - 1] = s(p_cands.join("plan.safetensors"));
            v
        },
        s(p_cands.join("plan.safetensors")),
    );
    let peval = |extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "plan".into(),
            "eval".into(),
            "--slots".into(),
            s(&slots),
            "--predictor".into(),
            s(&predictor),
            "--samples".into(),
            "8".into(),
            "--elites".into(),
            "4".into(),
            "--iterations".into(),
            "1".into(),
            "--no-progress".into(),
            "--out".into(),
            s(outs.join("plan_eval")),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, extra, names) in [
        (
            "a horizon beyond the demo",
            vec!["--horizon", "999"],
            s(slots.join("manifest.json")),
        ),
        (
            "--windows 0",
            vec!["--windows", "0"],
            "--windows".to_string(),
        ),
        (
            "--history-frames 0",
            vec!["--history-frames", "0"],
            "--history-frames".to_string(),
        ),
        (
            "--history-frames beyond the window",
            vec!["--history-frames", "99", "--horizon", "99"],
            s(&predictor),
        ),
        (
            "--bootstrap 0",
            vec!["--bootstrap", "0"],
            "--bootstrap".to_string(),
        ),
        ("--elites 1", vec!["--elites", "1"], "--elites".to_string()),
    ] {
        add("plan eval", what, peval(&extra), names);
    }
    add(
        "plan eval",
        "a predictor of another layout",
        {
            let mut v = peval(&[]);
            v[5] = s(&other_layout);
            v
        },
        s(&other_layout),
    );
    let closed = |extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            "plan".into(),
            "closed-loop".into(),
            "--encoder".into(),
            s(&encoder),
            "--slots".into(),
            s(&slots),
            "--predictor".into(),
            s(&predictor),
            "--episodes".into(),
            "2".into(),
            "--samples".into(),
            "8".into(),
            "--elites".into(),
            "4".into(),
            "--iterations".into(),
            "1".into(),
            "--no-progress".into(),
            "--out".into(),
            s(outs.join("closed")),
        ];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (what, extra, names) in [
        (
            "--episodes 0",
            vec!["--episodes", "0"],
            "--episodes".to_string(),
        ),
        (
            "--tolerance 0",
            vec!["--tolerance", "0"],
            "--tolerance".to_string(),
        ),
        (
            "--receding above the horizon",
            vec!["--receding", "9"],
            "--receding".to_string(),
        ),
        (
            "--strip-episode out of range",
            vec!["--strip-episode", "5"],
            "--strip-episode".to_string(),
        ),
        (
            "--image-size 4",
            vec!["--image-size", "4"],
            "--image-size".to_string(),
        ),
        ("--budget 0", vec!["--budget", "0"], "--budget".to_string()),
    ] {
        add("plan closed-loop", what, closed(&extra), names);
    }
    for (what, f) in &bad {
        add(
            "plan closed-loop",
            &format!("encoder: {what}"),
            {
                let mut v = closed(&[]);
                v[3] = s(f);
                v
            },
            s(f),
        );
    }

    add("(none)", "no subcommand", vec![], "Usage".into());
    add(
        "(none)",
        "an unknown subcommand",
        vec!["train".into()],
        "train".into(),
    );

    // ---- run the table
    let before = listing(base);
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    let mut failures = vec![];
    for c in &cases {
        *counts.entry(c.command).or_default() += 1;
        let out = Command::new(ljepa_bin())
            .args(&c.args)
            .env("RUST_BACKTRACE", "0")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let code = out.status.code();
        let error_lines = err.lines().filter(|l| l.starts_with("error:")).count();
        let mut problems = vec![];
        if !matches!(code, Some(1) | Some(2)) {
            problems.push(format!("exit {code:?}"));
        }
        if err.contains("panicked") {
            problems.push("a panic".into());
        }
        if error_lines != 1 && !(c.args.is_empty() && code == Some(2)) {
            problems.push(format!("{error_lines} `error:` lines"));
        }
        if !err.contains(&c.names) {
            problems.push(format!("the message does not name `{}`", c.names));
        }
        let after = listing(base);
        let new: Vec<_> = after.difference(&before).collect();
        if !new.is_empty() {
            problems.push(format!("left behind {new:?}"));
            for p in new.iter().rev() {
                let _ = std::fs::remove_file(p).or_else(|_| std::fs::remove_dir_all(p));
            }
        }
        if !problems.is_empty() {
            failures.push(format!(
                "{} / {}: {}\n    stderr: {}",
                c.command,
                c.what,
                problems.join("; "),
                err.trim_end().replace('\n', "\n            ")
            ));
        }
    }
    eprintln!("cases per command: {counts:?} ({} in all)", cases.len());
    assert!(
        failures.is_empty(),
        "{} of {} cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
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
