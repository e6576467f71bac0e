//! The training RNG (derangements, masks, save/restore), EMA, metrics JSONL and training
//! checkpoints.

mod common;

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};
use libero_jepa::formats::{kind, TRAIN_META_VERSION};
use libero_jepa::io::LjepaFile;
use libero_jepa::train::checkpoint::{self as tck, LoopSettings, TrainCheckpoint, TrainMeta};
use libero_jepa::train::ema::Ema;
use libero_jepa::train::metrics::{MetricsWriter, StepRecord};
use libero_jepa::train::optim::{OptimMeta, ParamGroup};
use libero_jepa::train::rng::{epoch_batch, TrainRng};
use libero_jepa::train::schedule::{Schedule, ScheduleKind};
use libero_jepa::train::trainer::{StepCtx, StepLoss, Trainer, TrainerConfig};
use rand::RngCore;

fn v32(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    v32(t).iter().map(|x| x.to_bits()).collect()
}

#[test]
fn derangements_have_no_fixed_points() {
    for b in 2..=12usize {
        for seed in 0..200u64 {
            let mut r = TrainRng::from_seed(seed);
            let d = r.derangement(b).unwrap();
            let mut sorted = d.clone();
            sorted.sort();
            assert_eq!(
                sorted,
                (0..b).collect::<Vec<_>>(),
                "not a permutation: {d:?}"
            );
            assert!(
                d.iter().enumerate().all(|(i, &j)| i != j),
                "fixed point in {d:?}"
            );
        }
    }
    assert_eq!(TrainRng::from_seed(0).derangement(2).unwrap(), vec![1, 0]);
    for b in [0, 1] {
        let e = TrainRng::from_seed(0)
            .derangement(b)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 2"), "{e}");
    }
}

#[test]
fn derangements_of_four_are_uniform() {
    // 9 derangements of 4; 9000 draws, 1000 expected each. Sattolo's algorithm (single cycles
    // only) would never give the 3 double swaps such as [1,0,3,2], so it fails the count and
    // the chi-square; a uniform sampler gives chi² ~ 8 ± 4 (8 degrees of freedom), and 30 is
    // exceeded with probability ~2e-4 — with this fixed seed the outcome is fixed anyway.
    let mut r = TrainRng::from_seed(2024);
    let mut counts: BTreeMap<Vec<usize>, u32> = BTreeMap::new();
    let n = 9000;
    for _ in 0..n {
        *counts.entry(r.derangement(4).unwrap()).or_default() += 1;
    }
    assert_eq!(counts.len(), 9, "derangements seen: {counts:?}");
    assert!(
        counts.contains_key(&vec![1, 0, 3, 2]),
        "no double swap drawn"
    );
    let expect = n as f64 / 9.0;
    let chi2: f64 = counts
        .values()
        .map(|&c| (c as f64 - expect).powi(2) / expect)
        .sum();
    eprintln!(
        "derangements of 4: counts {:?}, chi² {chi2:.2}",
        counts.values().collect::<Vec<_>>()
    );
    assert!(chi2 < 30.0, "chi² {chi2:.1}: {counts:?}");
}

#[test]
fn rng_is_deterministic_and_restores_mid_stream() {
    let mut a = TrainRng::from_seed(7);
    let mut b = TrainRng::from_seed(7);
    assert_eq!(a.permutation(20), b.permutation(20));
    assert_ne!(
        TrainRng::from_seed(8).permutation(20),
        TrainRng::from_seed(7).permutation(20)
    );
    // Leave the generator in the middle of a buffered block (odd number of u32 words).
    for _ in 0..13 {
        a.inner().next_u32();
    }
    let state = a.state();
    let json = serde_json::to_string(&state).unwrap();
    let mut c = TrainRng::from_state(&serde_json::from_str(&json).unwrap()).unwrap();
    assert_eq!(c.state(), state);
    let dev = Device::Cpu;
    assert_eq!(a.inner().next_u64(), c.inner().next_u64());
    assert_eq!(a.derangement(9).unwrap(), c.derangement(9).unwrap());
    assert_eq!(
        bits(&a.normal(&[33], &dev).unwrap()),
        bits(&c.normal(&[33], &dev).unwrap())
    );
    assert_eq!(
        bits(&a.dropout_mask(&[5, 7], 0.3, &dev).unwrap()),
        bits(&c.dropout_mask(&[5, 7], 0.3, &dev).unwrap())
    );
    // A different stream of the same seed is a different sequence.
    assert_ne!(
        TrainRng::for_stream(7, 1).permutation(20),
        TrainRng::for_stream(7, 2).permutation(20)
    );
    let mut bad = state.clone();
    bad.algorithm = "pcg".into();
    assert!(TrainRng::from_state(&bad).is_err());
    let mut bad = state;
    bad.seed = "zz".repeat(32);
    assert!(TrainRng::from_state(&bad)
        .unwrap_err()
        .to_string()
        .contains("not hex"));
}

#[test]
fn dropout_masks_follow_torch_semantics() {
    let dev = Device::Cpu;
    let mut r = TrainRng::from_seed(3);
    let m = v32(&r.dropout_mask(&[100, 100], 0.25, &dev).unwrap());
    let kept = m.iter().filter(|&&x| x != 0.0).count();
    assert!(
        m.iter().all(|&x| x == 0.0 || x == 1.0 / 0.75),
        "values other than 0 and 1/(1-p)"
    );
    // 10000 Bernoulli(0.75): sd 0.43%, so ±2% is > 4 sd (and the seed is fixed).
    assert!((kept as f64 / 1e4 - 0.75).abs() < 0.02, "kept {kept}/10000");
    assert!(v32(&r.dropout_mask(&[50], 0.0, &dev).unwrap())
        .iter()
        .all(|&x| x == 1.0));
    assert!(v32(&r.dropout_mask(&[50], 1.0, &dev).unwrap())
        .iter()
        .all(|&x| x == 0.0));
    assert!(r.dropout_mask(&[5], 1.5, &dev).is_err());
    let x = Tensor::ones((4, 4), DType::F32, &dev).unwrap();
    let before = r.state();
    assert_eq!(v32(&r.dropout(&x, 0.5, false).unwrap()), v32(&x));
    assert_eq!(r.state(), before, "eval dropout must not draw");
    let y = v32(&r.dropout(&x, 0.5, true).unwrap());
    assert!(y.iter().all(|&v| v == 0.0 || v == 2.0) && y.contains(&0.0) && y.contains(&2.0));
}

#[test]
fn subsets_normals_and_epoch_batches() {
    let dev = Device::Cpu;
    let mut r = TrainRng::from_seed(11);
    // Every element of 0..6 is chosen by a 2-subset with probability 1/3.
    let mut freq = [0u32; 6];
    for _ in 0..6000 {
        let s = r.subset(6, 2).unwrap();
        assert!(s.len() == 2 && s[0] < s[1] && s[1] < 6, "{s:?}");
        for i in s {
            freq[i] += 1;
        }
    }
    assert!(freq.iter().all(|&f| (1850..=2150).contains(&f)), "{freq:?}");
    assert!(r.subset(3, 4).is_err());
    let (sets, mask) = r.subset_mask(5, 7, 3, &dev).unwrap();
    assert_eq!(mask.dims(), &[5, 7]);
    let rows: Vec<Vec<f32>> = mask.to_vec2().unwrap();
    for (s, row) in sets.iter().zip(&rows) {
        assert_eq!(row.iter().sum::<f32>(), 3.0);
        assert!(s.iter().all(|&i| row[i] == 1.0));
    }
    let z = v32(&r.normal(&[20000], &dev).unwrap());
    let mean = z.iter().map(|&x| x as f64).sum::<f64>() / z.len() as f64;
    let var = z.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / z.len() as f64;
    assert!(
        mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
        "mean {mean}, var {var}"
    );
    let u = v32(&r.uniform(&[1000], -2.0, 3.0, &dev).unwrap());
    assert!(u.iter().all(|&x| (-2.0..3.0).contains(&x)));
    // Batches of one epoch (10 samples, batch 3, drop_last: 3 batches) are disjoint; the next
    // epoch reshuffles; the same (seed, step) always gives the same batch.
    let ep0: Vec<Vec<usize>> = (0..3).map(|s| epoch_batch(5, s, 10, 3).unwrap()).collect();
    let mut all: Vec<usize> = ep0.concat();
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 9);
    assert_eq!(epoch_batch(5, 1, 10, 3).unwrap(), ep0[1]);
    let ep1: Vec<Vec<usize>> = (3..6).map(|s| epoch_batch(5, s, 10, 3).unwrap()).collect();
    assert_ne!(ep0, ep1);
    assert!(epoch_batch(5, 0, 2, 3).is_err());
}

#[test]
fn ema_follows_the_formula_and_round_trips() {
    let dev = Device::Cpu;
    let w = Var::from_tensor(&Tensor::new(&[1f32, -2.0, 0.5], &dev).unwrap()).unwrap();
    let vars: BTreeMap<String, Var> = [("w".to_string(), w.clone())].into();
    let mut ema = Ema::new(0.9, &vars, &["w".to_string()]).unwrap();
    let mut want = [1f64, -2.0, 0.5];
    for k in 1..=5 {
        let live = [k as f64, -(k as f64) * 0.5, 0.25 * k as f64];
        w.set(&Tensor::new(&live.map(|x| x as f32), &dev).unwrap())
            .unwrap();
        ema.update(&vars).unwrap();
        for (e, l) in want.iter_mut().zip(live) {
            *e = 0.9 * *e + 0.1 * l;
        }
    }
    let got = v32(&ema.tensors()["w"]);
    for (g, w) in got.iter().zip(want) {
        assert!(
            (*g as f64 - w).abs() < 1e-6 * w.abs().max(1.0),
            "{got:?} vs {want:?}"
        );
    }
    let exported: HashMap<String, Tensor> = ema.export().into_iter().collect();
    assert!(exported.contains_key("ema.w"));
    let mut other = Ema::new(0.9, &vars, &["w".to_string()]).unwrap();
    other.import(&exported, &ema.meta(), "ck").unwrap();
    assert_eq!(bits(&other.tensors()["w"]), bits(&ema.tensors()["w"]));
    let e = other
        .import(&HashMap::new(), &ema.meta(), "ck.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ck.safetensors") && e.contains("`ema.w` is missing"),
        "{e}"
    );
    assert!(Ema::new(1.5, &vars, &[]).is_err());
    assert!(Ema::new(0.9, &vars, &["nope".into()]).is_err());
}

fn record(step: u64) -> StepRecord {
    StepRecord {
        step,
        loss: [
            ("total".into(), 1.0 / step as f64),
            ("pred".into(), 0.1 * step as f64),
        ]
        .into(),
        lr: [("predictor".into(), 2e-4)].into(),
        grad_norm: Some(step as f64 * 0.3),
        extra: BTreeMap::new(),
    }
}

#[test]
fn metrics_resume_cuts_back_to_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.jsonl");
    let mut w = MetricsWriter::create(&path).unwrap();
    for s in 1..=5 {
        w.write(&record(s)).unwrap();
    }
    drop(w);
    let full = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = full.lines().collect();
    assert_eq!(lines.len(), 5);
    let parsed: StepRecord = serde_json::from_str(lines[2]).unwrap();
    assert_eq!(parsed, record(3));
    // A killed run wrote steps 1..5 and a torn 6th line; the checkpoint was at step 3.
    std::fs::write(&path, format!("{full}{{\"step\":6,\"lo")).unwrap();
    let mut w = MetricsWriter::resume(&path, 3).unwrap();
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        lines[..3].join("\n") + "\n"
    );
    for s in 4..=5 {
        w.write(&record(s)).unwrap();
    }
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        full,
        "resumed file differs from the uninterrupted one"
    );
    // A torn line at the end is dropped even when the resume step is past it.
    std::fs::write(&path, format!("{full}{{\"step\":6,\"lo")).unwrap();
    MetricsWriter::resume(&path, 9).unwrap();
    assert_eq!(std::fs::read_to_string(&path).unwrap(), full);
    // A broken line in the middle is not a torn write: refuse, naming file and line.
    std::fs::write(&path, format!("{}\ngarbage\n{}\n", lines[0], lines[1])).unwrap();
    let e = MetricsWriter::resume(&path, 2).err().unwrap().to_string();
    assert!(e.contains("metrics.jsonl") && e.contains("line 2"), "{e}");
}

fn sample_checkpoint() -> TrainCheckpoint {
    let dev = Device::Cpu;
    let mut r = TrainRng::from_seed(1);
    let w = r.normal(&[3, 4], &dev).unwrap();
    let b = r.normal(&[4], &dev).unwrap();
    let weights: BTreeMap<String, Tensor> = [
        ("blocks.0.weight".to_string(), w.clone()),
        ("blocks.0.bias".to_string(), b.clone()),
    ]
    .into();
    let ema = [("blocks.0.weight".to_string(), (&w * 0.5).unwrap())].into();
    let optim = [
        (
            "optim.predictor.blocks.0.weight.exp_avg".to_string(),
            r.normal(&[3, 4], &dev).unwrap(),
        ),
        (
            "optim.predictor.blocks.0.weight.exp_avg_sq".to_string(),
            r.uniform(&[3, 4], 0.0, 1.0, &dev).unwrap(),
        ),
    ]
    .into();
    TrainCheckpoint {
        kind: kind::CJEPA_PREDICTOR.to_string(),
        config: serde_json::json!({"dim": 4, "depth": 1}),
        source: Some(serde_json::json!({"init": "x.safetensors"})),
        weights,
        ema,
        optim,
        meta: TrainMeta {
            version: TRAIN_META_VERSION,
            step: 7,
            total_steps: 10,
            seed: 42,
            rng: [("train".to_string(), r.state())].into(),
            optim: OptimMeta {
                groups: vec![ParamGroup::new(
                    "predictor",
                    1e-4,
                    vec!["blocks.0.weight".into(), "blocks.0.bias".into()],
                )],
                // The bias never had a gradient: no state, no tensors.
                steps: [("blocks.0.weight".to_string(), 7)].into(),
            },
            ema: Some(libero_jepa::train::ema::EmaMeta {
                decay: 0.996,
                names: vec!["blocks.0.weight".into()],
            }),
            data_stats: serde_json::json!({"action_mean": [0.1, -0.2]}),
            inputs: [("data".to_string(), "ab".repeat(32))].into(),
            train_config: serde_json::json!({"lr": 2e-4}),
            loop_settings: LoopSettings {
                schedule: Schedule::new(ScheduleKind::Cosine, 10, 2).unwrap(),
                clip: Some(1.0),
                base_lr: [("predictor".to_string(), 2e-4)].into(),
            },
        },
    }
}

#[test]
fn training_checkpoint_round_trips_bit_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    let ck = sample_checkpoint();
    tck::write(&path, &ck).unwrap();
    let back = tck::read(&path, kind::CJEPA_PREDICTOR, &Device::Cpu).unwrap();
    assert_eq!(back.meta, ck.meta);
    assert_eq!(
        (back.kind.as_str(), &back.config, &back.source),
        (ck.kind.as_str(), &ck.config, &ck.source)
    );
    for (a, b) in [(&back.weights, &ck.weights), (&back.ema, &ck.ema)] {
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
        for (n, t) in a {
            assert_eq!(bits(t), bits(&b[n]), "`{n}`");
        }
    }
    assert_eq!(back.optim.len(), 2);
    for (n, t) in &back.optim {
        assert_eq!(bits(t), bits(&ck.optim[n]), "`{n}`");
    }
    // The file is a predictor export as far as predict/rollout/report are concerned.
    let f = LjepaFile::open_kind(&path, kind::CJEPA_PREDICTOR, &Device::Cpu).unwrap();
    assert_eq!(f.config, ck.config);
    assert!(
        f.tensors.contains_key("blocks.0.weight") && f.tensors.contains_key("ema.blocks.0.weight")
    );
    // Evaluating the EMA: its weights under the live names, the rest (the bias, outside the
    // EMA) as they are; moments dropped.
    let e = tck::ema_view(&f).unwrap();
    let mut names: Vec<&String> = e.tensors.keys().collect();
    names.sort();
    assert_eq!(names, ["blocks.0.bias", "blocks.0.weight"]);
    assert_eq!(
        bits(&e.tensors["blocks.0.weight"]),
        bits(&ck.ema["blocks.0.weight"])
    );
    assert_eq!(
        bits(&e.tensors["blocks.0.bias"]),
        bits(&ck.weights["blocks.0.bias"])
    );
    let mut no_ema = ck.clone();
    no_ema.ema.clear();
    no_ema.meta.ema = None;
    tck::write(&path, &no_ema).unwrap();
    let f = LjepaFile::open(&path, &Device::Cpu).unwrap();
    assert!(tck::ema_view(&f)
        .err()
        .unwrap()
        .to_string()
        .contains("holds no EMA"));
}

// the f64 digits of an f32 value, as training state holds it
#[allow(clippy::excessive_precision)]
#[test]
fn training_state_floats_survive_the_json_metadata_exactly() {
    // Group settings come back from the checkpoint's JSON, so a 1-ulp parse error would break
    // bit-exact resumes; serde_json needs `float_roundtrip` for that.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    let mut ck = sample_checkpoint();
    let awkward = [
        0.1 + 0.2,
        1.0 / 3.0,
        #[allow(clippy::excessive_precision)] // an f32 whose f64 widening has many digits
        {
            0.2496191114187241f32 as f64
        },
        2e-4 * 0.999f64.powi(7),
        f64::MIN_POSITIVE,
    ];
    ck.meta.optim.groups[0].lr = awkward[0];
    ck.meta.optim.groups[0].betas = (awkward[1], awkward[3]);
    ck.meta.data_stats = serde_json::json!({ "v": awkward });
    tck::write(&path, &ck).unwrap();
    let back = tck::read(&path, kind::CJEPA_PREDICTOR, &Device::Cpu).unwrap();
    let g = &back.meta.optim.groups[0];
    assert_eq!(
        (g.lr.to_bits(), g.betas.0.to_bits(), g.betas.1.to_bits()),
        (
            awkward[0].to_bits(),
            awkward[1].to_bits(),
            awkward[3].to_bits()
        )
    );
    let v: Vec<u64> = back.meta.data_stats["v"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap().to_bits())
        .collect();
    assert_eq!(v, awkward.map(f64::to_bits).to_vec());
}

#[test]
fn bad_training_checkpoints_are_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    let p = path.display().to_string();
    let dev = Device::Cpu;
    let read_err = |ck: &TrainCheckpoint, kind: &str| {
        tck::write(&path, ck).unwrap();
        tck::read(&path, kind, &dev).unwrap_err().to_string()
    };
    let mut ck = sample_checkpoint();
    ck.ema.clear();
    let e = read_err(&ck, kind::CJEPA_PREDICTOR);
    assert!(
        e.contains(&p) && e.contains("`ema.blocks.0.weight` is missing"),
        "{e}"
    );

    let mut ck = sample_checkpoint();
    ck.optim
        .remove("optim.predictor.blocks.0.weight.exp_avg_sq");
    let e = read_err(&ck, kind::CJEPA_PREDICTOR);
    assert!(
        e.contains(&p) && e.contains("exp_avg_sq` is missing"),
        "{e}"
    );

    let mut ck = sample_checkpoint();
    ck.optim.insert(
        "optim.predictor.blocks.0.weight.exp_avg".into(),
        Tensor::zeros(5, DType::F32, &dev).unwrap(),
    );
    let e = read_err(&ck, kind::CJEPA_PREDICTOR);
    assert!(e.contains(&p) && e.contains("shape"), "{e}");

    let mut ck = sample_checkpoint();
    ck.weights.remove("blocks.0.bias");
    let e = read_err(&ck, kind::CJEPA_PREDICTOR);
    assert!(
        e.contains(&p) && e.contains("weight `blocks.0.bias` is missing"),
        "{e}"
    );

    let e = read_err(&sample_checkpoint(), kind::VIDEOSAUR_ENCODER);
    assert!(e.contains(&p) && e.contains("videosaur_encoder"), "{e}");

    // An exported model (no training state) and a truncated file.
    let ck = sample_checkpoint();
    let t: Vec<(String, Tensor)> = ck.weights.clone().into_iter().collect();
    let meta = [
        ("ljepa.kind".to_string(), kind::CJEPA_PREDICTOR.to_string()),
        ("ljepa.format_version".to_string(), "1".to_string()),
        ("ljepa.config".to_string(), "{}".to_string()),
    ];
    libero_jepa::io::save_safetensors(&path, &t, Some(meta.into_iter().collect())).unwrap();
    let e = tck::read(&path, kind::CJEPA_PREDICTOR, &dev)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&p) && e.contains("not a training checkpoint"),
        "{e}"
    );
    tck::write(&path, &sample_checkpoint()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let e = tck::read(&path, kind::CJEPA_PREDICTOR, &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&p) && e.contains("truncated"), "{e}");

    let mut ck = sample_checkpoint();
    ck.weights
        .insert("ema.x".into(), Tensor::zeros(1, DType::F32, &dev).unwrap());
    assert!(tck::write(&path, &ck)
        .unwrap_err()
        .to_string()
        .contains("reserved"));
}

fn tiny_trainer(
    dir: &std::path::Path,
    clip: Option<f64>,
    resume: bool,
) -> libero_jepa::error::Result<Trainer> {
    let dev = Device::Cpu;
    let vars: BTreeMap<String, Var> = [
        (
            "w".to_string(),
            Var::from_tensor(&TrainRng::from_seed(0).normal(&[4], &dev)?)?,
        ),
        // In no group: frozen, but saved and restored with the weights.
        (
            "frozen".to_string(),
            Var::from_tensor(&Tensor::ones(2, DType::F32, &dev)?)?,
        ),
    ]
    .into();
    let cfg = TrainerConfig {
        run_dir: dir.to_path_buf(),
        total_steps: 4,
        seed: 1,
        schedule: Schedule::new(ScheduleKind::Cosine, 4, 1)?,
        clip,
        ema: Some((0.9, vec!["w".into()])),
        ckpt_every: 2,
        keep_every: 0,
        kind: "toy".into(),
        model_config: serde_json::json!({}),
        source: None,
        train_config: serde_json::json!({"same": true}),
        data_stats: serde_json::json!(null),
        inputs: BTreeMap::new(),
        resume,
    };
    Trainer::new(cfg, vars, vec![ParamGroup::new("g", 0.1, vec!["w".into()])])
}

fn tiny_loss(ctx: &mut StepCtx) -> libero_jepa::error::Result<StepLoss> {
    let noise = ctx.rng.normal(&[4], &Device::Cpu)?;
    let total = ctx.vars["w"]
        .as_tensor()
        .broadcast_mul(&noise)?
        .sqr()?
        .sum_all()?;
    Ok(StepLoss {
        total,
        terms: vec![],
        extra: BTreeMap::new(),
    })
}

#[test]
fn trainer_checks_its_own_settings_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = tiny_trainer(dir.path(), Some(1.0), false).unwrap();
    t.run(tiny_loss, |s| {
        if s == 2 {
            Err(libero_jepa::Error::invalid("stop"))
        } else {
            Ok(())
        }
    })
    .unwrap_err();
    assert_eq!(t.step(), 2);
    let frozen_before = v32(t.vars()["frozen"].as_tensor());
    // Same caller options but another clip: the loop's own record refuses it.
    let e = tiny_trainer(dir.path(), None, true)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("checkpoint.safetensors") && e.contains("schedule, clipping"),
        "{e}"
    );
    let mut t = tiny_trainer(dir.path(), Some(1.0), true).unwrap();
    assert_eq!(t.step(), 2);
    t.run(tiny_loss, |_| Ok(())).unwrap();
    assert_eq!(t.step(), 4);
    assert_eq!(
        v32(t.vars()["frozen"].as_tensor()),
        frozen_before,
        "a var in no group moved"
    );
    assert_eq!(t.optimizer().param_state("w").unwrap().step, 4);
    assert!(t.optimizer().param_state("frozen").is_none());
}

/// w · 1e20: finite loss, gradient 1e20 per element, whose square overflows f32.
fn overflowing_loss(ctx: &mut StepCtx) -> libero_jepa::error::Result<StepLoss> {
    let total = (ctx.vars["w"].as_tensor().sum_all()? * 1e20)?;
    Ok(StepLoss {
        total,
        terms: vec![],
        extra: BTreeMap::new(),
    })
}

#[test]
fn a_gradient_past_adamw_float32_range_stops_the_run_before_its_update() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = tiny_trainer(dir.path(), None, false).unwrap();
    let before = v32(t.vars()["w"].as_tensor());
    let e = t.run(overflowing_loss, |_| Ok(())).unwrap_err().to_string();
    assert!(
        e.contains("step 1") && e.contains("diverging") && e.contains("--clip"),
        "{e}"
    );
    assert_eq!(t.step(), 0);
    assert_eq!(
        v32(t.vars()["w"].as_tensor()),
        before,
        "the update was applied"
    );
}
