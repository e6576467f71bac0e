//! The committed pretrained demo predictor (weights/predictor_demo.safetensors, made from
//! weights/predictor_demo_trained.safetensors) beats copying the last frame on demos no training
//! saw: `ljepa synth` of a seed that neither the encoder's nor the predictor's training used,
//! extracted by the demo encoder, scored by `ljepa report` on its test split (one demo per task).
//! The pretraining's own test split (20 trajectories of `synth --seed 100`) is what `just
//! demo-predictor` measures (docs/models.md §3.8); extracting its 200 demos takes minutes, these
//! 20 take seconds.

mod common;

use common::*;
use serde_json::Value;

/// 10 tasks × 2 demos; the extractor keeps the last ⌈10 %⌉ of each task's demos (one) as test.
const UNSEEN: &[&str] = &synth_set("10", "2", "4321");

/// (mean, lo, hi) of one estimate of the report's horizon-`k` row.
fn estimate(report: &Value, k: u64, what: &str) -> (f64, f64, f64) {
    let row = report["results"]
        .as_array()
        .expect("results")
        .iter()
        .find(|r| r["horizon"].as_u64() == Some(k))
        .unwrap_or_else(|| panic!("no horizon {k} in the report"));
    let e = &row["estimates"][what];
    let f = |key: &str| e[key].as_f64().unwrap_or_else(|| panic!("{what}.{key}"));
    (f("mean"), f("lo"), f("hi"))
}

#[test]
fn pretrained_demo_predictor_beats_persistence_on_unseen_demos() {
    let (encoder, predictor) = (
        root().join("weights/videosaur_demo.safetensors"),
        root().join("weights/predictor_demo.safetensors"),
    );
    for p in [&encoder, &predictor] {
        assert!(
            p.exists(),
            "{} is missing: run `just demo-weights`",
            p.display()
        );
    }
    let dir = shared_test_dir("unseen");
    let slots = synth_and_extract(&dir, UNSEEN, &encoder);
    std::fs::remove_dir_all(dir.join("data")).expect("remove the synthetic files");
    let out = dir.join("report");
    let (ok, _, err) = run_ljepa(&[
        "report",
        "--slots",
        slots.to_str().unwrap(),
        "--predictor",
        predictor.to_str().unwrap(),
        "--horizons",
        "10",
        "--seed",
        "0",
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(ok, "report failed: {err}");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let gt = estimate(&report, 10, "gt");
    let copy = estimate(&report, 10, "persistence");
    let delta = estimate(&report, 10, "delta_zero");
    println!(
        "unseen demos, k = 10: GT cos {:.3} [{:.3}, {:.3}], persistence {:.3} [{:.3}, {:.3}], \
         GT - Zero {:+.3} [{:+.3}, {:+.3}]",
        gt.0, gt.1, gt.2, copy.0, copy.1, copy.2, delta.0, delta.1, delta.2
    );
    // better than copying on average (an untrained predictor scores about 0, one that copies
    // ties), and it uses the actions: zero actions predict worse, beyond the interval
    assert!(
        gt.0 > copy.0 + 0.005,
        "GT cos@10 {:.4} does not beat persistence {:.4}",
        gt.0,
        copy.0
    );
    assert!(
        delta.1 > 0.0,
        "GT - Zero at k = 10 has an interval [{:.4}, {:.4}] that reaches 0",
        delta.1,
        delta.2
    );
}
