//! Rollout engine against the float64 PyTorch reference rollout (tests/reference/cjepa_ref.py `rollout`,
//! scipy matching), action conditions, persistence, and the engine's input checks.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::eval::rollout::{
    condition_actions, persistence, required_action_rows, rollout, ActionCondition, ActionStats,
    Actions, RolloutOptions, ZeroMode,
};
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::train::rng::derangement;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const STEPS: usize = 5;

fn f64_map(m: HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    m.into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::F64).unwrap()))
        .collect()
}

fn max_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let d = (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap();
    d.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
        .into_iter()
        .fold(0.0, f64::max)
}

fn check(size: &str, name: &str, dtype: DType, tol: f64) {
    let dir = fixture_dir(size, "predictor").join(name);
    let model =
        Cjepa::load_with_dtype(&dir.join("predictor.safetensors"), &Device::Cpu, dtype).unwrap();
    let cast = |m: HashMap<String, Tensor>| -> HashMap<String, Tensor> {
        m.into_iter()
            .map(|(k, v)| (k, v.to_dtype(dtype).unwrap()))
            .collect()
    };
    let inputs = cast(load(&dir.join("rollout_inputs.safetensors")));
    let expected = f64_map(load(&dir.join("rollout_expected.safetensors")));
    let th = inputs["slots"].dim(1).unwrap();
    let tp = model.cfg.num_preds;
    let cases = [
        ("s1_on", th, 1, true),
        ("sP_on", th, tp, true),
        ("s1_off", th, 1, false),
        ("short_s1_on", th.min(2), 1, true),
    ];
    for (case, h, stride, reorder) in cases {
        let narrow = |t: &Tensor| t.narrow(1, th - h, t.dim(1).unwrap() - (th - h)).unwrap();
        let slots = narrow(&inputs["slots"]);
        let actions = inputs.get("actions").map(narrow);
        let proprio = inputs.get("proprio").map(narrow);
        let opts = RolloutOptions {
            steps: STEPS,
            stride,
            reorder,
        };
        let out = rollout(
            &model,
            &slots,
            actions.as_ref().map(Actions::Raw),
            proprio.as_ref(),
            &opts,
        )
        .unwrap();
        let err = max_err(&out.tokens, &expected[case]);
        eprintln!("{size} {dtype:?} {name:10} {case:12} max abs err {err:.3e}");
        assert!(
            err <= tol,
            "{size} {dtype:?} {name} {case}: rollout differs from PyTorch by {err:e} (> {tol:e})"
        );
        let n = model.cfg.num_slots;
        assert_eq!(out.slots.dims(), &[2, STEPS, n, model.cfg.slot_dim]);
        // with pre-encoded actions the result is the same
        if let Some(a) = &actions {
            let enc = model.encode_actions_inference(a).unwrap();
            let again = rollout(
                &model,
                &slots,
                Some(Actions::Encoded(&enc)),
                proprio.as_ref(),
                &opts,
            )
            .unwrap();
            assert!(
                max_err(&again.tokens, &out.tokens) == 0.0,
                "encoded and raw actions disagree"
            );
        }
    }
}

#[test]
fn tiny_rollouts_match_pytorch() {
    for name in ["pusht", "clevrer", "libero", "libero_fac"] {
        check("tiny", name, DType::F64, 1e-9);
        check("tiny", name, DType::F32, 1e-4);
    }
}

#[test]
fn full_size_libero_rollouts_match_pytorch() {
    for name in ["libero", "libero_fac"] {
        check("full", name, DType::F64, 1e-9);
    }
}

fn tiny_model(name: &str) -> (Cjepa, HashMap<String, Tensor>) {
    let dir = fixture_dir("tiny", "predictor").join(name);
    (
        Cjepa::load(&dir.join("predictor.safetensors"), &Device::Cpu).unwrap(),
        load(&dir.join("rollout_inputs.safetensors")),
    )
}

/// k ≤ T_p without reordering is exactly one predictor call.
#[test]
fn short_rollout_is_one_inference_call() {
    let (model, inp) = tiny_model("libero");
    let th = inp["slots"].dim(1).unwrap();
    let opts = RolloutOptions {
        steps: model.cfg.num_preds,
        stride: model.cfg.num_preds,
        reorder: false,
    };
    let out = rollout(
        &model,
        &inp["slots"],
        Some(Actions::Raw(&inp["actions"])),
        inp.get("proprio"),
        &opts,
    )
    .unwrap();
    let direct = model
        .predict(
            &inp["slots"],
            Some(&inp["actions"].narrow(1, 0, th).unwrap()),
            inp.get("proprio"),
        )
        .unwrap();
    // equal up to GEMM blocking (the actions are encoded over a different number of rows)
    let err = max_err(&out.tokens, &direct);
    assert!(
        err < 1e-5,
        "rollout of k = T_p differs from one predict call by {err}"
    );
}

#[test]
fn rollout_rejects_bad_inputs() {
    let (model, inp) = tiny_model("libero");
    let th = inp["slots"].dim(1).unwrap();
    let opts = RolloutOptions {
        steps: STEPS,
        stride: 1,
        reorder: true,
    };
    let need = required_action_rows(&model, th, &opts);
    assert_eq!(need, th + STEPS - 1);
    let short = inp["actions"].narrow(1, 0, need - 1).unwrap();
    let e = rollout(
        &model,
        &inp["slots"],
        Some(Actions::Raw(&short)),
        inp.get("proprio"),
        &opts,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains(&format!("needs {need}")), "{e:#}");
    let e = rollout(&model, &inp["slots"], None, inp.get("proprio"), &opts).unwrap_err();
    assert!(format!("{e:#}").contains("needs actions"), "{e:#}");
    let bad = RolloutOptions {
        stride: model.cfg.num_preds + 1,
        ..opts.clone()
    };
    let e = rollout(
        &model,
        &inp["slots"],
        Some(Actions::Raw(&inp["actions"])),
        inp.get("proprio"),
        &bad,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("stride"), "{e:#}");
    let wide = Tensor::zeros(
        (2, th, model.cfg.num_slots, model.cfg.slot_dim + 1),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let e = rollout(
        &model,
        &wide,
        Some(Actions::Raw(&inp["actions"])),
        inp.get("proprio"),
        &opts,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("slot_dim"), "{e:#}");
    let (fac, finp) = tiny_model("libero_fac");
    let need_fac = required_action_rows(&fac, th, &opts);
    assert_eq!(need_fac, th + STEPS - 1 + fac.cfg.num_preds);
    let short = finp["actions"].narrow(1, 0, need_fac - 1).unwrap();
    let e = rollout(
        &fac,
        &finp["slots"],
        Some(Actions::Raw(&short)),
        None,
        &opts,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("FAC"), "{e:#}");
}

#[test]
fn persistence_repeats_the_last_frame() {
    let x = libero_jepa::util::seeded_normal(1, &[3, 4, 5, 6], &Device::Cpu).unwrap();
    let p = persistence(&x, 7).unwrap();
    assert_eq!(p.dims(), &[3, 7, 5, 6]);
    for k in 0..7 {
        assert_eq!(
            max_err(&p.narrow(1, k, 1).unwrap(), &x.narrow(1, 3, 1).unwrap()),
            0.0
        );
    }
}

#[test]
fn action_conditions() {
    let dev = Device::Cpu;
    let (b, k, dim, block) = (4, 6, 7, 2);
    let a = dim * block;
    let stats = ActionStats {
        mean: (0..a).map(|i| 0.1 * i as f32).collect(),
        std: (0..a).map(|i| 0.5 + 0.05 * i as f32).collect(),
    };
    let gt = libero_jepa::util::seeded_normal(9, &[b, k, a], &dev).unwrap();
    let from = 2;
    let head = |t: &Tensor| t.narrow(1, 0, from).unwrap();
    let tail = |t: &Tensor| t.narrow(1, from, k - from).unwrap();
    let raw = |t: &Tensor| -> Vec<f32> {
        let m = Tensor::new(stats.mean.as_slice(), &dev).unwrap();
        let s = Tensor::new(stats.std.as_slice(), &dev).unwrap();
        tail(t)
            .broadcast_mul(&s)
            .unwrap()
            .broadcast_add(&m)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    // gt is unchanged
    let g = condition_actions(&gt, ActionCondition::Gt, from, &stats, dim, Some(6)).unwrap();
    assert_eq!(max_err(&g, &gt), 0.0);
    // zero: raw zeros from `from` on, GT before
    let z = condition_actions(
        &gt,
        ActionCondition::Zero(ZeroMode::Raw),
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert_eq!(max_err(&head(&z), &head(&gt)), 0.0);
    assert!(
        raw(&z).iter().all(|x| x.abs() < 1e-5),
        "zero condition is not raw zero"
    );
    // zero in normalised space: the rows the model sees are 0 (the mean action), GT before
    let zn = condition_actions(
        &gt,
        ActionCondition::Zero(ZeroMode::Normalised),
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert_eq!(max_err(&head(&zn), &head(&gt)), 0.0);
    let zn_tail = tail(&zn);
    assert_eq!(max_err(&zn_tail, &zn_tail.zeros_like().unwrap()), 0.0);
    assert!(max_err(&zn, &z) > 0.1, "the two zero modes must differ");
    // random: raw in [-1, 1], gripper exactly ±1, reproducible, different per seed
    let r = condition_actions(
        &gt,
        ActionCondition::Random { seed: 5 },
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert_eq!(max_err(&head(&r), &head(&gt)), 0.0);
    let rv = raw(&r);
    for (i, x) in rv.iter().enumerate() {
        if i % a % dim == 6 {
            assert!((x.abs() - 1.0).abs() < 1e-5, "gripper value {x} is not ±1");
        } else {
            assert!(
                x.abs() <= 1.0 + 1e-5,
                "random raw action {x} outside [-1, 1]"
            );
        }
    }
    let r2 = condition_actions(
        &gt,
        ActionCondition::Random { seed: 5 },
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert_eq!(max_err(&r, &r2), 0.0);
    let r3 = condition_actions(
        &gt,
        ActionCondition::Random { seed: 6 },
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert!(max_err(&r, &r3) > 0.1);
    // shuffled: every trajectory gets another trajectory's actions from `from` on
    let s = condition_actions(
        &gt,
        ActionCondition::Shuffled { seed: 1 },
        from,
        &stats,
        dim,
        Some(6),
    )
    .unwrap();
    assert_eq!(max_err(&head(&s), &head(&gt)), 0.0);
    for i in 0..b {
        let mine = tail(&s).get(i).unwrap();
        let matches: Vec<usize> = (0..b)
            .filter(|&j| max_err(&mine, &tail(&gt).get(j).unwrap()) == 0.0)
            .collect();
        assert_eq!(
            matches.len(),
            1,
            "trajectory {i}: shuffled rows match {matches:?}"
        );
        assert_ne!(matches[0], i, "trajectory {i} kept its own actions");
    }
    // bad statistics are refused
    let bad = ActionStats {
        mean: stats.mean.clone(),
        std: vec![0.0; a],
    };
    assert!(condition_actions(
        &gt,
        ActionCondition::Zero(ZeroMode::Raw),
        from,
        &bad,
        dim,
        Some(6)
    )
    .is_err());
    let one = gt.narrow(0, 0, 1).unwrap();
    assert!(condition_actions(
        &one,
        ActionCondition::Shuffled { seed: 0 },
        from,
        &stats,
        dim,
        None
    )
    .is_err());
}

/// The shuffled condition's partners: a derangement uniform over all of them, not only the
/// single cycles (Sattolo's algorithm, which the evaluation used before it shared the
/// training's sampler, never swaps two trajectories: of 4, it never gives [1, 0, 3, 2]).
#[test]
fn shuffled_partners_are_uniform_derangements() {
    let dev = Device::Cpu;
    let (b, rows, a) = (4, 3, 2);
    // trajectory i's actions are all i, so a row's value names the partner it came from
    let gt = Tensor::from_vec(
        (0..b * rows * a)
            .map(|v| (v / (rows * a)) as f32)
            .collect::<Vec<_>>(),
        (b, rows, a),
        &dev,
    )
    .unwrap();
    let stats = ActionStats {
        mean: vec![0.0; a],
        std: vec![1.0; a],
    };
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..200 {
        let s =
            condition_actions(&gt, ActionCondition::Shuffled { seed }, 1, &stats, a, None).unwrap();
        let partner: Vec<usize> = (0..b)
            .map(|i| {
                s.get(i)
                    .unwrap()
                    .get(2)
                    .unwrap()
                    .get(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as usize
            })
            .collect();
        assert!(
            partner.iter().enumerate().all(|(i, &j)| i != j),
            "{partner:?}"
        );
        seen.insert(partner);
    }
    assert_eq!(seen.len(), 9, "derangements of 4 drawn: {seen:?}");
    assert!(seen.contains(&vec![1, 0, 3, 2]));
    // and the shared sampler itself, over sizes
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for n in 2..20 {
        let p = derangement(n, &mut rng).unwrap();
        let mut sorted = p.clone();
        sorted.sort();
        assert_eq!(sorted, (0..n).collect::<Vec<_>>());
        assert!(p.iter().enumerate().all(|(i, &j)| i != j), "{p:?}");
    }
    assert!(derangement(1, &mut rng).is_err());
}
