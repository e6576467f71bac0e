//! The planning cost against the float64 PyTorch reference of the public rollout + cost
//! (tests/reference/plan_ref.py, fixtures from tests/reference/make_plan_fixtures.py at full predictor size), CEM's
//! semantics on a toy quadratic, determinism, and batch independence.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::*;
use libero_jepa::eval::hungarian::{match_slots, permute_slots, SlotCost};
use libero_jepa::eval::windows::HistoryActions;
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::planning::{cem, CemOptions, CostFrame, CostOptions, Goal, PlanCost, PlanHistory};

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

/// Max abs error of a predicted sequence [N, H, S, D] against the reference, after matching
/// each (candidate, step)'s slots to the reference's (minimum squared L2). Why matched: with
/// random full-size weights some slots are nearly tied in the rollout's reorder matching, and a
/// 1e-5 difference flips their order (seen on an AVX2 host: LIBERO keep_h3, one candidate's last
/// step, three slots permuted, error 0.34 as computed, 5.3e-5 matched over the sequence; PyTorch's
/// own float32 run did not flip there). The predictor treats slots alike (no slot-index embedding), so a flipped
/// order is the same prediction; the cost, compared as computed, does not depend on it.
fn sequence_err(got: &Tensor, want: &Tensor) -> f64 {
    let (n, h, s, d) = got.dims4().unwrap();
    let flat = |x: &Tensor| {
        x.to_dtype(DType::F64)
            .unwrap()
            .reshape((n * h, s, d))
            .unwrap()
    };
    let (g, w) = (flat(got), flat(want));
    let perms = match_slots(&w, &g, SlotCost::SquaredL2).unwrap();
    let g = permute_slots(&g.unsqueeze(1).unwrap(), &perms).unwrap();
    max_err(&g.squeeze(1).unwrap(), &w)
}

fn plan_fixture(
    name: &str,
) -> (
    std::path::PathBuf,
    HashMap<String, Tensor>,
    serde_json::Value,
) {
    let dir = root().join("fixtures/full_plan").join(name);
    assert!(
        dir.is_dir(),
        "{} is missing: run `just fixtures-plan`",
        dir.display()
    );
    let predictor = std::fs::read_to_string(dir.join("predictor.txt")).unwrap();
    let file = dir.join("plan.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let cases: serde_json::Value =
        serde_json::from_str(&meta.metadata().as_ref().unwrap()["cases"]).unwrap();
    (predictor.trim().into(), load(&file), cases)
}

fn cost_for<'a>(
    model: &'a Cjepa,
    t: &HashMap<String, Tensor>,
    case: &str,
    meta: &serde_json::Value,
    dtype: DType,
) -> PlanCost<'a> {
    let g = |k: &str| t[&format!("{case}/{k}")].to_dtype(dtype).unwrap();
    let history = PlanHistory {
        slots: g("history_slots"),
        actions: Some(g("history_actions")),
        proprio: Some(g("history_proprio")),
    };
    let goal = Goal {
        slots: g("goal_slots"),
        proprio: Some(g("goal_proprio")),
    };
    let opts = CostOptions {
        history_actions: if meta["mode"] == "keep" {
            HistoryActions::Keep
        } else {
            HistoryActions::Replace
        },
        cost_frame: if meta["extra"] == true {
            CostFrame::Extra
        } else {
            CostFrame::LastAction
        },
        ..CostOptions::default()
    };
    let h = meta["horizon"].as_u64().unwrap() as usize;
    PlanCost::new(model, &history, &goal, h, opts).unwrap()
}

fn check(name: &str, dtype: DType, tol: f64) {
    let (predictor, t, cases) = plan_fixture(name);
    let model = Cjepa::load_with_dtype(&root().join(&predictor), &Device::Cpu, dtype).unwrap();
    // PyTorch's own float32 errors (cost, sequence) on this layout: the largest over its cases,
    // because the amplification belongs to the layout's weights, not to one case, and one
    // float32 run's error is one draw of it. Both sequences, PyTorch's and ours, are measured
    // with each step's slots matched (`sequence_err`): on PushT a diverged rollout's slots can
    // come out in another order (≈ 1.4 as computed), in PyTorch's float32 run for public_h1 and
    // not for public_h2 on one machine's fixtures, in ours for both on another CPU.
    let torch_errs: HashMap<&String, (f64, f64)> = cases
        .as_object()
        .unwrap()
        .keys()
        .map(|case| {
            let run = |what: &str| &t[&format!("{case}/{what}")];
            let cost = max_err(run("cost_f32"), run("cost"));
            // measured as ours is: the sequence with each step's slots matched
            let sequence = sequence_err(run("sequence_f32"), run("sequence"));
            (case, (cost, sequence))
        })
        .collect();
    let (torch_cost_err, torch_seq_err) =
        torch_errs.values().fold((0.0, 0.0), |(c, s), &(tc, ts)| {
            (f64::max(c, tc), f64::max(s, ts))
        });
    for (case, meta) in cases.as_object().unwrap() {
        let cost = cost_for(&model, &t, case, meta, dtype);
        let cands = t[&format!("{case}/candidates")].to_dtype(dtype).unwrap();
        let s = cost.score(&cands, 4, true).unwrap();
        // Both precisions against the float64 reference. At full size with random weights a
        // rollout amplifies rounding: PyTorch's own float32 run of the same reference differs
        // from its float64 run by up to ~1e-2 on the PushT layout (docs/planning.md §5), so
        // the float32 bounds are 1e-5 (1e-4 for the sequence) or five times PyTorch's own
        // float32 error on the layout, whichever is larger: that error is one draw of the
        // amplification (PushT, PyTorch's largest over the four cases: 9.2e-3 on one host's
        // fixtures, 4.4e-3 on another's; ours 1.5e-2 and 1.6e-2), so only its order is a bound.
        let want = t[&format!("{case}/cost")].to_vec1::<f64>().unwrap();
        let want = Tensor::new(want.as_slice(), &Device::Cpu).unwrap();
        let got = Tensor::new(s.cost.as_slice(), &Device::Cpu).unwrap();
        let cerr = max_err(&got, &want);
        let serr = sequence_err(
            s.predicted.as_ref().unwrap(),
            &t[&format!("{case}/sequence")],
        );
        let (ctol, stol) = if dtype == DType::F32 {
            let (torch_c, torch_s) = torch_errs[case];
            eprintln!("{name:7} {case:15} PyTorch float32 vs float64: cost {torch_c:.3e}, sequence {torch_s:.3e}");
            (
                tol.max(5.0 * torch_cost_err),
                (10.0 * tol).max(5.0 * torch_seq_err),
            )
        } else {
            (tol, tol * 10.0)
        };
        eprintln!(
            "{name:7} {dtype:?} {case:15} cost max abs err {cerr:.3e} (costs ~{:.3}), sequence {serr:.3e}",
            want.get(0).unwrap().to_scalar::<f64>().unwrap()
        );
        assert!(
            cerr <= ctol,
            "{name} {dtype:?} {case}: cost differs from PyTorch by {cerr:e} (> {ctol:e})"
        );
        assert!(
            serr <= stol,
            "{name} {dtype:?} {case}: sequence differs from PyTorch by {serr:e} (> {stol:e})"
        );
        // the candidates one at a time give the same bits (the float32 inference kernels are
        // batch-independent; the float64 check path runs candle's matmul, which is not)
        if dtype == DType::F32 {
            let one = cost.score(&cands, 1, false).unwrap();
            assert_eq!(one.cost, s.cost, "{name} {case}: --batch changed the cost");
        }
    }
}

#[test]
fn public_cost_matches_pytorch_full_size_f64() {
    check("pusht", DType::F64, 1e-9);
    check("libero", DType::F64, 1e-9);
}

#[test]
fn public_cost_matches_pytorch_full_size_f32() {
    check("libero", DType::F32, 1e-5);
    check("pusht", DType::F32, 1e-5);
}

fn toy(seed: u64) -> CemOptions {
    CemOptions {
        samples: 300,
        iterations: 30,
        elites: 30,
        horizon: 4,
        width: 3,
        init_std: 1.0,
        seed,
    }
}

fn quadratic(target: &[f32]) -> impl Fn(&[f32]) -> libero_jepa::error::Result<Vec<f64>> + '_ {
    move |c: &[f32]| {
        Ok(c.chunks(target.len())
            .map(|x| {
                x.iter()
                    .zip(target)
                    .map(|(a, b)| ((a - b) as f64).powi(2))
                    .sum()
            })
            .collect())
    }
}

/// The optimum of a quadratic is found; candidate 0 of every iteration is the previous mean
/// (the first the zero mean); the new mean and std are the elites' mean and unbiased std; the
/// result is the final mean (not the best sample).
#[test]
fn cem_semantics_on_a_quadratic() {
    let target: Vec<f32> = (0..12).map(|i| (i as f32 - 5.5) / 3.0).collect();
    let o = toy(3);
    let mut seen: Vec<Vec<f32>> = vec![];
    let f = quadratic(&target);
    let r = cem(&o, None, |c| {
        seen.push(c.to_vec());
        f(c)
    })
    .unwrap();
    let err = r
        .mean
        .iter()
        .zip(&target)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("CEM on a 12-dim quadratic: max error {err:.2e}");
    assert!(err < 1e-3, "CEM did not converge: max error {err}");
    let m = 12;
    assert!(
        seen[0][..m].iter().all(|&v| v == 0.0),
        "candidate 0 starts at the zero mean"
    );
    // recompute each iteration's update from the candidates and costs it saw
    for it in 0..o.iterations {
        let c = &seen[it];
        let costs = f(c).unwrap();
        let mut order: Vec<usize> = (0..o.samples).collect();
        order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]).then(a.cmp(&b)));
        let el = &order[..o.elites];
        let mean: Vec<f32> = (0..m)
            .map(|v| {
                (el.iter().map(|&i| c[i * m + v] as f64).sum::<f64>() / el.len() as f64) as f32
            })
            .collect();
        let std: Vec<f32> = (0..m)
            .map(|v| {
                let mu = el.iter().map(|&i| c[i * m + v] as f64).sum::<f64>() / el.len() as f64;
                let ss: f64 = el.iter().map(|&i| (c[i * m + v] as f64 - mu).powi(2)).sum();
                (ss / (el.len() - 1) as f64).sqrt() as f32
            })
            .collect();
        if it + 1 < o.iterations {
            assert_eq!(
                &seen[it + 1][..m],
                mean.as_slice(),
                "iteration {}: candidate 0 is not the mean",
                it + 1
            );
        } else {
            assert_eq!(r.mean, mean, "the result is not the final mean");
            assert_eq!(r.std, std, "the final std is not the elites' unbiased std");
            // a biased (n) std would differ
            let biased = std[0] * (((el.len() - 1) as f32) / el.len() as f32).sqrt();
            assert_ne!(r.std[0], biased);
        }
        assert_eq!(r.iterations[it].best_cost, costs[order[0]]);
    }
    // the final mean is not simply the best sample of the last iteration
    let last = seen.last().unwrap();
    let costs = f(last).unwrap();
    let best = (0..o.samples)
        .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
        .unwrap();
    assert_ne!(&last[best * m..(best + 1) * m], r.mean.as_slice());
    // no clipping: a target far outside [-1, 1] is reached
    let far: Vec<f32> = vec![2.0; 12];
    let r = cem(&toy(1), None, quadratic(&far)).unwrap();
    assert!(
        r.mean.iter().all(|&v| (v - 2.0).abs() < 1e-2),
        "{:?}",
        r.mean
    );
}

#[test]
fn cem_is_deterministic_for_a_seed_and_changes_with_it() {
    let target: Vec<f32> = (0..12).map(|i| i as f32 / 10.0).collect();
    let o = CemOptions {
        iterations: 3,
        ..toy(5)
    };
    let a = cem(&o, None, quadratic(&target)).unwrap();
    let b = cem(&o, None, quadratic(&target)).unwrap();
    assert_eq!(a, b);
    let c = cem(
        &CemOptions {
            seed: 6,
            ..o.clone()
        },
        None,
        quadratic(&target),
    )
    .unwrap();
    assert_ne!(a.mean, c.mean);
    // a warm start is candidate 0 of the first iteration
    let warm: Vec<f32> = vec![0.5; 12];
    let mut first = None;
    cem(&o, Some(&warm), |c| {
        first.get_or_insert_with(|| c[..12].to_vec());
        quadratic(&target)(c)
    })
    .unwrap();
    assert_eq!(first.unwrap(), warm);
}

/// A CEM plan through the real cost is the same whatever the scoring batch.
#[test]
fn plan_does_not_depend_on_the_batch() {
    let (predictor, t, cases) = plan_fixture("pusht");
    let model = Cjepa::load(&root().join(&predictor), &Device::Cpu).unwrap();
    let case = "public_h1";
    let cost = cost_for(&model, &t, case, &cases[case], DType::F32);
    let o = CemOptions {
        samples: 24,
        iterations: 3,
        elites: 6,
        horizon: 5,
        width: model.cfg.action_width(),
        init_std: 1.0,
        seed: 9,
    };
    let a = libero_jepa::planning::plan(&cost, &o, None, 24, false).unwrap();
    let b = libero_jepa::planning::plan(&cost, &o, None, 5, false).unwrap();
    assert_eq!(a.cem, b.cem);
    assert_eq!(a.cost, b.cost);
    assert!(a.cost <= a.cem.iterations[0].mean_cost * 10.0);
}
