//! Assignment against scipy's `linear_sum_assignment` (fixtures/hungarian/cases.json, made by
//! tests/reference/make_hungarian_fixtures.py) and slot matching on tensors.

mod common;

use candle_core::{Device, Tensor};
use common::*;
use libero_jepa::eval::hungarian::{
    assignment_cost, linear_sum_assignment, match_slots, permute_slots, slot_cost, SlotCost,
};

fn cases() -> Vec<serde_json::Value> {
    let path = root().join("fixtures/hungarian/cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run tests/reference/make_hungarian_fixtures.py",
            path.display()
        )
    });
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["cases"].as_array().unwrap().clone()
}

fn usizes(v: &serde_json::Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

#[test]
fn matches_scipy_on_random_cases() {
    let cases = cases();
    assert!(cases.len() >= 40, "too few cases in the fixture");
    for (i, c) in cases.iter().enumerate() {
        let (rows, cols) = (
            c["rows"].as_u64().unwrap() as usize,
            c["cols"].as_u64().unwrap() as usize,
        );
        let cost: Vec<f64> = c["cost"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let pairs = linear_sum_assignment(&cost, rows, cols).unwrap();
        let total = assignment_cost(&cost, cols, &pairs);
        let want = c["total"].as_f64().unwrap();
        let what = format!("case {i} ({rows}x{cols}, {})", c["dist"]);
        assert_eq!(pairs.len(), rows.min(cols), "{what}: wrong number of pairs");
        assert!(
            (total - want).abs() <= 1e-9 * (1.0 + want.abs()),
            "{what}: total {total} vs scipy {want}"
        );
        // a valid matching: rows sorted, no column used twice
        let mut seen = vec![false; cols];
        for w in pairs.windows(2) {
            assert!(w[0].0 < w[1].0, "{what}: rows not sorted");
        }
        for &(_, col) in &pairs {
            assert!(!seen[col], "{what}: column {col} used twice");
            seen[col] = true;
        }
        if c["dist"] != "ties" {
            let (r, k): (Vec<usize>, Vec<usize>) = pairs.iter().copied().unzip();
            assert_eq!(
                r,
                usizes(&c["row_ind"]),
                "{what}: row_ind differs from scipy"
            );
            assert_eq!(
                k,
                usizes(&c["col_ind"]),
                "{what}: col_ind differs from scipy"
            );
        }
    }
}

#[test]
fn rejects_bad_cost_matrices() {
    let e = linear_sum_assignment(&[0.0, f64::NAN, 1.0, 2.0], 2, 2)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("non-finite") && e.contains("row 0, column 1"),
        "{e}"
    );
    let e = linear_sum_assignment(&[0.0; 5], 2, 3)
        .unwrap_err()
        .to_string();
    assert!(e.contains("5 values") && e.contains("2 × 3"), "{e}");
    assert!(linear_sum_assignment(&[], 0, 3).unwrap().is_empty());
}

/// Shuffled copies of a slot set are put back in the reference order, per batch element.
#[test]
fn match_and_permute_undo_a_shuffle() {
    let dev = Device::Cpu;
    let a = libero_jepa::util::seeded_normal(3, &[2, 5, 8], &dev).unwrap();
    let perms_in = [vec![3, 0, 4, 1, 2], vec![1, 2, 3, 4, 0]];
    // b[:, j] = a[:, inv[j]] + small noise; its slots are a's in another order
    let a4 = a.unsqueeze(1).unwrap();
    let shuffled = permute_slots(&a4, &perms_in).unwrap().squeeze(1).unwrap();
    let noise = (libero_jepa::util::seeded_normal(4, &[2, 5, 8], &dev).unwrap() * 0.01).unwrap();
    let b = (&shuffled + noise).unwrap();
    for kind in [SlotCost::SquaredL2, SlotCost::Cosine] {
        let perms = match_slots(&a, &b, kind).unwrap();
        let back = permute_slots(&b.unsqueeze(1).unwrap(), &perms)
            .unwrap()
            .squeeze(1)
            .unwrap();
        let err = max_abs_diff(&back, &a);
        assert!(
            err < 0.05,
            "{kind:?}: reordered slots differ from the reference by {err}"
        );
    }
    // the cost is the direct squared distance
    let c = slot_cost(&a, &a, SlotCost::SquaredL2).unwrap();
    let diag: Vec<f32> = (0..5)
        .map(|i| {
            c.get(0)
                .unwrap()
                .get(i)
                .unwrap()
                .get(i)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .collect();
    assert!(
        diag.iter().all(|&x| x == 0.0),
        "self-distance not zero: {diag:?}"
    );
    let x = Tensor::new(&[[[0f32, 0.], [3., 4.]]], &dev).unwrap();
    let c = slot_cost(&x, &x, SlotCost::SquaredL2)
        .unwrap()
        .to_vec3::<f32>()
        .unwrap();
    assert_eq!(c[0], vec![vec![0.0, 25.0], vec![25.0, 0.0]]);
}
