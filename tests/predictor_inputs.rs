//! `ljepa predict` end to end, bad inputs and files refused with clear messages, the exporter's
//! refusals, and the training-path properties fine-tuning relies on (gradients reach every
//! parameter; masking and dropout randomness is seeded).

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use common::*;
use libero_jepa::io::LjepaFile;
use libero_jepa::models::cjepa::{
    fixed_mask_indices, sample_mask, Cjepa, CjepaConfig, DropoutSource, MaskingMode, SeededDropout,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tiny(name: &str) -> std::path::PathBuf {
    fixture_dir("tiny", "predictor").join(name)
}

fn write(path: &Path, tensors: &[(&str, Tensor)]) {
    let v: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| (k.to_string(), t.clone()))
        .collect();
    libero_jepa::io::save_safetensors(path, &v, None).unwrap();
}

fn predict_err(name: &str, tensors: &[(&str, Tensor)]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in.safetensors");
    write(&input, tensors);
    let pred = tiny(name).join("predictor.safetensors");
    let (ok, _, err) = run_ljepa(&[
        "predict",
        "--predictor",
        pred.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        tmp.path().join("out.safetensors").to_str().unwrap(),
    ]);
    assert!(!ok, "predict accepted a bad input ({name}); stderr: {err}");
    assert!(
        !tmp.path().join("out.safetensors").exists(),
        "an output was written after an error"
    );
    err
}

/// The CLI writes the same prediction as PyTorch's inference on the full history.
#[test]
fn predict_cli_matches_pytorch() {
    for name in ["pusht", "clevrer", "libero", "libero_fac"] {
        let dir = tiny(name);
        let model = Cjepa::load(&dir.join("predictor.safetensors"), &Device::Cpu).unwrap();
        let (th, tp) = (model.cfg.history, model.cfg.num_preds);
        let inp = load(&dir.join("inputs.safetensors"));
        let exp = load(&dir.join("expected.safetensors"));
        let mut tensors = vec![("slots", inp["slots"].narrow(1, 0, th).unwrap())];
        if let Some(a) = inp.get("actions") {
            tensors.push((
                "actions",
                a.narrow(1, 0, if model.cfg.fac { th + tp } else { th })
                    .unwrap(),
            ));
        }
        if let Some(p) = inp.get("proprio") {
            tensors.push(("proprio", p.narrow(1, 0, th).unwrap()));
        }
        let tmp = tempfile::tempdir().unwrap();
        let (input, out) = (
            tmp.path().join("in.safetensors"),
            tmp.path().join("out.safetensors"),
        );
        write(&input, &tensors);
        let (ok, _, err) = run_ljepa(&[
            "predict",
            "--predictor",
            dir.join("predictor.safetensors").to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{name}: ljepa predict failed: {err}");
        let got = load(&out);
        let want = exp[&format!("infer_h{th}")].to_dtype(DType::F32).unwrap();
        assert_eq!(
            got["pred"].dims(),
            &[2, tp, model.cfg.tokens_per_frame, model.cfg.slot_dim]
        );
        let e = max_abs_diff(&got["pred"], &want);
        assert!(
            e <= 1e-5,
            "{name}: ljepa predict differs from PyTorch by {e}"
        );
        let (meta, _) = libero_jepa::io::read_header(&out).unwrap();
        assert_eq!(meta["ljepa.kind"], "prediction");
        assert!(meta["ljepa.config"].contains("predictor_sha256"));
    }
}

#[test]
fn predict_rejects_bad_inputs() {
    let dev = Device::Cpu;
    let z = |s: &[usize]| Tensor::zeros(s, DType::F32, &dev).unwrap();
    // libero tiny: N=4, D=16, T_h=4, A=28, P=8
    let ok_slots = z(&[2, 4, 4, 16]);
    let (a, p) = (z(&[2, 4, 28]), z(&[2, 4, 8]));
    let e = predict_err(
        "libero",
        &[
            ("slots", z(&[2, 4, 4, 32])),
            ("actions", a.clone()),
            ("proprio", p.clone()),
        ],
    );
    assert!(
        e.contains("D = 32") && e.contains("slot_dim 16") && e.contains("another encoder"),
        "{e}"
    );
    let e = predict_err(
        "libero",
        &[
            ("slots", z(&[2, 4, 7, 16])),
            ("actions", a.clone()),
            ("proprio", p.clone()),
        ],
    );
    assert!(e.contains("N = 7") && e.contains("token layout"), "{e}");
    let e = predict_err(
        "libero",
        &[("slots", ok_slots.clone()), ("proprio", p.clone())],
    );
    assert!(e.contains("action token") && e.contains("needed"), "{e}");
    let e = predict_err(
        "libero",
        &[("slots", ok_slots.clone()), ("actions", a.clone())],
    );
    assert!(e.contains("proprio token"), "{e}");
    let e = predict_err(
        "libero",
        &[
            ("slots", ok_slots.clone()),
            ("actions", z(&[2, 4, 14])),
            ("proprio", p.clone()),
        ],
    );
    assert!(e.contains("28"), "{e}");
    let e = predict_err(
        "libero",
        &[
            ("slots", z(&[2, 5, 4, 16])),
            ("actions", z(&[2, 5, 28])),
            ("proprio", z(&[2, 5, 8])),
        ],
    );
    assert!(
        e.contains("history of 5 frames") && e.contains("1..=4"),
        "{e}"
    );
    let e = predict_err(
        "clevrer",
        &[("slots", z(&[2, 4, 4, 16])), ("actions", a.clone())],
    );
    assert!(e.contains("no action token"), "{e}");
    let e = predict_err(
        "libero_fac",
        &[("slots", ok_slots.clone()), ("actions", a.clone())],
    );
    assert!(e.contains("future action conditioning"), "{e}");
    let nan = Tensor::new(&[f32::NAN], &dev)
        .unwrap()
        .broadcast_as((2, 4, 4, 16))
        .unwrap()
        .contiguous()
        .unwrap();
    let e = predict_err("libero", &[("slots", nan), ("actions", a), ("proprio", p)]);
    assert!(e.contains("`slots`") && e.contains("non-finite"), "{e}");
    let e = predict_err("libero", &[("frames", ok_slots)]);
    assert!(e.contains("no `slots`"), "{e}");
}

#[test]
fn predictor_files_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    // missing file
    let e = Cjepa::load(&tmp.path().join("nope.safetensors"), &dev).unwrap_err();
    assert!(format!("{e:#}").contains("nope.safetensors"), "{e:#}");
    // an encoder given as a predictor
    let enc = fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let e = format!("{:#}", Cjepa::load(&enc, &dev).unwrap_err());
    assert!(
        e.contains("videosaur_encoder") && e.contains("cjepa_predictor"),
        "{e}"
    );
    // a tensor missing, a tensor the layout does not account for, a config whose layout lies
    let src = tiny("libero").join("predictor.safetensors");
    let (meta, _) = libero_jepa::io::read_header(&src).unwrap();
    let file = LjepaFile::open(&src, &dev).unwrap();
    let rewrite =
        |name: &str, edit: &dyn Fn(&mut HashMap<String, Tensor>, &mut serde_json::Value)| {
            let mut t: HashMap<String, Tensor> = (*file.tensors).clone();
            let mut cfg = file.config.clone();
            edit(&mut t, &mut cfg);
            let mut m = meta.clone();
            m.insert("ljepa.config".into(), cfg.to_string());
            let path = tmp.path().join(name);
            let v: Vec<(String, Tensor)> = t.into_iter().collect();
            libero_jepa::io::save_safetensors(&path, &v, Some(m)).unwrap();
            format!("{:#}", Cjepa::load(&path, &dev).unwrap_err())
        };
    let e = rewrite("missing.safetensors", &|t, _| {
        t.remove("predictor.transformer.layers.1.1.4.weight");
    });
    assert!(
        e.contains("missing.safetensors")
            && e.contains("layers.1.1.4.weight")
            && e.contains("missing"),
        "{e}"
    );
    let e = rewrite("layout.safetensors", &|_, c| {
        c["proprio"] = serde_json::json!(false);
        c["tokens_per_frame"] = serde_json::json!(5);
        c["token_order"] = serde_json::json!(["objects", "action"]);
    });
    assert!(
        e.contains("proprio_encoder.patch_embed.weight") && e.contains("does not account"),
        "{e}"
    );
    let e = rewrite("count.safetensors", &|_, c| {
        c["tokens_per_frame"] = serde_json::json!(7);
    });
    assert!(e.contains("tokens_per_frame 7"), "{e}");
    let e = rewrite("shape.safetensors", &|_, c| {
        c["slot_dim"] = serde_json::json!(32);
        c["heads"] = serde_json::json!(4);
    });
    assert!(e.contains("shape") && e.contains("expected"), "{e}");
    let e = rewrite("mask.safetensors", &|_, c| {
        c["masking"] = serde_json::json!({"k": 2, "mode": "fixed", "fixed_indices": [0, 1]});
    });
    assert!(e.contains("RandomState(42)") && e.contains("[1, 3]"), "{e}");
}

#[test]
fn exporter_refuses_unknown_layouts() {
    let bad = tiny("bad");
    let out = tempfile::tempdir().unwrap();
    let cases = [
        ("not_a_predictor.ckpt", "not a C-JEPA predictor checkpoint"),
        ("missing_tensor.ckpt", "transformer.layers.1.1.4.weight"),
        (
            "odd_action_encoder.ckpt",
            "action_encoder has an unknown layout",
        ),
        ("truncated.ckpt", "cannot be read as a PyTorch checkpoint"),
        ("nonexistent.ckpt", "no such file"),
    ];
    // one interpreter for all cases (importing torch is the slow part)
    let script = format!(
        "import sys; sys.path.insert(0, {exp:?}); import export_predictor as e\n\
         for f in sys.argv[1:]:\n    \
             rc = e.main([f, {out:?}, '--num-slots', '3', '--history', '2'])\n    \
             print('@@', rc, file=sys.stderr, flush=True)\n",
        exp = root().join("export").display().to_string(),
        out = out.path().join("x.safetensors").display().to_string(),
    );
    let o = std::process::Command::new(python())
        .arg("-c")
        .arg(script)
        .args(cases.iter().map(|(f, _)| bad.join(f)))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "exporter driver failed: {err}");
    let parts: Vec<&str> = err.split("@@").collect();
    assert_eq!(parts.len(), cases.len() + 1, "{err}");
    for (i, (file, needle)) in cases.iter().enumerate() {
        let msg = parts[i];
        let rc = parts[i + 1].split_whitespace().next().unwrap();
        assert_eq!(rc, "2", "{file}: exporter returned {rc}: {msg}");
        assert!(msg.contains(needle) && msg.contains(file), "{file}: {msg}");
    }
    assert!(!out.path().join("x.safetensors").exists());
}

/// Every parameter gets a gradient through the training forward with dropout on (no silently
/// detaching fused op on the path).
#[test]
fn training_forward_is_differentiable() {
    let dev = Device::Cpu;
    for name in ["pusht", "libero", "libero_fac"] {
        let dir = tiny(name);
        let file = LjepaFile::open(&dir.join("predictor.safetensors"), &dev).unwrap();
        let cfg: CjepaConfig = file.parse_config().unwrap();
        let vars: HashMap<String, Var> = file
            .tensors
            .iter()
            .map(|(k, t)| (k.clone(), Var::from_tensor(t).unwrap()))
            .collect();
        let tensors: HashMap<String, Tensor> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let model = Cjepa::new(&VarBuilder::from_tensors(tensors, DType::F32, &dev), &cfg).unwrap();
        let inp = load(&dir.join("inputs.safetensors"));
        let tok = model
            .tokens(&inp["slots"], inp.get("actions"), inp.get("proprio"))
            .unwrap();
        let th = cfg.history;
        let fa = cfg.fac.then(|| {
            tok.narrow(1, th, cfg.num_preds)
                .unwrap()
                .narrow(2, cfg.tokens_per_frame - 1, 1)
                .unwrap()
                .squeeze(2)
                .unwrap()
        });
        let mut drop = SeededDropout::new(7);
        let mask = sample_mask(&cfg, &mut ChaCha8Rng::seed_from_u64(1));
        let out = model
            .predictor
            .forward(
                &tok.narrow(1, 0, th).unwrap(),
                &mask,
                fa.as_ref(),
                Some(&mut drop),
            )
            .unwrap();
        let loss = out.sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        for (k, v) in &vars {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient for {k}"));
            let n = g
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "{name}: zero gradient for {k}");
        }
    }
}

#[test]
fn masking_and_dropout_are_seeded() {
    let dev = Device::Cpu;
    let file = LjepaFile::open(&tiny("libero").join("predictor.safetensors"), &dev).unwrap();
    let cfg: CjepaConfig = file.parse_config().unwrap();
    assert_eq!(cfg.masking.mode, MaskingMode::Random);
    let draw = |seed| {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..50)
            .map(|_| sample_mask(&cfg, &mut r))
            .collect::<Vec<_>>()
    };
    let (a, b) = (draw(3), draw(3));
    assert_eq!(a, b, "same seed, different masks");
    assert_ne!(a, draw(4));
    let mut seen = std::collections::HashSet::new();
    for m in &a {
        assert_eq!(m.len(), cfg.masking.k);
        assert!(m.iter().all(|&i| i < cfg.num_slots));
        assert!(m[0] != m[1], "repeated index {m:?}");
        seen.insert(m.clone());
    }
    assert!(seen.len() > 5, "random masking barely varies: {seen:?}");
    // fixed mode is C-JEPA's numpy RandomState(42) choice (docs/cjepa.md §1.4)
    assert_eq!(fixed_mask_indices(4, 1).unwrap(), vec![1]);
    assert_eq!(fixed_mask_indices(4, 2).unwrap(), vec![1, 3]);
    assert_eq!(fixed_mask_indices(4, 4).unwrap(), vec![1, 3, 0, 2]);
    assert_eq!(fixed_mask_indices(7, 3).unwrap(), vec![0, 1, 5]);
    assert_eq!(fixed_mask_indices(7, 4).unwrap(), vec![0, 1, 5, 2]);
    assert_eq!(fixed_mask_indices(8, 4).unwrap(), vec![1, 5, 0, 7]);
    // dropout: reproducible, rate p, 0/1 masks
    let mask = |seed| {
        SeededDropout::new(seed)
            .keep_mask(&[100, 100], 0.1, &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap()
    };
    let v = mask(9);
    assert_eq!(v, mask(9));
    assert_ne!(v, mask(10));
    let zeros = v.iter().filter(|&&x| x == 0).count();
    assert!(
        (800..1200).contains(&zeros),
        "{zeros} of 10000 dropped at p = 0.1"
    );
    assert!(v.iter().all(|&x| x <= 1));
}
