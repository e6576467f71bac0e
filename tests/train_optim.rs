//! AdamW (two groups, a parameter without gradient at one step, lr changed between steps),
//! gradient clipping and the lr schedules, against numbers PyTorch produced
//! (`tests/reference/make_optim_fixtures.py`, committed under fixtures/train/tiny).

mod common;

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor, Var};
use common::*;
use libero_jepa::io::read_header;
use libero_jepa::train::optim::{clip_grad_norm, grad_norm, AdamW, ParamGroup};
use libero_jepa::train::schedule::{Schedule, ScheduleKind};

struct Fixture {
    t: HashMap<String, Tensor>,
    meta: serde_json::Value,
}

fn fixture() -> Fixture {
    let path = fixture_dir("tiny", "train").join("optim.safetensors");
    let (m, _) = read_header(&path).unwrap();
    Fixture {
        t: load(&path),
        meta: serde_json::from_str(&m["fixture"]).unwrap(),
    }
}

fn vals(t: &Tensor) -> Vec<f64> {
    t.to_dtype(candle_core::DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Max over elements of |a − b| / max(|b|, floor): relative error that does not blow up at 0.
fn max_rel(a: &Tensor, b: &Tensor, floor: f64) -> f64 {
    assert_eq!(a.dims(), b.dims());
    vals(a)
        .iter()
        .zip(vals(b))
        .map(|(x, y)| (x - y).abs() / y.abs().max(floor))
        .fold(0.0, f64::max)
}

fn groups_of(meta: &serde_json::Value) -> Vec<ParamGroup> {
    meta["adamw"]["groups"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| {
            let params = g["params"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p.as_str().unwrap().to_string())
                .collect();
            ParamGroup::new(
                g["name"].as_str().unwrap(),
                g["lr"].as_f64().unwrap(),
                params,
            )
            .with_weight_decay(g["weight_decay"].as_f64().unwrap())
            .with_betas(
                g["betas"][0].as_f64().unwrap(),
                g["betas"][1].as_f64().unwrap(),
            )
            .with_eps(g["eps"].as_f64().unwrap())
        })
        .collect()
}

/// A GradStore holding exactly the given gradients: built from a backward pass of
/// Σ_p Σ(p ⊙ g_p), whose gradient with respect to p is g_p.
fn grads_for(
    vars: &BTreeMap<String, Var>,
    given: &BTreeMap<String, Tensor>,
) -> candle_core::backprop::GradStore {
    let mut total: Option<Tensor> = None;
    for (n, g) in given {
        let term = (vars[n].as_tensor() * g).unwrap().sum_all().unwrap();
        total = Some(match total {
            Some(t) => (t + term).unwrap(),
            None => term,
        });
    }
    let mut store = total.unwrap().backward().unwrap();
    // The backward's own gradient of p ⊙ g is g computed as 1·g; put the fixture's bits in.
    for (n, g) in given {
        store.insert(vars[n].as_tensor(), g.clone());
    }
    store
}

#[test]
fn adamw_two_groups_matches_torch() {
    let fx = fixture();
    let meta = &fx.meta;
    let names = ["w", "b", "s", "a"];
    let vars: BTreeMap<String, Var> = names
        .iter()
        .map(|n| {
            (
                n.to_string(),
                Var::from_tensor(&fx.t[&format!("adamw.init.{n}")]).unwrap(),
            )
        })
        .collect();
    let mut opt = AdamW::new(groups_of(meta), &vars).unwrap();
    let n_steps = meta["adamw"]["n_steps"].as_u64().unwrap();
    let mut worst = 0f64;
    for k in 1..=n_steps {
        for (g, lr) in meta["adamw"]["lrs"][(k - 1) as usize].as_object().unwrap() {
            opt.set_lr(g, lr.as_f64().unwrap()).unwrap();
        }
        let given: BTreeMap<String, Tensor> = names
            .iter()
            .filter_map(|n| {
                fx.t.get(&format!("adamw.grad.{k}.{n}"))
                    .map(|g| (n.to_string(), g.clone()))
            })
            .collect();
        assert_eq!(given.len(), if k == 2 { 3 } else { 4 }, "fixture layout");
        let grads = grads_for(&vars, &given);
        opt.step(&grads).unwrap();
        for n in names {
            let want = &fx.t[&format!("adamw.after.{k}.{n}")];
            let got = vars[n].as_tensor();
            let e = max_rel(got, want, 1e-3);
            worst = worst.max(e);
            assert!(e < 1e-6, "step {k}, `{n}`: max rel. error {e:.3e} vs torch");
        }
    }
    // The state itself (what a checkpoint saves) matches torch's, step counts included: `s`
    // had no gradient at step 2, so it took 2 steps.
    let (tensors, om) = opt.export_state();
    let tensors: HashMap<String, Tensor> = tensors.into_iter().collect();
    let mut worst_m = 0f64;
    for n in names {
        let group = if n == "a" { "action" } else { "base" };
        for m in ["exp_avg", "exp_avg_sq"] {
            let got = &tensors[&format!("optim.{group}.{n}.{m}")];
            let want = &fx.t[&format!("adamw.{m}.{n}")];
            // Relative to the tensor's largest value: exp_avg_sq of the 1e-6 gradients is ~1e-13,
            // and exp_avg = m + 0.1 (g − m) can cancel to a small value whose rounding (torch's
            // vectorised lerp uses a fused multiply-add, candle has none) is of the terms' size.
            let scale = vals(want).iter().fold(0f64, |m, x| m.max(x.abs()));
            let e = max_rel(got, want, scale);
            worst_m = worst_m.max(e);
            assert!(e < 1e-6, "`{n}` {m}: max rel. error {e:.3e} vs torch");
        }
        assert_eq!(
            om.steps[n],
            meta["adamw"]["steps"][n].as_u64().unwrap(),
            "step count of `{n}`"
        );
    }
    eprintln!("AdamW vs torch over {n_steps} steps: parameters max rel. error {worst:.3e}; moments max error / tensor max {worst_m:.3e}");
}

#[test]
fn adamw_state_round_trip_continues_identically() {
    // Two optimisers fed the same gradients, the second rebuilt from the first's exported
    // state after step 2, must produce bit-identical parameters at step 3.
    let fx = fixture();
    let names = ["w", "b", "s", "a"];
    let mk = || -> BTreeMap<String, Var> {
        names
            .iter()
            .map(|n| {
                (
                    n.to_string(),
                    Var::from_tensor(&fx.t[&format!("adamw.init.{n}")]).unwrap(),
                )
            })
            .collect()
    };
    let grads_at = |vars: &BTreeMap<String, Var>, k: u64| {
        let given: BTreeMap<String, Tensor> = names
            .iter()
            .filter_map(|n| {
                fx.t.get(&format!("adamw.grad.{k}.{n}"))
                    .map(|g| (n.to_string(), g.clone()))
            })
            .collect();
        grads_for(vars, &given)
    };
    let (va, vb) = (mk(), mk());
    let mut a = AdamW::new(groups_of(&fx.meta), &va).unwrap();
    for k in 1..=2 {
        a.step(&grads_at(&va, k)).unwrap();
    }
    let (tensors, meta) = a.export_state();
    let json = serde_json::to_string(&meta).unwrap();
    for (n, v) in &va {
        vb[n].set(v.as_tensor()).unwrap();
    }
    let mut b = AdamW::new(groups_of(&fx.meta), &vb).unwrap();
    b.import_state(
        &tensors.into_iter().collect(),
        &serde_json::from_str(&json).unwrap(),
        "test",
    )
    .unwrap();
    a.step(&grads_at(&va, 3)).unwrap();
    b.step(&grads_at(&vb, 3)).unwrap();
    for n in names {
        assert_eq!(
            vals(va[n].as_tensor()),
            vals(vb[n].as_tensor()),
            "`{n}` after a state round trip"
        );
    }
}

#[test]
fn adamw_rejects_bad_groups_and_state() {
    let vars: BTreeMap<String, Var> = [("x", 3usize), ("y", 2)]
        .iter()
        .map(|(n, d)| {
            (
                n.to_string(),
                Var::zeros(*d, candle_core::DType::F32, &Device::Cpu).unwrap(),
            )
        })
        .collect();
    let err = |groups: Vec<ParamGroup>| AdamW::new(groups, &vars).err().unwrap().to_string();
    assert!(
        err(vec![ParamGroup::new("g", 1e-3, vec!["z".into()])]).contains("no parameter named `z`")
    );
    assert!(err(vec![
        ParamGroup::new("g", 1e-3, vec!["x".into()]),
        ParamGroup::new("h", 1e-3, vec!["x".into()])
    ])
    .contains("is in groups `g` and `h`"));
    assert!(err(vec![ParamGroup::new("a.b", 1e-3, vec!["x".into()])]).contains("without dots"));
    assert!(err(vec![
        ParamGroup::new("g", 1e-3, vec!["x".into()]).with_betas(1.0, 0.9)
    ])
    .contains("betas"));

    let mut opt = AdamW::new(
        vec![ParamGroup::new("g", 1e-3, vec!["x".into(), "y".into()])],
        &vars,
    )
    .unwrap();
    let loss = (vars["x"].as_tensor().sum_all().unwrap()
        + vars["y"].as_tensor().sum_all().unwrap())
    .unwrap();
    opt.step(&loss.backward().unwrap()).unwrap();
    let (tensors, meta) = opt.export_state();
    let mut t: HashMap<String, Tensor> = tensors.into_iter().collect();
    // A moment with the wrong shape, then a missing one: both named with the file.
    t.insert(
        "optim.g.y.exp_avg".into(),
        Tensor::zeros(5, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let e = opt
        .import_state(&t, &meta, "ck.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ck.safetensors") && e.contains("optim.g.y.exp_avg") && e.contains("shape"),
        "{e}"
    );
    t.remove("optim.g.y.exp_avg");
    let e = opt
        .import_state(&t, &meta, "ck.safetensors")
        .unwrap_err()
        .to_string();
    assert!(e.contains("`optim.g.y.exp_avg` is missing"), "{e}");
    let mut other = meta.clone();
    other.groups[0].params.pop();
    let e = opt
        .import_state(&t, &other, "ck.safetensors")
        .unwrap_err()
        .to_string();
    assert!(e.contains("groups differ"), "{e}");
}

#[test]
fn clip_grad_norm_matches_torch() {
    let fx = fixture();
    for case in ["clipped", "unclipped"] {
        let c = &fx.meta["clip"][case];
        let vars: BTreeMap<String, Var> = ["g1", "g2"]
            .iter()
            .map(|n| {
                let g = &fx.t[&format!("clip.{case}.in.{n}")];
                (
                    n.to_string(),
                    Var::zeros(g.dims(), g.dtype(), &Device::Cpu).unwrap(),
                )
            })
            .collect();
        let given = ["g1", "g2"]
            .iter()
            .map(|n| (n.to_string(), fx.t[&format!("clip.{case}.in.{n}")].clone()))
            .collect();
        let mut grads = grads_for(&vars, &given);
        let before = grad_norm(vars.values(), &grads).unwrap();
        let total =
            clip_grad_norm(vars.values(), &mut grads, c["max_norm"].as_f64().unwrap()).unwrap();
        assert_eq!(before, total);
        let want = c["total_norm"].as_f64().unwrap();
        assert!(
            ((total - want) / want).abs() < 1e-6,
            "{case}: norm {total} vs torch {want}"
        );
        for n in ["g1", "g2"] {
            let got = grads.get(vars[n].as_tensor()).unwrap();
            let e = max_rel(got, &fx.t[&format!("clip.{case}.out.{n}")], 1e-3);
            assert!(e < 1e-6, "{case} `{n}`: max rel. error {e:.3e} vs torch");
        }
        if case == "clipped" {
            // The clipped gradients have the target norm (what makes the test able to fail).
            let after = grad_norm(vars.values(), &grads).unwrap();
            assert!((after - 1.5).abs() < 1e-5, "norm after clipping {after}");
        }
    }
    let v = Var::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
    let mut g = v.as_tensor().sum_all().unwrap().backward().unwrap();
    assert!(
        clip_grad_norm([&v], &mut g, 0.0).is_err(),
        "max norm 0 must be refused"
    );
}

#[test]
fn schedules_match_torch() {
    let fx = fixture();
    let s = &fx.meta["sched"];
    let total = s["total"].as_u64().unwrap();
    let warm = s["warmup"].as_u64().unwrap();
    for (name, kind, w) in [
        ("cosine", ScheduleKind::Cosine, 0),
        ("cosine_warmup", ScheduleKind::Cosine, warm),
        ("constant_warmup", ScheduleKind::Constant, warm),
        ("constant", ScheduleKind::Constant, 0),
    ] {
        let base = s["base"][name].as_f64().unwrap();
        let sched = Schedule::new(kind, total, w).unwrap();
        let want = vals(&fx.t[&format!("sched.{name}")]);
        assert_eq!(want.len() as u64, total);
        for (t, &y) in want.iter().enumerate() {
            let got = sched.lr(base, t as u64);
            // torch updates recursively; the closed form agrees to rounding.
            assert!(
                (got - y).abs() <= 1e-12 * base,
                "{name}: step {t}: {got:e} vs torch {y:e}"
            );
        }
    }
    // Warmup never gives lr 0 and reaches the base lr exactly at step W.
    let sc = Schedule::new(ScheduleKind::Cosine, total, warm).unwrap();
    assert!(sc.factor(0) > 0.0);
    assert_eq!(sc.factor(warm), 1.0);
    assert!(Schedule::new(ScheduleKind::Cosine, 10, 10).is_err());
    assert!(Schedule::new(ScheduleKind::Constant, 0, 0).is_err());
}
