//! C-JEPA predictor: Rust against the float64 PyTorch reference on the same weights and inputs
//! (fixtures from tests/reference/make_predictor_fixtures.py), for every history length 1..=T_h, the
//! masked training forward without and with dropout, and each LIBERO-JEPA option.
//!
//! Two precisions: the F64 path against the float64 reference checks the implementation itself
//! (bound 1e-9; the issue asks 1e-5); the F32 path is what runs in practice. At full size with
//! random weights PyTorch's own float32 forward already differs from its float64 forward by up to
//! ~5e-5 (sharp attention on random weights), so F32 is held to 1e-5 on the tiny configurations
//! and to F32_FULL_TOL at full size.

mod common;

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::models::cjepa::{Cjepa, FixedDropout};

const TOL_F64: f32 = 1e-9;
const TOL_F32: f32 = 1e-5;
const F32_FULL_TOL: f32 = 3e-4;
const CONFIGS: [&str; 4] = ["pusht", "clevrer", "libero", "libero_fac"];

struct Case {
    model: Cjepa,
    inputs: HashMap<String, Tensor>,
    expected: HashMap<String, Tensor>,
}

fn case(dir: &Path, file: &str, dtype: DType) -> Case {
    let cast = |m: HashMap<String, Tensor>| -> HashMap<String, Tensor> {
        m.into_iter()
            .map(|(k, v)| (k, v.to_dtype(dtype).unwrap()))
            .collect()
    };
    Case {
        model: Cjepa::load_with_dtype(&dir.join(file), &Device::Cpu, dtype).unwrap(),
        inputs: cast(load(&dir.join("inputs.safetensors"))),
        expected: cast(load(&dir.join("expected.safetensors"))),
    }
}

/// Max abs difference, computed in F64 (so F64 errors far below f32 resolution are seen).
fn max_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let d = (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap();
    let v = d
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    v.into_iter().fold(0.0, f64::max) as f32
}

fn masked(c: &Case) -> Vec<usize> {
    c.inputs["masked"]
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(|x| x as usize)
        .collect()
}

fn check(size: &str, name: &str, file: &str) {
    let f32_tol = if size == "tiny" {
        TOL_F32
    } else {
        F32_FULL_TOL
    };
    check_dtype(size, name, file, DType::F64, TOL_F64);
    check_dtype(size, name, file, DType::F32, f32_tol);
}

fn check_dtype(size: &str, name: &str, file: &str, dtype: DType, tol: f32) {
    let dir = fixture_dir(size, "predictor").join(name);
    let c = case(&dir, file, dtype);
    let cfg = &c.model.cfg;
    let (th, tp) = (cfg.history, cfg.num_preds);
    let mut errs: Vec<(String, f32)> = vec![];
    let mut cmp = |what: String, got: &Tensor, want: &Tensor| {
        let e = max_err(got, want);
        eprintln!("{size} {dtype:?} {name:10} {what:16} max abs err {e:.3e}");
        errs.push((what, e));
    };

    let tokens = c
        .model
        .tokens(
            &c.inputs["slots"],
            c.inputs.get("actions"),
            c.inputs.get("proprio"),
        )
        .unwrap();
    cmp("tokens".into(), &tokens, &c.expected["tokens"]);
    let fa = cfg.fac.then(|| {
        tokens
            .narrow(1, th, tp)
            .unwrap()
            .narrow(2, cfg.tokens_per_frame - 1, 1)
            .unwrap()
            .squeeze(2)
            .unwrap()
    });
    for h in 1..=th {
        let want = &c.expected[&format!("infer_h{h}")];
        let x = tokens.narrow(1, th - h, h).unwrap();
        let got = c
            .model
            .predictor
            .forward_inference(&x, fa.as_ref())
            .unwrap();
        cmp(format!("inference T'={h}"), &got, want);
        // the public entry point from raw inputs gives the same
        let narrow = |t: &Tensor, n: usize| t.narrow(1, th - h, n).unwrap();
        let actions = c
            .inputs
            .get("actions")
            .map(|a| narrow(a, if cfg.fac { h + tp } else { h }));
        let proprio = c.inputs.get("proprio").map(|p| narrow(p, h));
        let got = c
            .model
            .predict(
                &narrow(&c.inputs["slots"], h),
                actions.as_ref(),
                proprio.as_ref(),
            )
            .unwrap();
        cmp(format!("predict T'={h}"), &got, want);
    }
    let hist = tokens.narrow(1, 0, th).unwrap();
    let m = masked(&c);
    let got = c
        .model
        .predictor
        .forward(&hist, &m, fa.as_ref(), None)
        .unwrap();
    cmp("train".into(), &got, &c.expected["train"]);
    let mut masks = VecDeque::new();
    for i in 0..3 * cfg.depth {
        masks.push_back(c.expected[&format!("dropmask.{i}")].clone());
    }
    let mut drop = FixedDropout { masks };
    let got = c
        .model
        .predictor
        .forward(&hist, &m, fa.as_ref(), Some(&mut drop))
        .unwrap();
    assert!(
        drop.masks.is_empty(),
        "the forward used fewer dropout masks than PyTorch"
    );
    cmp("train+dropout".into(), &got, &c.expected["train_drop"]);
    for (what, e) in &errs {
        assert!(
            *e <= tol,
            "{size} {dtype:?} {name}: {what} differs from PyTorch by {e:e} (> {tol:e})"
        );
    }
}

#[test]
fn tiny_all_configurations_match_pytorch() {
    for name in CONFIGS {
        check("tiny", name, "predictor.safetensors");
    }
}

/// The three checkpoint forms of the same weights load to the same numbers.
#[test]
fn tiny_pusht_every_checkpoint_form_matches_pytorch() {
    for file in [
        "predictor_lightning.safetensors",
        "predictor_bare.safetensors",
    ] {
        check("tiny", "pusht", file);
    }
}

#[test]
fn full_size_pusht_cjepa_layout_matches_pytorch() {
    check("full", "pusht", "predictor.safetensors");
}

#[test]
fn full_size_clevrer_video_only_matches_pytorch() {
    check("full", "clevrer", "predictor.safetensors");
}

#[test]
fn full_size_libero_mlp_proprio_l2norm_random_mask_matches_pytorch() {
    check("full", "libero", "predictor.safetensors");
}

#[test]
fn full_size_libero_fac_matches_pytorch() {
    check("full", "libero_fac", "predictor.safetensors");
}

/// Gradients of L = Σ R ⊙ train_drop for every parameter (through the token building, dropout
/// on) against torch's autograd: relative L2 error per parameter. F64 checks the backward itself
/// (~1e-11 measured); F32 at full size is looser for the reason the forward is (random weights,
/// sharp attention: worst measured 2e-4, in a LayerNorm weight).
fn check_grads(size: &str, name: &str, dtype: DType, tol: f64) {
    use candle_core::Var;
    use candle_nn::VarBuilder;
    use libero_jepa::io::LjepaFile;
    use libero_jepa::models::cjepa::CjepaConfig;
    let dev = Device::Cpu;
    let dir = fixture_dir(size, "predictor").join(name);
    let file = LjepaFile::open(&dir.join("predictor.safetensors"), &dev).unwrap();
    let cfg: CjepaConfig = file.parse_config().unwrap();
    let vars: HashMap<String, Var> = file
        .tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap(),
            )
        })
        .collect();
    let tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let model = Cjepa::new(&VarBuilder::from_tensors(tensors, dtype, &dev), &cfg).unwrap();
    let cast = |m: HashMap<String, Tensor>| -> HashMap<String, Tensor> {
        m.into_iter()
            .map(|(k, v)| (k, v.to_dtype(dtype).unwrap()))
            .collect()
    };
    let inp = cast(load(&dir.join("inputs.safetensors")));
    let exp = load(&dir.join("expected.safetensors"));
    let want = load(&dir.join("grads.safetensors"));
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
    let c = Case {
        model: model.clone(),
        inputs: inp.clone(),
        expected: HashMap::new(),
    };
    let mut drop = FixedDropout {
        masks: (0..3 * cfg.depth)
            .map(|i| exp[&format!("dropmask.{i}")].clone())
            .collect(),
    };
    let out = model
        .predictor
        .forward(
            &tok.narrow(1, 0, th).unwrap(),
            &masked(&c),
            fa.as_ref(),
            Some(&mut drop),
        )
        .unwrap();
    let loss = (out * want["weights"].to_dtype(dtype).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let mut worst = (String::new(), 0.0f64);
    for (k, v) in &vars {
        // the export names encoders `action_encoder.*` / `proprio_encoder.*`, as torch does
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient for {k}"));
        let w = &want[&format!("grad.{k}")];
        let g = g.to_dtype(DType::F64).unwrap().reshape(w.shape()).unwrap();
        let num = (&g - w)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
            .sqrt();
        let den = w
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
            .sqrt();
        let rel = num / den.max(1e-30);
        if std::env::var("LJEPA_GRAD_DEBUG").is_ok() {
            eprintln!("  {k:50} {rel:.3e}");
        }
        if rel > worst.1 {
            worst = (k.clone(), rel);
        }
        assert!(
            rel <= tol,
            "{size} {dtype:?} {name}: gradient of {k} has relative error {rel:e} (> {tol:e})"
        );
    }
    assert_eq!(
        vars.len() + 1,
        want.len(),
        "{name}: parameter count differs from torch"
    );
    eprintln!(
        "{size} {dtype:?} {name:10} gradients: worst relative error {:.3e} ({})",
        worst.1, worst.0
    );
}

#[test]
fn tiny_gradients_match_pytorch() {
    for name in CONFIGS {
        check_grads("tiny", name, DType::F64, 1e-9);
        check_grads("tiny", name, DType::F32, 1e-4);
    }
}

#[test]
fn full_size_gradients_match_pytorch() {
    for name in CONFIGS {
        check_grads("full", name, DType::F64, 1e-9);
        check_grads("full", name, DType::F32, 1e-3);
    }
}
