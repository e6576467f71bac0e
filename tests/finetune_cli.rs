//! `ljepa finetune` end to end on tiny slots (synth + extract with the tiny encoder): resume after
//! SIGKILL equals an uninterrupted run bit for bit, mismatched inputs are refused before the
//! first step, presets resolve to the paper's recipes, and a fine-tuned checkpoint reads back as
//! a predictor in Rust and, through export/import_finetuned.py, in PyTorch with the same outputs.

mod common;

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::io::{read_header, LjepaFile};
use libero_jepa::models::cjepa::Cjepa;

/// Tiny slots, made once per test binary.
fn slots() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    tiny_slots_once(
        &DIR,
        &[
            "--tasks",
            "2",
            "--demos",
            "6",
            "--min-steps",
            "64",
            "--max-steps",
            "88",
        ],
    )
}

fn root_path(rel: &str) -> PathBuf {
    root().join(rel)
}

fn predictor() -> PathBuf {
    root_path("fixtures/finetune/tiny/predictor.safetensors")
}

/// v6e with inverse dynamics added, so every kind of draw and the extra head are covered.
fn base_args(out: &Path) -> Vec<String> {
    [
        "finetune",
        "--init",
        predictor().to_str().unwrap(),
        "--slots",
        slots().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--preset",
        "v6e",
        "--mask",
        "1",
        "--inverse-dynamics",
        "0.05",
        "--inv-hidden",
        "8",
        "--steps",
        "24",
        "--batch",
        "8",
        "--seed",
        "3",
        "--clip",
        "1.0",
        "--warmup",
        "2",
        "--eval-every",
        "8",
        "--eval-horizon",
        "5",
        "--eval-trajectories",
        "2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn run_ok(args: &[String]) -> String {
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let (ok, out, err) = run_ljepa(&a);
    assert!(ok, "ljepa {a:?} failed:\n{err}");
    out
}

fn run_err(args: &[String]) -> String {
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let (ok, _, err) = run_ljepa(&a);
    assert!(!ok, "ljepa {a:?} should have failed");
    err
}

fn with(mut a: Vec<String>, extra: &[&str]) -> Vec<String> {
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

struct Guard(Child);
impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn tensors_bits(path: &Path) -> BTreeMap<String, Vec<u32>> {
    load(path)
        .into_iter()
        .map(|(n, t): (String, Tensor)| {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            (n, v.iter().map(|x| x.to_bits()).collect())
        })
        .collect()
}

fn train_meta(path: &Path) -> serde_json::Value {
    serde_json::from_str(&read_header(path).unwrap().0["ljepa.train"]).unwrap()
}

#[test]
fn sigkill_then_resume_equals_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full");
    run_ok(&base_args(&full));
    let ck_full = full.join("checkpoint.safetensors");
    assert_eq!(train_meta(&ck_full)["step"], 24);
    let names = tensors_bits(&ck_full);
    for want in [
        "inverse_dynamics.0.weight",
        "ema.inverse_dynamics.2.bias",
        "ema.predictor.mask_token",
        "optim.action_encoder.action_encoder.0.weight.exp_avg",
    ] {
        assert!(names.contains_key(want), "checkpoint lacks {want}");
    }

    // Killed at step 12: the checkpoint is at step 8, the metrics already hold lines 9..12.
    let killed = dir.path().join("killed");
    let a = with(base_args(&killed), &["--wait-at-step", "12"]);
    let mut child = Guard(
        Command::new(ljepa_bin())
            .args(&a)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    for _ in 0..60_000 {
        if killed.join(".waiting").exists() {
            break;
        }
        if let Some(st) = child.0.try_wait().unwrap() {
            panic!("ljepa exited ({st}) before step 12");
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    assert!(killed.join(".waiting").exists(), "never reached step 12");
    child.0.kill().unwrap();
    assert_eq!(child.0.wait().unwrap().signal(), Some(9));
    let ck = killed.join("checkpoint.safetensors");
    assert_eq!(train_meta(&ck)["step"], 8);
    let lines = std::fs::read_to_string(killed.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 12);

    run_ok(&with(base_args(&killed), &["--resume"]));
    let (x, y) = (tensors_bits(&ck_full), tensors_bits(&ck));
    assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>());
    for (n, v) in &x {
        assert!(*v == y[n], "tensor `{n}` differs between the runs");
    }
    assert_eq!(
        read_header(&ck_full).unwrap().0,
        read_header(&ck).unwrap().0
    );
    for f in ["metrics.jsonl", "eval.jsonl"] {
        assert!(
            std::fs::read(full.join(f)).unwrap() == std::fs::read(killed.join(f)).unwrap(),
            "{f} differs between the runs"
        );
    }
    // evaluations at 0, 8, 16, 24, and the Figure 1 plot
    let evals = std::fs::read_to_string(full.join("eval.jsonl")).unwrap();
    let steps: Vec<u64> = evals
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, [0, 8, 16, 24]);
    assert!(
        std::fs::metadata(full.join("delta_vs_step.png"))
            .unwrap()
            .len()
            > 1000
    );
    // every term, both learning rates and the gradient norm are logged per step
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    for t in ["pred", "hist", "proprio", "contrast", "inv", "total"] {
        assert!(first["loss"][t].is_number(), "no loss term {t}: {first}");
    }
    assert!(first["lr"]["action_encoder"].is_number() && first["lr"]["predictor"].is_number());
    assert!(first["grad_norm"].is_number());

    // the comparison can fail: another seed ends elsewhere
    let other = dir.path().join("other");
    let mut a = base_args(&other);
    let i = a.iter().position(|s| s == "--seed").unwrap();
    a[i + 1] = "4".into();
    run_ok(&a);
    let z = tensors_bits(&other.join("checkpoint.safetensors"));
    assert_ne!(x["predictor.to_out.weight"], z["predictor.to_out.weight"]);

    // a resume with other options is refused, naming the file
    let err = run_err(&with(base_args(&full), &["--resume", "--margin", "0.7"]));
    assert!(
        err.contains(&ck_full.display().to_string()) && err.contains("training options"),
        "{err}"
    );
}

#[test]
fn mismatched_inputs_are_refused_before_the_first_step() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(PathBuf, &str)> = vec![
        // 4 slots of 16: the predictor of another encoder configuration
        (
            root_path("fixtures/predictor/tiny/libero/predictor.safetensors"),
            "another encoder",
        ),
        // 3 slots of 16 but 2 × 5 stacked actions and proprio of 4: another token layout
        (
            root_path("fixtures/predictor/tiny/pusht/predictor.safetensors"),
            "another frameskip",
        ),
        // not a predictor at all
        (
            root_path("fixtures/encoder/tiny/encoder_hf.safetensors"),
            "cjepa_predictor",
        ),
    ];
    for (i, (init, want)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("run{i}"));
        let mut a = base_args(&out);
        let k = a.iter().position(|s| s == "--init").unwrap();
        a[k + 1] = init.display().to_string();
        let err = run_err(&a);
        assert!(
            err.contains(want) && err.contains(&init.display().to_string()),
            "{init:?}: {err}"
        );
        assert!(!out.join("checkpoint.safetensors").exists());
    }
    // slots whose manifest lost its statistics
    let bad = dir.path().join("nostats");
    std::fs::create_dir_all(&bad).unwrap();
    // the manifest is read (and refused) before any slot file
    let mpath = bad.join("manifest.json");
    std::fs::copy(slots().join("manifest.json"), &mpath).unwrap();
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m.as_object_mut().unwrap().remove("stats");
    std::fs::write(&mpath, serde_json::to_string(&m).unwrap()).unwrap();
    let out = dir.path().join("run_nostats");
    let mut a = base_args(&out);
    let k = a.iter().position(|s| s == "--slots").unwrap();
    a[k + 1] = bad.display().to_string();
    let err = run_err(&a);
    assert!(
        err.contains("statistics") && err.contains(&mpath.display().to_string()),
        "{err}"
    );
    // more masked slots than the predictor has
    let mut a = base_args(&dir.path().join("run_mask"));
    let k = a.iter().position(|s| s == "--mask").unwrap();
    a[k + 1] = "4".into();
    let err = run_err(&a);
    assert!(err.contains("--mask 4"), "{err}");
}

#[test]
fn presets_resolve_to_the_paper_recipes() {
    let resolved = |preset: &str| -> serde_json::Value {
        let out = run_ok(&[
            "finetune".into(),
            "--init".into(),
            predictor().display().to_string(),
            "--slots".into(),
            "/nonexistent".into(),
            "--out".into(),
            "/nonexistent".into(),
            "--preset".into(),
            preset.into(),
            "--dry-run".into(),
        ]);
        serde_json::from_str(&out).unwrap()
    };
    let v6e = resolved("v6e");
    assert_eq!(v6e["loss"]["contrastive"], 0.1);
    assert_eq!(v6e["loss"]["margin"], 0.5);
    assert_eq!(v6e["loss"]["pred_loss"], "hmse");
    assert_eq!(
        (v6e["lr"].as_f64(), v6e["action_lr"].as_f64()),
        (Some(2e-4), Some(1e-3))
    );
    assert_eq!(
        (v6e["mask_k"].as_u64(), v6e["mask_mode"].as_str()),
        (Some(3), Some("random"))
    );
    assert_eq!(v6e["ema"], 0.996);
    let v6b = resolved("v6b");
    assert_eq!(
        (
            v6b["loss"]["contrastive"].as_f64(),
            v6b["action_lr"].as_f64()
        ),
        (Some(0.0), Some(2e-4))
    );
    // the ablation: v6b's recipe at v6e's action-encoder lr, without the contrastive term
    let ablation = resolved("v6b-lr5");
    assert_eq!(
        (
            ablation["loss"]["contrastive"].as_f64(),
            ablation["action_lr"].as_f64(),
            ablation["lr"].as_f64()
        ),
        (Some(0.0), Some(1e-3), Some(2e-4))
    );
    assert_eq!(resolved("v6d")["fac"], true);
    assert_eq!(resolved("v6f")["loss"]["inverse_dynamics"], 0.05);
    assert_eq!(resolved("oc-jepa")["mask_k"], 0);
}

#[test]
fn finetuned_checkpoint_reads_as_a_predictor_and_round_trips_to_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut a = base_args(&run);
    let i = a.iter().position(|s| s == "--steps").unwrap();
    a[i + 1] = "6".into();
    let i = a.iter().position(|s| s == "--eval-every").unwrap();
    a[i + 1] = "3".into();
    run_ok(&a);
    let ck = run.join("checkpoint.safetensors");
    let dev = Device::Cpu;
    let model = Cjepa::load(&ck, &dev).unwrap();
    let init = Cjepa::load(&predictor(), &dev).unwrap();
    let ema_file =
        libero_jepa::train::checkpoint::ema_view(&LjepaFile::open(&ck, &dev).unwrap()).unwrap();
    let ema = Cjepa::from_file(&ema_file, &dev).unwrap();
    let c = &model.cfg;
    let th = c.history;
    let g =
        |seed: u64, shape: &[usize]| libero_jepa::util::seeded_normal(seed, shape, &dev).unwrap();
    let inputs = [
        ("slots".to_string(), g(1, &[2, th, c.num_slots, c.slot_dim])),
        ("actions".to_string(), g(2, &[2, th, c.action_width()])),
        ("proprio".to_string(), g(3, &[2, th, c.proprio_dim])),
    ];
    let inp_path = dir.path().join("inputs.safetensors");
    libero_jepa::io::save_safetensors(&inp_path, &inputs, None).unwrap();
    let predict = |m: &Cjepa| {
        m.predict(&inputs[0].1, Some(&inputs[1].1), Some(&inputs[2].1))
            .unwrap()
    };
    let (ours, ours_ema, before) = (predict(&model), predict(&ema), predict(&init));
    assert!(
        max_abs_diff(&ours, &before) > 1e-4,
        "fine-tuning changed nothing: a weak test"
    );
    for (flag, want) in [(None, &ours), (Some("--ema"), &ours_ema)] {
        let sd = dir.path().join("model.pt");
        let pred = dir.path().join("torch_pred.safetensors");
        let mut cmd = Command::new(python());
        cmd.arg(root_path("export/import_finetuned.py"))
            .arg(&ck)
            .arg(&sd);
        if let Some(f) = flag {
            cmd.arg(f);
        }
        cmd.arg("--inverse-dynamics").arg(dir.path().join("inv.pt"));
        cmd.arg("--check").arg(&inp_path).arg(&pred);
        let o = cmd.output().unwrap();
        assert!(
            o.status.success(),
            "import_finetuned.py failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(String::from_utf8_lossy(&o.stdout).contains("strict load OK"));
        let theirs = load(&pred)["pred"].to_dtype(DType::F32).unwrap();
        let err = max_abs_diff(&theirs, want);
        assert!(err < 1e-4, "{flag:?}: PyTorch and Rust differ by {err}");
        assert!(dir.path().join("inv.pt").exists());
    }
}

/// Each step logs the fraction of the batch whose contrastive hinge is active: all of it when the
/// margin is far beyond any distance between predictions, none when the margin is tiny, and no
/// entry without the contrastive loss.
#[test]
fn the_fraction_of_active_hinges_is_logged_per_step() {
    let dir = tempfile::tempdir().unwrap();
    let active = |name: &str, extra: &[&str]| -> Vec<Option<f64>> {
        let out = dir.path().join(name);
        let mut a = base_args(&out);
        let i = a.iter().position(|s| s == "--steps").unwrap();
        a[i + 1] = "3".into();
        run_ok(&with(a, extra));
        std::fs::read_to_string(out.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["extra"]["contrast_active"]
                    .as_f64()
            })
            .collect()
    };
    assert_eq!(active("wide", &["--margin", "1e9"]), [Some(1.0); 3]);
    assert_eq!(active("tiny", &["--margin", "1e-9"]), [Some(0.0); 3]);
    assert_eq!(active("off", &["--contrastive", "0"]), [None; 3]);
}

/// `--eval-zero-mode normalised`: the evaluation's Zero condition feeds the mean action; the
/// choice is recorded in config.json (and left out when it is the default, raw).
#[test]
fn eval_zero_mode_is_an_option_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| -> (serde_json::Value, f64, f64) {
        let out = dir.path().join(name);
        let mut a = base_args(&out);
        let i = a.iter().position(|s| s == "--steps").unwrap();
        a[i + 1] = "3".into();
        run_ok(&with(a, extra));
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap())
                .unwrap();
        let first: serde_json::Value = serde_json::from_str(
            std::fs::read_to_string(out.join("eval.jsonl"))
                .unwrap()
                .lines()
                .next()
                .unwrap(),
        )
        .unwrap();
        let e = &first["extra"]["eval"];
        (
            cfg,
            e["gt_cos"].as_f64().unwrap(),
            e["zero_cos"].as_f64().unwrap(),
        )
    };
    let (ca, gt_a, zero_a) = run("raw", &[]);
    let (cb, gt_b, zero_b) = run("normalised", &["--eval-zero-mode", "normalised"]);
    assert!(
        ca["finetune"].get("eval_zero_mode").is_none(),
        "{}",
        ca["finetune"]
    );
    assert_eq!(cb["finetune"]["eval_zero_mode"], "normalised");
    assert_eq!(gt_a, gt_b);
    assert_ne!(zero_a, zero_b);
}

/// The paper's Figure 1 across methods: `report` takes run folders (every kept checkpoint, in
/// step order, named `<run>@<step>`), scores them on the report's trajectories and draws Δ against
/// step, one line per run, in figure1.png; a folder without checkpoints is refused.
#[test]
fn report_takes_run_folders_and_draws_figure1() {
    let dir = tempfile::tempdir().unwrap();
    let mut runs = vec![];
    for (name, preset) in [("v6b", "v6b"), ("v6e", "v6e")] {
        let out = dir.path().join(name);
        let mut a = base_args(&out);
        for (flag, value) in [
            ("--steps", "6"),
            ("--preset", preset),
            ("--eval-every", "3"),
        ] {
            let i = a.iter().position(|s| s == flag).unwrap();
            a[i + 1] = value.into();
        }
        run_ok(&with(a, &["--keep-every", "2"]));
        runs.push(out);
    }
    let rep = dir.path().join("report");
    let args: Vec<String> = [
        "report",
        "--slots",
        slots().to_str().unwrap(),
        "--predictor",
        runs[0].to_str().unwrap(),
        "--predictor",
        runs[1].to_str().unwrap(),
        "--horizons",
        "1,5",
        "--trajectories",
        "4",
        "--bootstrap",
        "50",
        "--no-progress",
        "--out",
        rep.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    run_ok(&args);
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    let cks: Vec<(String, String, u64)> = j["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["name"].as_str().unwrap().to_string(),
                c["run"].as_str().unwrap().to_string(),
                c["step"].as_u64().unwrap(),
            )
        })
        .collect();
    let want: Vec<(String, String, u64)> = ["v6b", "v6e"]
        .iter()
        .flat_map(|r| [2u64, 4, 6].map(|s| (format!("{r}@{s}"), r.to_string(), s)))
        .collect();
    assert_eq!(cks, want);
    assert!(std::fs::metadata(rep.join("figure1.png")).unwrap().len() > 1000);
    // the steps of two runs are not one axis: no single-line-per-horizon plot
    assert!(!rep.join("delta_vs_step.png").exists());
    // a folder without checkpoints
    let empty = dir.path().join("empty_run");
    std::fs::create_dir_all(&empty).unwrap();
    let mut bad = args.clone();
    bad[4] = empty.to_str().unwrap().into();
    let last = bad.len() - 1;
    bad[last] = dir.path().join("r2").to_str().unwrap().into();
    let err = run_err(&bad);
    assert!(
        err.contains(&empty.display().to_string()) && err.contains("no fine-tuning checkpoint"),
        "{err}"
    );
}

/// `--dtype bf16`: mixed-precision fine-tuning is recorded in the run's settings (and left out
/// for f32, so older runs resume), its losses stay close to f32's without being equal (the flag
/// reaches the products), and a resume with the other dtype is refused. Through candle's ops
/// (`LJEPA_KERNELS=candle`: the path a GPU takes) the bf16 run's first loss is near the kernels'
/// bf16 one and far from f32's: every product of that path is candle's bf16 matmul (its
/// predictor blocks once ran theirs in f32 there, and later f32 products of rounded inputs);
/// near, not equal, because that matmul rounds its outputs to bf16 and the kernels do not.
#[test]
fn bf16_fine_tuning_is_recorded_close_to_f32_and_not_mixed_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let losses_with =
        |name: &str, extra: &[&str], env: &[(&str, &str)]| -> (Vec<f64>, serde_json::Value) {
            let out = dir.path().join(name);
            let mut a = base_args(&out);
            let i = a.iter().position(|s| s == "--steps").unwrap();
            a[i + 1] = "4".into();
            let run = std::process::Command::new(ljepa_bin())
                .args(with(a, extra))
                .envs(env.iter().copied())
                .output()
                .unwrap();
            assert!(
                run.status.success(),
                "{name}: {}",
                String::from_utf8_lossy(&run.stderr)
            );
            let l = std::fs::read_to_string(out.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .map(|l| {
                    serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]["total"]
                        .as_f64()
                        .unwrap()
                })
                .collect();
            let cfg: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap())
                    .unwrap();
            (l, cfg)
        };
    let losses = |name: &str, extra: &[&str]| losses_with(name, extra, &[]);
    let (f32_losses, f32_cfg) = losses("f32", &[]);
    let (bf16_losses, bf16_cfg) = losses("bf16", &["--dtype", "bf16"]);
    let candle = [("LJEPA_KERNELS", "candle")];
    let (candle_losses, _) = losses_with("bf16_candle", &["--dtype", "bf16"], &candle);
    // the first step's loss is before any update: the same rounded inputs to every product
    // (measured: kernels 4.7e-5 relative from candle's bf16, f32 ten times as far)
    let (k, c, f) = (bf16_losses[0], candle_losses[0], f32_losses[0]);
    assert!(
        (k - c).abs() <= 2e-4 * k.abs() && (c - f).abs() > 4.0 * (k - c).abs(),
        "first loss: kernels bf16 {k}, candle's ops bf16 {c}, f32 {f}"
    );
    assert!(f32_cfg["finetune"].get("dtype").is_none(), "{f32_cfg}");
    assert_eq!(bf16_cfg["finetune"]["dtype"], "bf16", "{bf16_cfg}");
    assert_eq!(f32_losses.len(), bf16_losses.len());
    assert_ne!(
        f32_losses, bf16_losses,
        "bf16 equals f32: the flag did nothing"
    );
    for (a, b) in f32_losses.iter().zip(&bf16_losses) {
        assert!(
            (a - b).abs() <= 0.05 * a.abs(),
            "losses {a} (f32) and {b} (bf16)"
        );
    }
    // resuming the bf16 run in f32 changes a setting: refused, naming it
    let mut a = base_args(&dir.path().join("bf16"));
    let i = a.iter().position(|s| s == "--steps").unwrap();
    a[i + 1] = "6".into();
    let err = run_err(&with(a, &["--resume"]));
    assert!(err.contains("dtype"), "{err}");
}
