//! `ljepa encode` / `ljepa inspect` end to end, and every bad input rejected with a message that
//! names the file and the problem.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::io::read_header;
use libero_jepa::io::save_safetensors;

fn tiny() -> PathBuf {
    fixture_dir("tiny", "encoder")
}

/// All tensors (any dtype) and the metadata of a safetensors file.
fn read_all(path: &Path) -> (Vec<(String, Tensor)>, HashMap<String, String>) {
    let (meta, _) = read_header(path).unwrap();
    let mut t: Vec<_> = candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap()
        .into_iter()
        .collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    (t, meta)
}

fn encoder_variant(
    dir: &Path,
    name: &str,
    edit: impl FnOnce(&mut Vec<(String, Tensor)>, &mut HashMap<String, String>),
) -> PathBuf {
    let (mut t, mut m) = read_all(&tiny().join("encoder_hf.safetensors"));
    edit(&mut t, &mut m);
    let p = dir.join(name);
    save_safetensors(&p, &t, Some(m)).unwrap();
    p
}

fn encode(encoder: &Path, clip: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let mut args = vec![
        "encode",
        "--encoder",
        encoder.to_str().unwrap(),
        "--input",
        clip.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, _, err) = run_ljepa(&args);
    (ok, err)
}

fn assert_rejected(encoder: &Path, clip: &Path, needles: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let (ok, err) = encode(encoder, clip, &out, &[]);
    assert!(!ok, "encode should fail; stderr: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr should mention {n:?}; got: {err}");
    }
    assert!(
        !out.exists(),
        "a failed encode must not leave an output behind"
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert!(
        leftovers.is_empty(),
        "a failed encode left files: {leftovers:?}"
    );
}

#[test]
fn encode_cli_writes_the_reference_slots() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("slots.safetensors");
    let (ok, err) = encode(
        &tiny().join("encoder_hf.safetensors"),
        &tiny().join("clip.safetensors"),
        &out,
        &["--decoder"],
    );
    assert!(ok, "{err}");
    let got = load(&out);
    let expected = load(&tiny().join("expected_hf.safetensors"));
    for k in ["slots", "predicted_slots", "masks", "decoder_masks"] {
        let e = max_abs_diff(&got[k], &expected[k]);
        assert!(e < 1e-4, "{k}: {e}");
    }
    let (meta, _) = read_header(&out).unwrap();
    assert_eq!(meta["ljepa.kind"], "encoded_clip");
    let cfg: serde_json::Value = serde_json::from_str(&meta["ljepa.config"]).unwrap();
    assert_eq!(cfg["noise"], "clip");
    assert_eq!(cfg["encoder_sha256"].as_str().unwrap().len(), 64);
}

#[test]
fn single_clip_without_batch_axis_and_seeded_noise() {
    let dir = tempfile::tempdir().unwrap();
    let clip = load(&tiny().join("clip.safetensors"));
    let single = dir.path().join("single.safetensors");
    save_safetensors(
        &single,
        &[("frames".into(), clip["frames"].get(0).unwrap())],
        None,
    )
    .unwrap();
    let enc = tiny().join("encoder_hf.safetensors");
    let outs: Vec<_> = [("a", "7"), ("b", "7"), ("c", "8")]
        .iter()
        .map(|(n, seed)| {
            let out = dir.path().join(format!("{n}.safetensors"));
            let (ok, err) = encode(&enc, &single, &out, &["--seed", seed]);
            assert!(ok, "{err}");
            load(&out)["slots"].clone()
        })
        .collect();
    assert_eq!(
        outs[0].dims(),
        &[4, 3, 16],
        "a clip without batch axis gives slots [T,N,D]"
    );
    assert_eq!(
        max_abs_diff(&outs[0], &outs[1]),
        0.0,
        "same seed, same slots"
    );
    assert!(
        max_abs_diff(&outs[0], &outs[2]) > 1e-3,
        "another seed, other slots"
    );
}

#[test]
fn rgb_clip_is_preprocessed() {
    let dir = tempfile::tempdir().unwrap();
    let rgb = load(&tiny().join("rgb.safetensors"));
    let clip = load(&tiny().join("clip.safetensors"));
    let noise = clip["noise"].get(0).unwrap();
    let (a, b) = (
        dir.path().join("rgb.safetensors"),
        dir.path().join("frames.safetensors"),
    );
    save_safetensors(
        &a,
        &[
            ("rgb".into(), rgb["rgb"].clone()),
            ("noise".into(), noise.clone()),
        ],
        None,
    )
    .unwrap();
    save_safetensors(
        &b,
        &[
            ("frames".into(), rgb["frames"].clone()),
            ("noise".into(), noise),
        ],
        None,
    )
    .unwrap();
    let enc = tiny().join("encoder_hf.safetensors");
    let (oa, ob) = (
        dir.path().join("oa.safetensors"),
        dir.path().join("ob.safetensors"),
    );
    assert!(encode(&enc, &a, &oa, &[]).0);
    assert!(encode(&enc, &b, &ob, &[]).0);
    let e = max_abs_diff(&load(&oa)["slots"], &load(&ob)["slots"]);
    assert!(e < 1e-4, "rgb path vs torchvision-preprocessed frames: {e}");
}

#[test]
fn inspect_shows_kind_config_and_tensors() {
    let (ok, out, err) = run_ljepa(&[
        "inspect",
        tiny().join("encoder_timm.safetensors").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("kind: videosaur_encoder"), "{out}");
    assert!(out.contains("\"naming\": \"timm\""), "{out}");
    assert!(out.contains("\"final_layernorm\": false"), "{out}");
    assert!(
        out.contains("encoder.module.backbone.embeddings.position_embeddings_resampled"),
        "{out}"
    );
    assert!(out.contains("videosaur_timm.pt"), "source recorded: {out}");
}

#[test]
fn inspect_refuses_foreign_files() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.safetensors");
    save_safetensors(
        &plain,
        &[(
            "x".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        )],
        None,
    )
    .unwrap();
    let (ok, _, err) = run_ljepa(&["inspect", plain.to_str().unwrap()]);
    assert!(
        !ok && err.contains("plain.safetensors") && err.contains("not a libero-jepa file"),
        "{err}"
    );
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "hello").unwrap();
    let (ok, _, err) = run_ljepa(&["inspect", text.to_str().unwrap()]);
    assert!(
        !ok && err.contains("notes.txt") && err.contains("not a valid safetensors"),
        "{err}"
    );
}

#[test]
fn truncated_encoder_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(tiny().join("encoder_hf.safetensors")).unwrap();
    let p = dir.path().join("trunc.safetensors");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["trunc.safetensors", "truncated"],
    );
}

#[test]
fn missing_encoder_file_is_rejected() {
    assert_rejected(
        Path::new("/nonexistent/enc.safetensors"),
        &tiny().join("clip.safetensors"),
        &["/nonexistent/enc.safetensors", "cannot read"],
    );
}

#[test]
fn missing_tensor_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let name = "processor.module.corrector.gru.weight_ih";
    let p = encoder_variant(dir.path(), "missing.safetensors", |t, _| {
        t.retain(|(k, _)| k != name)
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["missing.safetensors", name, "missing"],
    );
}

#[test]
fn wrong_shape_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let name = "processor.module.corrector.to_q.weight";
    let p = encoder_variant(dir.path(), "shape.safetensors", |t, _| {
        for (k, v) in t.iter_mut() {
            if k == name {
                *v = Tensor::zeros((16, 8), DType::F32, &Device::Cpu).unwrap();
            }
        }
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["shape.safetensors", name, "[16, 8]", "expected [16, 16]"],
    );
}

#[test]
fn wrong_dtype_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = encoder_variant(dir.path(), "dtype.safetensors", |t, _| {
        for (k, v) in t.iter_mut() {
            if k == "initializer.mean" {
                *v = v.to_dtype(DType::F64).unwrap();
            }
        }
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &[
            "dtype.safetensors",
            "initializer.mean",
            "F64",
            "expected F32",
        ],
    );
}

#[test]
fn nan_weights_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = encoder_variant(dir.path(), "nan.safetensors", |t, _| {
        for (k, v) in t.iter_mut() {
            if k == "initializer.log_std" {
                *v = (v.clone() * f64::NAN).unwrap();
            }
        }
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["nan.safetensors", "initializer.log_std", "non-finite"],
    );
}

#[test]
fn predictor_file_passed_as_encoder_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = encoder_variant(dir.path(), "pred.safetensors", |_, m| {
        m.insert("ljepa.kind".into(), "cjepa_predictor".into());
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["pred.safetensors", "cjepa_predictor", "videosaur_encoder"],
    );
}

#[test]
fn wrong_config_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = encoder_variant(dir.path(), "cfg.safetensors", |_, m| {
        let mut c: serde_json::Value = serde_json::from_str(&m["ljepa.config"]).unwrap();
        c.as_object_mut().unwrap().remove("slot_dim");
        m.insert("ljepa.config".into(), c.to_string());
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["cfg.safetensors", "slot_dim"],
    );
    let p = encoder_variant(dir.path(), "heads.safetensors", |_, m| {
        let mut c: serde_json::Value = serde_json::from_str(&m["ljepa.config"]).unwrap();
        c["predictor_heads"] = 5.into();
        m.insert("ljepa.config".into(), c.to_string());
    });
    assert_rejected(
        &p,
        &tiny().join("clip.safetensors"),
        &["heads.safetensors", "5 predictor heads"],
    );
}

#[test]
fn bad_clips_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let enc = tiny().join("encoder_hf.safetensors");
    let clip = load(&tiny().join("clip.safetensors"));
    // (file name, its tensors, what the error must say)
    type BadClip<'a> = (&'a str, Vec<(String, Tensor)>, Vec<&'a str>);
    let cases: Vec<BadClip> = vec![
        (
            "size.safetensors",
            vec![(
                "frames".into(),
                Tensor::zeros((2, 3, 40, 40), DType::F32, &Device::Cpu).unwrap(),
            )],
            vec!["`frames`", "[2, 3, 40, 40]", "[T,3,32,32]"],
        ),
        (
            "none.safetensors",
            vec![("images".into(), clip["frames"].clone())],
            vec!["`frames`", "is missing"],
        ),
        (
            "noise.safetensors",
            vec![
                ("frames".into(), clip["frames"].clone()),
                (
                    "noise".into(),
                    Tensor::zeros((2, 3, 7), DType::F32, &Device::Cpu).unwrap(),
                ),
            ],
            vec!["`noise`", "[2, 3, 7]"],
        ),
        (
            "rgbf.safetensors",
            vec![(
                "rgb".into(),
                Tensor::zeros((2, 8, 8, 3), DType::F32, &Device::Cpu).unwrap(),
            )],
            vec!["`rgb`", "expected U8"],
        ),
        (
            "nan.safetensors",
            vec![(
                "frames".into(),
                (clip["frames"].clone() * f64::NAN).unwrap(),
            )],
            vec!["`frames`", "non-finite"],
        ),
    ];
    for (name, tensors, needles) in cases {
        let p = dir.path().join(name);
        save_safetensors(&p, &tensors, None).unwrap();
        let mut n = vec![name];
        n.extend(needles);
        assert_rejected(&enc, &p, &n);
    }
}
