//! FG-ARI against scikit-learn's `adjusted_rand_score` (fixtures/ari/cases.json, made by
//! tests/reference/make_ari_fixtures.py): labelings of every size and the degenerate cases, single frames
//! with per-slot masks (arg-max, ties, background left out), and the mean over frames.

mod common;

use libero_jepa::eval::ari::{
    adjusted_rand_index, argmax_slots, fg_ari, fg_ari_frames, upsample_masks,
};
use ndarray::{Array3, Array4, ArrayView2};
use serde_json::Value;

const TOL: f64 = 1e-12;

fn fixture() -> Value {
    let path = common::root().join("fixtures/ari/cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run tests/reference/make_ari_fixtures.py",
            path.display()
        )
    });
    serde_json::from_str(&text).unwrap()
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect()
}

fn dim(c: &Value, k: &str) -> usize {
    c[k].as_u64().unwrap() as usize
}

/// The masks as the fixture means them: integer numerators times `mask_scale` (exact in f32).
fn masks(fx: &Value, c: &Value) -> Vec<f32> {
    let scale = fx["mask_scale"].as_f64().unwrap();
    ints(&c["slot_masks"])
        .into_iter()
        .map(|q| (q as f64 * scale) as f32)
        .collect()
}

fn u8s(v: &Value) -> Vec<u8> {
    ints(v).into_iter().map(|x| x as u8).collect()
}

fn close(what: &str, got: f64, want: f64) {
    assert!(
        (got - want).abs() <= TOL,
        "{what}: {got} vs scikit-learn {want} (diff {:e})",
        (got - want).abs()
    );
}

#[test]
fn adjusted_rand_index_matches_scikit_learn() {
    let fx = fixture();
    let cases = fx["ari"].as_array().unwrap();
    assert!(cases.len() >= 50, "too few cases in the fixture");
    let mut worst = 0f64;
    for c in cases {
        let (t, p) = (ints(&c["labels_true"]), ints(&c["labels_pred"]));
        let want = c["ari"].as_f64().unwrap();
        let got = adjusted_rand_index(&t, &p).unwrap();
        close(c["name"].as_str().unwrap(), got, want);
        worst = worst.max((got - want).abs());
        // symmetric, and blind to what the labels are called
        let swapped = adjusted_rand_index(&p, &t).unwrap();
        close("swapped", swapped, want);
        let renamed: Vec<i64> = p.iter().map(|x| 1000 - 7 * x).collect();
        close("renamed", adjusted_rand_index(&t, &renamed).unwrap(), want);
    }
    // the textbook values are there, so a formula with another normalisation cannot pass
    let by_name = |n: &str| {
        cases
            .iter()
            .find(|c| c["name"] == n)
            .unwrap_or_else(|| panic!("case {n:?} missing"))["ari"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(by_name("discordant"), -0.5);
    assert_eq!(by_name("empty"), 1.0);
    assert_eq!(by_name("one cluster both sides"), 1.0);
    assert_eq!(by_name("all singletons both sides"), 1.0);
    assert_eq!(by_name("one cluster vs singletons"), 0.0);
    println!(
        "{} labelings, max |Rust − scikit-learn| = {worst:e}",
        cases.len()
    );
}

#[test]
fn fg_ari_of_one_frame_matches_scikit_learn() {
    let fx = fixture();
    let cases = fx["fg"].as_array().unwrap();
    assert!(cases.len() >= 15, "too few cases in the fixture");
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (h, w, n) = (dim(c, "h"), dim(c, "w"), dim(c, "n"));
        let t = u8s(&c["true_mask"]);
        let s = Array3::from_shape_vec((n, h, w), masks(&fx, c)).unwrap();
        let t = ArrayView2::from_shape((h, w), &t).unwrap();
        let got = fg_ari(t, s.view()).unwrap();
        close(name, got, c["fg_ari"].as_f64().unwrap());
        // the same number through the general index on the foreground pixels
        let pred = argmax_slots(s.view()).unwrap();
        let (ft, fp): (Vec<u8>, Vec<u32>) = t
            .iter()
            .zip(pred.iter())
            .filter(|(t, _)| **t != 0)
            .map(|(t, p)| (*t, *p))
            .unzip();
        assert_eq!(adjusted_rand_index(&ft, &fp).unwrap(), got, "{name}");
    }
}

#[test]
fn fg_ari_over_frames_matches_the_mean_of_scikit_learn_values() {
    let fx = fixture();
    let cases = fx["frames"].as_array().unwrap();
    assert!(!cases.is_empty());
    let mut saw_empty = false;
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (t, h, w, n) = (dim(c, "t"), dim(c, "h"), dim(c, "w"), dim(c, "n"));
        let m = Array3::from_shape_vec((t, h, w), u8s(&c["true_masks"])).unwrap();
        let s = Array4::from_shape_vec((t, n, h, w), masks(&fx, c)).unwrap();
        let r = fg_ari_frames(m.view(), s.view()).unwrap();
        let want: Vec<f64> = c["per_frame"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(r.per_frame.len(), t, "{name}");
        for (i, (g, w)) in r.per_frame.iter().zip(&want).enumerate() {
            close(&format!("{name}, frame {i}"), *g, *w);
        }
        close(name, r.mean, c["mean"].as_f64().unwrap());
        let empties = m.outer_iter().filter(|f| f.iter().all(|v| *v == 0)).count();
        assert_eq!(r.empty_frames, empties, "{name}");
        saw_empty |= empties > 0;
    }
    assert!(
        saw_empty,
        "the fixture should hold a frame without foreground"
    );
}

#[test]
fn argmax_takes_the_first_maximum_and_background_is_left_out() {
    // slot 1 and 2 tie at pixel (0, 0): slot 1 wins, as numpy.argmax
    let s = Array3::from_shape_vec((3, 1, 2), vec![0.1, 0.9, 0.5, 0.2, 0.5, 0.2]).unwrap();
    assert_eq!(
        argmax_slots(s.view()).unwrap().into_raw_vec_and_offset().0,
        vec![1, 0]
    );
    // a perfect split of the two objects, whatever the slots do on the background pixel
    let t = ndarray::arr2(&[[1u8, 2, 0]]);
    for bg_slot in 0..2 {
        let mut s = Array3::<f32>::zeros((2, 1, 3));
        s[(0, 0, 0)] = 1.0;
        s[(1, 0, 1)] = 1.0;
        s[(bg_slot, 0, 2)] = 1.0;
        assert_eq!(fg_ari(t.view(), s.view()).unwrap(), 1.0);
    }
    // the two objects merged into one slot
    let s = Array3::<f32>::from_shape_vec((2, 1, 3), vec![1.0, 1.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    assert_eq!(fg_ari(t.view(), s.view()).unwrap(), 0.0);
}

#[test]
fn bad_inputs_are_refused_with_what_is_wrong() {
    let e = adjusted_rand_index(&[0, 1, 1], &[0, 1]).unwrap_err();
    assert!(e.to_string().contains("3 true labels but 2"), "{e}");
    let t = Array3::<u8>::zeros((2, 4, 4));
    let e = fg_ari(
        t.index_axis(ndarray::Axis(0), 0),
        Array3::<f32>::zeros((3, 4, 5)).view(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("resize"), "{e}");
    let mut s = Array3::<f32>::zeros((3, 4, 4));
    s[(2, 1, 3)] = f32::NAN;
    let e = argmax_slots(s.view()).unwrap_err();
    assert!(
        e.to_string().contains("slot 2") && e.to_string().contains("row 1, column 3"),
        "{e}"
    );
    assert!(argmax_slots(Array3::<f32>::zeros((0, 2, 2)).view()).is_err());
    let e = fg_ari_frames(t.view(), Array4::<f32>::zeros((3, 2, 4, 4)).view()).unwrap_err();
    assert!(e.to_string().contains("2 true masks but 3"), "{e}");
    let e = fg_ari_frames(
        Array3::<u8>::zeros((0, 4, 4)).view(),
        Array4::<f32>::zeros((0, 2, 4, 4)).view(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("no frames"), "{e}");
    // a bad frame is named
    let mut s4 = Array4::<f32>::zeros((2, 2, 4, 4));
    s4[(1, 0, 0, 0)] = f32::INFINITY;
    let e = fg_ari_frames(t.view(), s4.view()).unwrap_err();
    assert!(format!("{e:#}").contains("frame 1"), "{e:#}");
}

#[test]
fn masks_are_upsampled_as_torch_interpolates_them() {
    // 2 slots on a 3 × 4 grid to 5 × 7; the expected values are PyTorch's
    // F.interpolate(m[:, None], size=(5, 7), mode="bilinear", align_corners=False) in float32
    let m = Array3::from_shape_fn((2, 3, 4), |(s, y, x)| {
        ((s * 7 + y * 3 + x * 5) % 11) as f32 / 10.0
    });
    #[rustfmt::skip]
    let want: [[f32; 35]; 2] = [
        [0.0, 0.1785714, 0.4642857, 0.7500001, 0.9571427, 0.6142856, 0.4, 0.12, 0.2985714,
         0.5842857, 0.65, 0.6685713, 0.5771428, 0.52, 0.3, 0.4785714, 0.7642857, 0.4999999,
         0.2357144, 0.5214286, 0.7, 0.48, 0.4228571, 0.3314285, 0.35, 0.4157144, 0.7014287, 0.88,
         0.6, 0.3857143, 0.0428571, 0.2500001, 0.5357143, 0.8214287, 1.0],
        [0.7, 0.4857142, 0.1428571, 0.3500001, 0.5571427, 0.2142856, 0.0, 0.82, 0.6057142,
         0.2628571, 0.4700001, 0.6771427, 0.3342856, 0.12, 1.0, 0.7857143, 0.4428571, 0.65,
         0.8571427, 0.5142856, 0.3, 0.5199999, 0.5414285, 0.5757143, 0.4999999, 0.4242856,
         0.4585714, 0.48, 0.2, 0.3785714, 0.6642858, 0.3999999, 0.1357144, 0.4214287, 0.6],
    ];
    let got = upsample_masks(m.view(), 5, 7).unwrap();
    assert_eq!(got.dim(), (2, 5, 7));
    for (s, row) in want.iter().enumerate() {
        for (i, w) in row.iter().enumerate() {
            let g = got[(s, i / 7, i % 7)];
            assert!((g - w).abs() < 1e-6, "slot {s} pixel {i}: {g} vs torch {w}");
        }
    }
    // the same size is the identity
    assert_eq!(upsample_masks(m.view(), 3, 4).unwrap(), m);
    assert!(upsample_masks(m.view(), 0, 4).is_err());
}
