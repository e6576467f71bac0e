//! The ALOE head (src/models/aloe.rs) against the float64 PyTorch reference (tests/reference/aloe_ref.py)
//! on the same weights and inputs (fixtures from tests/reference/make_aloe_fixtures.py: tiny ones
//! committed in fixtures/aloe/tiny, the paper-size one made by `just fixtures-aloe` into
//! fixtures/full_aloe, gitignored), its batch and thread invariance, the export round trip in
//! both directions, and the refusals of bad inputs and files.
//!
//! Two precisions, as tests/predictor_parity.rs: the F64 path against the float64 reference
//! checks the implementation itself; the F32 paths (the differentiable one and the inference
//! kernels) are what runs, held to the 1e-5 on the logits.

mod common;

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use common::*;
use libero_jepa::formats::{self, kind};
use libero_jepa::io::LjepaFile;
use libero_jepa::models::aloe::{Aloe, AloeConfig, PAD_WORD};
use libero_jepa::models::cjepa::{FixedDropout, SeededDropout};

const TINY: [&str; 2] = ["mc_answer", "l2norm_mc"];
const TOL_F64: f32 = 1e-10;
const TOL_F32: f32 = 1e-5;

fn tiny_dir(name: &str) -> PathBuf {
    fixture_dir("tiny", "aloe").join(name)
}

/// The paper-size fixture, or None (with the reason on stderr) when it has not been made.
fn full_dir() -> Option<PathBuf> {
    let d = root().join("fixtures/full_aloe/clevrer");
    if d.join("expected.safetensors").is_file() {
        return Some(d);
    }
    eprintln!(
        "SKIPPED: the paper-size ALOE fixture {} is missing; make it with `just fixtures-aloe` \
         (needs the .venv of the README's set-up)",
        d.display()
    );
    None
}

fn head(dir: &Path, dtype: DType) -> Aloe {
    let f =
        LjepaFile::open_kind(&dir.join("head.safetensors"), kind::ALOE_HEAD, &Device::Cpu).unwrap();
    Aloe::from_file_with_dtype(&f, &Device::Cpu, dtype).unwrap()
}

/// Inputs with the word ids as u32 and the slots in `dtype`.
fn inputs(dir: &Path, dtype: DType) -> HashMap<String, Tensor> {
    load(&dir.join("inputs.safetensors"))
        .into_iter()
        .map(|(k, v)| {
            let v = match k.as_str() {
                "question" | "choice" | "text" => v.to_dtype(DType::U32).unwrap(),
                _ => v.to_dtype(dtype).unwrap(),
            };
            (k, v)
        })
        .collect()
}

/// Max abs difference, computed in F64.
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

fn masks(expected: &HashMap<String, Tensor>, which: &str, layers: usize) -> FixedDropout {
    FixedDropout {
        masks: (0..4 * layers)
            .map(|i| expected[&format!("dropmask_{which}.{i}")].clone())
            .collect::<VecDeque<_>>(),
    }
}

/// Every forward against the reference: eval (differentiable path), inference kernels, dropout.
fn check_logits(dir: &Path, what: &str, dtype: DType, tol: f32) {
    let h = head(dir, dtype);
    let x = inputs(dir, dtype);
    let e = load(&dir.join("expected.safetensors"));
    let (s, q, c) = (&x["slots"], &x["question"], &x["choice"]);
    let mut errs: Vec<(String, f32)> = vec![];
    let mut cmp = |name: &str, got: &Tensor, want: &Tensor| {
        let err = max_err(got, want);
        eprintln!("{what} {dtype:?} {name:22} max abs err {err:.3e}");
        errs.push((name.to_string(), err));
    };
    cmp(
        "mc_logits",
        &h.mc_logits(s, q, c, None).unwrap(),
        &e["mc_logits"],
    );
    cmp(
        "mc_logits_inference",
        &h.mc_logits_inference(s, q, c).unwrap(),
        &e["mc_logits"],
    );
    let mut drop = masks(&e, "mc", h.cfg.layers);
    let got = h.mc_logits(s, q, c, Some(&mut drop)).unwrap();
    assert!(
        drop.masks.is_empty(),
        "{what}: fewer dropout masks used than PyTorch"
    );
    cmp("mc_logits+dropout", &got, &e["mc_logits_drop"]);
    if h.cfg.answer_vocab > 0 {
        let t = &x["text"];
        cmp(
            "answer_logits",
            &h.answer_logits(s, t, None).unwrap(),
            &e["answer_logits"],
        );
        cmp(
            "answer_logits_inference",
            &h.answer_logits_inference(s, t).unwrap(),
            &e["answer_logits"],
        );
        let mut drop = masks(&e, "answer", h.cfg.layers);
        let got = h.answer_logits(s, t, Some(&mut drop)).unwrap();
        assert!(
            drop.masks.is_empty(),
            "{what}: fewer dropout masks used than PyTorch"
        );
        cmp("answer_logits+dropout", &got, &e["answer_logits_drop"]);
    }
    if dtype == DType::F32 {
        // for scale: PyTorch's own float32 forward against its float64 one
        let torch = max_err(&e["torch_f32_mc_logits"], &e["mc_logits"]);
        eprintln!("{what} (PyTorch f32 vs f64 mc logits: {torch:.3e})");
    }
    for (name, err) in errs {
        assert!(
            err <= tol,
            "{what} {dtype:?}: {name} differs from PyTorch by {err:e} (> {tol:e})"
        );
    }
}

/// torch's `binary_cross_entropy_with_logits` (mean): max(x,0) − x·y + log(1 + e^−|x|).
fn bce_with_logits(x: &Tensor, y: &Tensor) -> Tensor {
    let soft = x
        .abs()
        .unwrap()
        .neg()
        .unwrap()
        .exp()
        .unwrap()
        .affine(1.0, 1.0)
        .unwrap()
        .log()
        .unwrap();
    ((x.relu().unwrap() - (x * y).unwrap()).unwrap() + soft)
        .unwrap()
        .mean_all()
        .unwrap()
}

/// SlotFormer's loss (BCE on the multiple-choice logits + CE on the answer logits, dropout masks
/// of the fixture) backpropagated through the head: every trained tensor's gradient against
/// torch's autograd, as a relative L2 error per tensor.
fn check_grads(dir: &Path, what: &str, dtype: DType, tol: f64) {
    let dev = Device::Cpu;
    let file = LjepaFile::open(&dir.join("head.safetensors"), &dev).unwrap();
    let cfg: AloeConfig = file.parse_config().unwrap();
    let trainable = Aloe::trainable_names(&cfg);
    let vars: HashMap<String, Var> = trainable
        .iter()
        .map(|k| {
            let t = file.tensors[k].to_dtype(dtype).unwrap();
            (k.clone(), Var::from_tensor(&t).unwrap())
        })
        .collect();
    let mut tensors: HashMap<String, Tensor> = file
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.to_dtype(dtype).unwrap()))
        .collect();
    for (k, v) in &vars {
        tensors.insert(k.clone(), v.as_tensor().clone());
    }
    let h = Aloe::new(&VarBuilder::from_tensors(tensors, dtype, &dev), &cfg).unwrap();
    let x = inputs(dir, dtype);
    let e = load(&dir.join("expected.safetensors"));
    let want = load(&dir.join("grads.safetensors"));
    let (s, q, c) = (&x["slots"], &x["question"], &x["choice"]);
    let mut drop = masks(&e, "mc", cfg.layers);
    let mc = h.mc_logits(s, q, c, Some(&mut drop)).unwrap();
    let mut loss = bce_with_logits(&mc, &x["mc_target"]);
    if cfg.answer_vocab > 0 {
        let mut drop = masks(&e, "answer", cfg.layers);
        let logits = h.answer_logits(s, &x["text"], Some(&mut drop)).unwrap();
        let labels = x["answer_label"].to_dtype(DType::U32).unwrap();
        loss = (loss + candle_nn::loss::cross_entropy(&logits, &labels).unwrap()).unwrap();
    }
    let loss_err = max_err(&loss.reshape(1).unwrap(), &want["loss"]);
    let grads = loss.backward().unwrap();
    let mut worst = (String::new(), 0.0f64, 0.0f32);
    for k in &trainable {
        let g = grads
            .get(vars[k].as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient for {k}"));
        let w = &want[&format!("grad.{k}")];
        let g = g.to_dtype(DType::F64).unwrap();
        let num = (&g - w).unwrap().sqr().unwrap().sum_all().unwrap();
        let den = w.sqr().unwrap().sum_all().unwrap();
        let rel =
            (num.to_scalar::<f64>().unwrap() / den.to_scalar::<f64>().unwrap().max(1e-300)).sqrt();
        // PAD rows of the embedding and never-read positions have zero gradients in both
        let rel = if den.to_scalar::<f64>().unwrap() == 0.0 {
            num.to_scalar::<f64>().unwrap().sqrt()
        } else {
            rel
        };
        if std::env::var("LJEPA_GRAD_DEBUG").is_ok() {
            eprintln!("  {k:55} {rel:.3e}");
        }
        if rel > worst.1 {
            worst = (k.clone(), rel, max_err(&g, w));
        }
        assert!(
            rel <= tol,
            "{what} {dtype:?}: gradient of {k} has relative error {rel:e} (> {tol:e})"
        );
    }
    // grad.* of every trained tensor, the loss, and torch's own f32 error
    assert_eq!(
        trainable.len() + 2,
        want.len(),
        "{what}: trained tensor count differs from torch's"
    );
    let torch_f32 = want["torch_f32_worst_rel"].to_vec1::<f64>().unwrap()[0];
    eprintln!(
        "{what} {dtype:?} loss err {loss_err:.3e}; gradients: worst relative error {:.3e} ({}, max abs {:.3e}); PyTorch's own f32 gradients: worst {torch_f32:.3e}",
        worst.1, worst.0, worst.2
    );
    assert!(
        loss_err <= tol as f32,
        "{what}: loss differs by {loss_err:e}"
    );
}

#[test]
fn tiny_logits_match_pytorch() {
    for name in TINY {
        check_logits(&tiny_dir(name), name, DType::F64, TOL_F64);
        check_logits(&tiny_dir(name), name, DType::F32, TOL_F32);
    }
}

#[test]
fn tiny_gradients_match_pytorch() {
    for name in TINY {
        check_grads(&tiny_dir(name), name, DType::F64, 1e-9);
        check_grads(&tiny_dir(name), name, DType::F32, 1e-4);
    }
}

#[test]
fn paper_size_logits_match_pytorch() {
    let Some(dir) = full_dir() else { return };
    check_logits(&dir, "clevrer", DType::F64, TOL_F64);
    check_logits(&dir, "clevrer", DType::F32, TOL_F32);
}

#[test]
fn paper_size_gradients_match_pytorch() {
    let Some(dir) = full_dir() else { return };
    check_grads(&dir, "clevrer", DType::F64, 1e-9);
    check_grads(&dir, "clevrer", DType::F32, 1e-3);
}

// ------------------------------------------------------------------------------------------------
// Batch and thread invariance of the inference path

/// The fixture's four samples plus a fifth (sample 1's slots scaled, its ids shifted), as one
/// batch of five.
fn batch_of_five(dir: &Path) -> (Tensor, Tensor, Tensor, Tensor, usize) {
    let x = inputs(dir, DType::F32);
    let v = head(dir, DType::F32).cfg.vocab.len() as u32;
    let shift = |t: &Tensor| -> Tensor {
        let rows = t.narrow(0, 1, 1).unwrap().to_vec2::<u32>().unwrap();
        let r: Vec<u32> = rows[0]
            .iter()
            .map(|&i| if i == 0 { 0 } else { 1 + i % (v - 1) })
            .collect();
        let n = r.len();
        Tensor::cat(&[t, &Tensor::from_vec(r, (1, n), &Device::Cpu).unwrap()], 0).unwrap()
    };
    let extra = (x["slots"].narrow(0, 1, 1).unwrap() * 1.1).unwrap();
    let slots = Tensor::cat(&[&x["slots"], &extra], 0).unwrap();
    let b = slots.dim(0).unwrap();
    (
        slots,
        shift(&x["question"]),
        shift(&x["choice"]),
        shift(&x["text"]),
        b,
    )
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

fn check_invariance(dir: &Path, what: &str) {
    let h = head(dir, DType::F32);
    let (s, q, c, t, b) = batch_of_five(dir);
    let answers = h.cfg.answer_vocab > 0;
    let run = |s: &Tensor, q: &Tensor, c: &Tensor, t: &Tensor| -> (Vec<u32>, Vec<u32>) {
        let mc = bits(&h.mc_logits_inference(s, q, c).unwrap());
        let ans = if answers {
            bits(&h.answer_logits_inference(s, t).unwrap())
        } else {
            vec![]
        };
        (mc, ans)
    };
    let (mc5, ans5) = run(&s, &q, &c, &t);
    let per = h.cfg.answer_vocab;
    for i in 0..b {
        let one = |x: &Tensor| x.narrow(0, i, 1).unwrap();
        let (mc1, ans1) = run(&one(&s), &one(&q), &one(&c), &one(&t));
        assert_eq!(
            mc1[0], mc5[i],
            "{what}: sample {i}'s logit alone differs from in a batch of {b}"
        );
        assert_eq!(
            ans1,
            ans5[i * per..(i + 1) * per],
            "{what}: sample {i}'s answer logits alone differ from in a batch of {b}"
        );
    }
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let got = pool.install(|| run(&s, &q, &c, &t));
        assert_eq!(
            got,
            (mc5.clone(), ans5.clone()),
            "{what}: {threads} threads give other logits"
        );
    }
    // the test would mean little if the five logits were all alike
    assert!(
        mc5.windows(2).any(|w| w[0] != w[1]),
        "{what}: all logits equal"
    );
    eprintln!("{what}: inference logits bit-identical at batch 1 and 5 and on 1, 2, 3 threads");
}

#[test]
fn inference_logits_do_not_depend_on_batch_or_threads() {
    for name in TINY {
        check_invariance(&tiny_dir(name), name);
    }
    if let Some(dir) = full_dir() {
        check_invariance(&dir, "clevrer");
    }
}

// ------------------------------------------------------------------------------------------------
// Export round trip

fn run_py(args: &[&dyn AsRef<std::ffi::OsStr>]) -> (i32, String, String) {
    let o = Command::new(python())
        .args(args.iter().map(|a| a.as_ref()))
        .current_dir(root())
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn export_args(cfg: &AloeConfig) -> Vec<String> {
    let mut v: Vec<String> = [
        ("--num-slots", cfg.num_slots),
        ("--frames", cfg.frames),
        ("--question-len", cfg.question_len),
        ("--choice-len", cfg.choice_len),
    ]
    .iter()
    .flat_map(|(k, v)| [k.to_string(), v.to_string()])
    .collect();
    if cfg.slot_l2norm {
        v.push("--slot-l2norm".into());
    }
    v
}

fn export(ckpt: &Path, vocab: &Path, out: &Path, cfg: &AloeConfig) -> (i32, String, String) {
    let script = root().join("export/export_aloe.py");
    let extra = export_args(cfg);
    let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![&script, &ckpt, &out, &"--vocab", &vocab];
    args.extend(extra.iter().map(|s| s as &dyn AsRef<std::ffi::OsStr>));
    run_py(&args)
}

/// `--to-torch` with `--check`: (the torch module's mc logits, its answer logits if any).
fn to_torch(file: &Path, pth: &Path, inputs: &Path, out: &Path) -> HashMap<String, Tensor> {
    let script = root().join("export/export_aloe.py");
    let (code, stdout, err) = run_py(&[
        &script,
        &"--to-torch",
        &file,
        &pth,
        &"--check",
        &inputs,
        &out,
    ]);
    assert_eq!(code, 0, "--to-torch failed: {err}");
    assert!(stdout.contains("strict load OK"), "{stdout}");
    load(out)
}

#[test]
fn export_round_trip_both_ways() {
    let tmp = tempfile::tempdir().unwrap();
    for name in TINY {
        let dir = tiny_dir(name);
        let h = head(&dir, DType::F64);
        let out = tmp.path().join(format!("{name}.safetensors"));
        let (code, stdout, err) =
            export(&dir.join("aloe.pth"), &dir.join("vocab.json"), &out, &h.cfg);
        assert_eq!(code, 0, "{name}: export failed: {err}");
        assert!(stdout.contains("aloe_head"), "{stdout}");
        // the same tensors and configuration as the fixture's export
        let (a, b) = (load(&out), load(&dir.join("head.safetensors")));
        assert_eq!(a.len(), b.len(), "{name}");
        for (k, v) in &b {
            assert_eq!(max_abs_diff(&a[k], v), 0.0, "{name}: {k}");
        }
        let f = LjepaFile::open(&out, &Device::Cpu).unwrap();
        let src = f.source.clone().expect("ljepa.source");
        assert_eq!(src["file"], "aloe.pth");
        assert_eq!(src["sha256"].as_str().map(str::len), Some(64));
        let exported = Aloe::from_file_with_dtype(&f, &Device::Cpu, DType::F64).unwrap();
        assert_eq!(exported.cfg, h.cfg);
        assert_eq!(
            exported.cfg.vocab[0], PAD_WORD,
            "SlotFormer's PAD word is stored as {PAD_WORD}"
        );
        // Rust logits from the new export, then torch's from the state_dict written back
        let x = inputs(&dir, DType::F64);
        let rust = exported
            .mc_logits(&x["slots"], &x["question"], &x["choice"], None)
            .unwrap();
        let e = load(&dir.join("expected.safetensors"));
        assert!(max_err(&rust, &e["mc_logits"]) <= TOL_F64, "{name}");
        let pth = tmp.path().join(format!("{name}_back.pth"));
        let back = to_torch(
            &out,
            &pth,
            &dir.join("inputs.safetensors"),
            &tmp.path().join(format!("{name}_check.safetensors")),
        );
        let err = max_err(&back["mc_logits"], &rust);
        assert!(
            err <= TOL_F64,
            "{name}: torch after the round trip differs by {err:e}"
        );
        if h.cfg.answer_vocab > 0 {
            let rust = exported
                .answer_logits(&x["slots"], &x["text"], None)
                .unwrap();
            let err = max_err(&back["answer_logits"], &rust);
            assert!(
                err <= TOL_F64,
                "{name}: answer logits after the round trip differ by {err:e}"
            );
        }
        // and the written state_dict is SlotFormer's original, key for key, bit for bit
        let script = format!(
            "import torch; a = torch.load('{}', weights_only=False)['state_dict']; \
             b = torch.load('{}', weights_only=False)['state_dict']; \
             assert list(a) == list(b), 'key order'; \
             assert all(torch.equal(a[k], b[k]) for k in a); print('same')",
            dir.join("aloe.pth").display(),
            pth.display()
        );
        let (code, stdout, err) = run_py(&[&"-c", &script]);
        assert_eq!((code, stdout.trim()), (0, "same"), "{name}: {err}");
    }
}

/// Writes an aloe_head file from Rust (what a head trained here would be saved as).
fn save_head(
    path: &Path,
    cfg: &AloeConfig,
    tensors: &HashMap<String, Tensor>,
    meta: HashMap<String, String>,
) {
    let t: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let mut m = formats::metadata(kind::ALOE_HEAD, &serde_json::to_value(cfg).unwrap());
    m.extend(meta);
    std::fs::write(path, safetensors::serialize(t, Some(m)).unwrap()).unwrap();
}

#[test]
fn a_head_initialised_in_rust_loads_in_torch_with_the_same_logits() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny_dir("mc_answer");
    let cfg = head(&dir, DType::F32).cfg;
    let mut t = Aloe::init_tensors(&cfg, 11, &Device::Cpu).unwrap();
    // CLS and the position table start at zero; give them values so that they count here
    for (i, k) in ["CLS", "transformer_encoder.pos_embedding"]
        .into_iter()
        .enumerate()
    {
        let dims = t[k].dims().to_vec();
        let r = libero_jepa::util::seeded_normal(20 + i as u64, &dims, &Device::Cpu).unwrap();
        t.insert(k.to_string(), r);
    }
    let file = tmp.path().join("rust_head.safetensors");
    save_head(&file, &cfg, &t, HashMap::new());
    let h = Aloe::from_file_with_dtype(
        &LjepaFile::open(&file, &Device::Cpu).unwrap(),
        &Device::Cpu,
        DType::F64,
    )
    .unwrap();
    let x = inputs(&dir, DType::F64);
    let back = to_torch(
        &file,
        &tmp.path().join("back.pth"),
        &dir.join("inputs.safetensors"),
        &tmp.path().join("check.safetensors"),
    );
    let rust = h
        .mc_logits(&x["slots"], &x["question"], &x["choice"], None)
        .unwrap();
    let err = max_err(&back["mc_logits"], &rust);
    assert!(
        err <= TOL_F64,
        "torch differs from Rust by {err:e} on a Rust-made head"
    );
    let rust = h.answer_logits(&x["slots"], &x["text"], None).unwrap();
    assert!(max_err(&back["answer_logits"], &rust) <= TOL_F64);
}

// ------------------------------------------------------------------------------------------------
// Refusals

fn err_of<T>(r: candle_core::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_inputs_are_refused_naming_the_expected_shape() {
    let dir = tiny_dir("mc_answer");
    let h = head(&dir, DType::F32);
    let x = inputs(&dir, DType::F32);
    let (s, q, c, t) = (&x["slots"], &x["question"], &x["choice"], &x["text"]);
    let dev = Device::Cpu;
    let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
    // [B,2,3,6]: 2 frames × 3 slots × 6
    let e = err_of(h.mc_logits_inference(&zeros(&[4, 2, 3, 7]), q, c));
    assert!(e.contains("[B,2,3,6]") && e.contains("D = 7"), "{e}");
    let e = err_of(h.mc_logits(&zeros(&[4, 3, 3, 6]), q, c, None));
    assert!(e.contains("[B,2,3,6]") && e.contains("3 frames"), "{e}");
    let e = err_of(h.mc_logits_inference(&zeros(&[4, 2, 4, 6]), q, c));
    assert!(e.contains("[B,2,3,6]") && e.contains("N = 4"), "{e}");
    let e = err_of(h.mc_logits_inference(&zeros(&[4, 6, 6]), q, c));
    assert!(e.contains("[B,2,3,6]"), "{e}");
    let e = err_of(h.mc_logits_inference(s, &q.narrow(1, 0, 3).unwrap(), c));
    assert!(e.contains("question") && e.contains("[B,4]"), "{e}");
    let e = err_of(h.mc_logits_inference(s, q, &t.narrow(1, 0, 4).unwrap()));
    assert!(e.contains("choice") && e.contains("[B,3]"), "{e}");
    let e = err_of(h.answer_logits_inference(s, q));
    assert!(e.contains("text") && e.contains("[B,7]"), "{e}");
    let e = err_of(h.mc_logits_inference(s, &q.to_dtype(DType::I64).unwrap(), c));
    assert!(e.contains("U32"), "{e}");
    let big = Tensor::full(9u32, (4, 4), &dev).unwrap();
    let e = err_of(h.mc_logits_inference(s, &big, c));
    assert!(
        e.contains("id 9") && e.contains("vocabulary of 9 words"),
        "{e}"
    );
    let e = err_of(h.mc_logits_inference(&s.narrow(0, 0, 2).unwrap(), q, c));
    assert!(e.contains("2 samples") && e.contains('4'), "{e}");
    let e = err_of(h.mc_logits_inference(s, q, &c.narrow(0, 0, 3).unwrap()));
    assert!(e.contains("for 3"), "{e}");
    // a head without cls_answer_mlp
    let mc_only = head(&tiny_dir("l2norm_mc"), DType::F32);
    let x2 = inputs(&tiny_dir("l2norm_mc"), DType::F32);
    let e = err_of(mc_only.answer_logits_inference(&x2["slots"], &x2["text"]));
    assert!(e.contains("no descriptive answer MLP"), "{e}");
}

#[test]
fn files_with_missing_unknown_or_misshapen_tensors_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny_dir("mc_answer");
    let file = LjepaFile::open(&dir.join("head.safetensors"), &Device::Cpu).unwrap();
    let cfg: AloeConfig = file.parse_config().unwrap();
    let good: HashMap<String, Tensor> = (*file.tensors).clone();
    let write = |name: &str,
                 t: &HashMap<String, Tensor>,
                 cfg: &AloeConfig,
                 meta: HashMap<String, String>| {
        let p = tmp.path().join(name);
        save_head(&p, cfg, t, meta);
        p
    };
    let load_err = |p: &Path| match Aloe::load(p, &Device::Cpu) {
        Ok(_) => panic!("{} loaded", p.display()),
        Err(e) => format!("{e:#}"),
    };
    let dropped = "transformer_encoder.layers.1.linear2.weight";
    let mut t = good.clone();
    t.remove(dropped);
    let p = write("missing.safetensors", &t, &cfg, HashMap::new());
    let e = load_err(&p);
    assert!(
        e.contains(&p.display().to_string()) && e.contains("missing") && e.contains(dropped),
        "{e}"
    );

    let mut t = good.clone();
    t.insert(
        "mask_token".into(),
        Tensor::zeros((1, 6), DType::F32, &Device::Cpu).unwrap(),
    );
    let p = write("unknown.safetensors", &t, &cfg, HashMap::new());
    let e = load_err(&p);
    assert!(
        e.contains(&p.display().to_string())
            && e.contains("mask_token")
            && e.contains("does not account"),
        "{e}"
    );

    let mut t = good.clone();
    let b = "transformer_encoder.layers.0.linear1.bias";
    t.insert(
        b.into(),
        Tensor::zeros(17, DType::F32, &Device::Cpu).unwrap(),
    );
    let p = write("shape.safetensors", &t, &cfg, HashMap::new());
    let e = load_err(&p);
    assert!(
        e.contains(&p.display().to_string())
            && e.contains(b)
            && e.contains("[17]")
            && e.contains("[16]"),
        "{e}"
    );

    // a configuration that does not match the tensors: 3 frames need 17 positions
    let wrong = AloeConfig {
        frames: 3,
        ..cfg.clone()
    };
    let p = write("frames.safetensors", &good, &wrong, HashMap::new());
    let e = load_err(&p);
    assert!(
        e.contains("pos_embedding") && e.contains("[1, 17, 12]"),
        "{e}"
    );

    let bad_vocab = AloeConfig {
        vocab: std::iter::once("PAD".to_string())
            .chain(cfg.vocab[1..].iter().cloned())
            .collect(),
        ..cfg.clone()
    };
    let p = write("vocab.safetensors", &good, &bad_vocab, HashMap::new());
    let e = load_err(&p);
    assert!(
        e.contains(&p.display().to_string()) && e.contains("vocab[0]"),
        "{e}"
    );

    // another kind of file
    let p = tmp.path().join("predictor_kind.safetensors");
    let tt: Vec<(&str, &Tensor)> = good.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let m = formats::metadata(kind::CJEPA_PREDICTOR, &serde_json::to_value(&cfg).unwrap());
    std::fs::write(&p, safetensors::serialize(tt, Some(m)).unwrap()).unwrap();
    let e = load_err(&p);
    assert!(
        e.contains("cjepa_predictor") && e.contains("aloe_head"),
        "{e}"
    );

    // a training checkpoint's EMA copies are recognised only with its ljepa.train metadata
    let mut t = good.clone();
    t.insert("ema.CLS".into(), good["CLS"].clone());
    let p = write("ema_no_train.safetensors", &t, &cfg, HashMap::new());
    assert!(load_err(&p).contains("ema.CLS"));
    let train = HashMap::from([(formats::KEY_TRAIN.to_string(), "{}".to_string())]);
    let p = write("ema_train.safetensors", &t, &cfg, train);
    Aloe::load(&p, &Device::Cpu).unwrap();
}

#[test]
fn the_exporter_refuses_bad_checkpoints_and_vocabularies() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny_dir("mc_answer");
    let bad = fixture_dir("tiny", "aloe").join("bad");
    let cfg = head(&dir, DType::F32).cfg;
    let out = tmp.path().join("out.safetensors");
    let vocab = dir.join("vocab.json");
    for (file, words) in [
        (
            "missing_tensor.pth",
            vec!["missing", "transformer_encoder.layers.1.linear2.weight"],
        ),
        ("unexpected_tensor.pth", vec!["unexpected", "mask_token"]),
        (
            "wrong_shape.pth",
            vec!["wrong shape", "linear1.bias", "(17,)", "(16,)"],
        ),
        (
            "wrong_positions.pth",
            vec!["pos_embedding", "17", "14 positions"],
        ),
    ] {
        let (code, _, err) = export(&bad.join(file), &vocab, &out, &cfg);
        assert_eq!(code, 2, "{file}: {err}");
        assert!(
            err.contains(file),
            "{file}: the message does not name the file: {err}"
        );
        for w in words {
            assert!(err.contains(w), "{file}: {w:?} not in {err}");
        }
    }
    let ckpt = dir.join("aloe.pth");
    for (file, words) in [
        ("vocab_short.json", vec!["8 words", "9 rows"]),
        ("vocab_no_pad.json", vec!["id 0", "PAD"]),
        ("vocab_gap.json", vec!["ids are not 0..2"]),
    ] {
        let (code, _, err) = export(&ckpt, &bad.join(file), &out, &cfg);
        assert_eq!(code, 2, "{file}: {err}");
        assert!(err.contains(file), "{file}: {err}");
        for w in words {
            assert!(err.contains(w), "{file}: {w:?} not in {err}");
        }
    }
    assert!(!out.exists(), "a refused export left a file behind");
}

// ------------------------------------------------------------------------------------------------
// Speed (run by hand: `cargo test --release --test aloe_parity -- --ignored --nocapture`)

#[test]
#[ignore]
fn paper_size_training_step_speed() {
    let mut vocab = vec![PAD_WORD.to_string()];
    vocab.extend((1..82).map(|i| format!("w{i}")));
    let layers: usize = std::env::var("ALOE_LAYERS").map_or(12, |v| v.parse().unwrap());
    let cfg = AloeConfig {
        slot_dim: 128,
        num_slots: 7,
        frames: 25,
        input_dim: 16,
        heads: 8,
        layers,
        ffn_dim: 512,
        cls_mlp_dim: 128,
        question_len: 20,
        choice_len: 12,
        answer_vocab: 22,
        dropout: 0.1,
        ln_eps: 1e-5,
        slot_l2norm: false,
        vocab,
    };
    let dev = Device::Cpu;
    let t = Aloe::init_tensors(&cfg, 0, &dev).unwrap();
    let vars: HashMap<String, Var> = t
        .iter()
        .filter(|(k, _)| !k.ends_with("_token"))
        .map(|(k, v)| (k.clone(), Var::from_tensor(v).unwrap()))
        .collect();
    let mut tensors = t.clone();
    for (k, v) in &vars {
        tensors.insert(k.clone(), v.as_tensor().clone());
    }
    let h = Aloe::new(&VarBuilder::from_tensors(tensors, DType::F32, &dev), &cfg).unwrap();
    let b = 32;
    let slots = libero_jepa::util::seeded_normal(1, &[b, 25, 7, 128], &dev).unwrap();
    let ids = |n: usize, seed: u32| {
        let v: Vec<u32> = (0..b * n)
            .map(|i| {
                if i % n >= n - 3 {
                    0
                } else {
                    1 + (i as u32 * 7 + seed) % 81
                }
            })
            .collect();
        Tensor::from_vec(v, (b, n), &dev).unwrap()
    };
    let (q, c) = (ids(20, 1), ids(12, 2));
    let target =
        Tensor::from_vec((0..b).map(|i| (i % 2) as f32).collect::<Vec<_>>(), b, &dev).unwrap();
    let mut drop = SeededDropout::new(0);
    let steps = 3;
    let mut times = vec![];
    for _ in 0..=steps {
        let t0 = std::time::Instant::now();
        let logits = h.mc_logits(&slots, &q, &c, Some(&mut drop)).unwrap();
        let loss = bce_with_logits(&logits, &target);
        let g = loss.backward().unwrap();
        assert!(g.get(vars["CLS"].as_tensor()).is_some());
        times.push(t0.elapsed().as_secs_f64());
    }
    let best = times[1..].iter().cloned().fold(f64::INFINITY, f64::min);
    let t0 = std::time::Instant::now();
    h.mc_logits_inference(&slots, &q, &c).unwrap();
    let inf = t0.elapsed().as_secs_f64();
    eprintln!(
        "ALOE {layers} layers, L {}, batch {b}: fwd+bwd best {best:.2} s ({:.1} sequences/s; steps {times:.2?}); inference {inf:.2} s ({:.1} sequences/s); {} threads",
        cfg.seq_len(),
        b as f64 / best,
        b as f64 / inf,
        rayon::current_num_threads()
    );
}
