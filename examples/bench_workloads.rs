//! The Rust side of `benches/bench_compare.py`: runs the issue-6 workloads at full model size on
//! CPU and prints one JSON object per workload (wall seconds of every repeat and CPU seconds per
//! repeat, from /proc/self/stat, which other load on the machine does not inflate).
//!
//! `cargo run --release --example bench_workloads -- [--reps N] [--only a,b,...] [--dtype f32|bf16]`
//! (`--dtype`: the models' matrix-product precision, as `ljepa --dtype`; for the fine-tuning
//! step, as `finetune --dtype`: mixed precision.)
//! Thread count: `RAYON_NUM_THREADS` (candle's CPU ops run on rayon's global pool).
//! `LJEPA_NO_MALLOPT=1` leaves glibc's allocator settings alone (to measure that lever).

#[path = "../benches/common/mod.rs"]
mod common;

use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use libero_jepa::data::libero::{apply_flip, Flip};
use libero_jepa::data::preprocess::preprocess_rgb;
use libero_jepa::eval::rollout::{
    condition_actions, rollout, ActionCondition, ActionStats, Actions, RolloutOptions,
};
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::models::ops::Precision;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::planning::{self, CemOptions, CostOptions, Goal, PlanCost, PlanHistory};
use libero_jepa::util::seeded_normal;

/// (workload, trajectories, history frames, predicted frames, conditions)
type RolloutWorkload<'a> = (
    &'a str,
    usize,
    usize,
    usize,
    &'a [(&'a str, ActionCondition)],
);

fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap()
        .split_whitespace()
        .collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / 100.0
}

/// One warm-up call, then `reps` timed ones.
fn measure(name: &str, items: usize, unit: &str, reps: usize, mut f: impl FnMut()) {
    f();
    let c0 = cpu_seconds();
    let walls: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    let cpu = (cpu_seconds() - c0) / reps as f64;
    println!(
        "{{\"workload\":\"{name}\",\"items\":{items},\"unit\":\"{unit}\",\"wall_s\":{walls:?},\"cpu_s\":{cpu:.4}}}"
    );
}

fn main() {
    ljepa_kernels::prepare_process();
    let mut reps = 5usize;
    let mut only: Option<Vec<String>> = None;
    let mut precision = Precision::F32;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--reps" => reps = args.next().unwrap().parse().unwrap(),
            "--only" => only = Some(args.next().unwrap().split(',').map(String::from).collect()),
            "--dtype" => precision = args.next().unwrap().parse().unwrap(),
            other => panic!("unknown argument {other}"),
        }
    }
    let want = |w: &str| {
        only.as_ref()
            .is_none_or(|o| o.iter().any(|x| w.starts_with(x.as_str())))
    };
    let dev = Device::Cpu;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));

    let mut model = Cjepa::load(&root.join("weights/predictor_demo.safetensors"), &dev).unwrap();
    model.set_precision(precision);
    let c = model.cfg.clone();
    let (th, s, n, d) = (c.history, c.tokens_per_frame, c.num_slots, c.slot_dim);
    for b in [1usize, 32, 300] {
        let name = format!("predictor_forward_b{b}");
        if !want(&name) {
            continue;
        }
        let x = seeded_normal(10, &[b, th, s, d], &dev).unwrap();
        // batch 1: 30× the repeats (as bench_compare.py's repeat_factor), a forward being
        // ~5-10 ms, too short for a best of a few on a shared host
        let r = if b == 1 { reps * 30 } else { reps };
        measure(&name, b, "forwards/s", r, || {
            model.predictor.forward_inference(&x, None).unwrap();
        });
    }

    let stats = ActionStats {
        mean: vec![0.0; c.action_width()],
        std: vec![1.0; c.action_width()],
    };
    // (workload, trajectories, history frames, predicted frames, conditions)
    let rollouts: [RolloutWorkload; 2] = [
        (
            "rollout_100x10",
            100,
            th,
            10,
            &[
                ("gt", ActionCondition::Gt),
                ("random", ActionCondition::Random { seed: 1 }),
                ("shuffled", ActionCondition::Shuffled { seed: 2 }),
            ],
        ),
        // CEM (docs/cjepa.md §5): one observed frame, 300 candidates, horizon 5
        ("cem_300x5", 300, 1, 5, &[("gt", ActionCondition::Gt)]),
    ];
    for (base, b, h, steps, conds) in rollouts {
        let hist = seeded_normal(20, &[b, h, n, d], &dev).unwrap();
        let proprio = seeded_normal(21, &[b, h, c.proprio_dim], &dev).unwrap();
        let gt = seeded_normal(22, &[b, h + steps - 1, c.action_width()], &dev).unwrap();
        let opts = RolloutOptions {
            steps,
            stride: 1,
            reorder: true,
        };
        for (cname, cond) in conds {
            let name = format!("{base}_{cname}");
            if !want(&name) {
                continue;
            }
            let a = condition_actions(&gt, *cond, h - 1, &stats, c.action_dim, Some(6)).unwrap();
            measure(&name, b, "rollouts/s", reps, || {
                rollout(&model, &hist, Some(Actions::Raw(&a)), Some(&proprio), &opts).unwrap();
            });
        }
    }

    if want("backbone_16_frames") {
        // the DINOv2 backbone alone (what bench_compare.py's public baseline runs through
        // transformers' Dinov2Model)
        let mut enc =
            VideoSaur::load(&root.join("weights/videosaur_demo.safetensors"), &dev).unwrap();
        enc.set_precision(precision);
        let sz = enc.cfg.image_size;
        let frames = seeded_normal(1, &[16, 3, sz, sz], &dev).unwrap();
        measure("backbone_16_frames", 16, "frames/s", reps.min(3), || {
            enc.backbone_features(&frames).unwrap();
        });
    }

    if want("encode_16_frames") {
        let mut enc =
            VideoSaur::load(&root.join("weights/videosaur_demo.safetensors"), &dev).unwrap();
        enc.set_precision(precision);
        let (t, sz) = (16, enc.cfg.image_size);
        let frames = seeded_normal(1, &[1, t, 3, sz, sz], &dev).unwrap();
        let noise = seeded_normal(2, &[1, enc.cfg.num_slots, enc.cfg.slot_dim], &dev).unwrap();
        measure("encode_16_frames", t, "frames/s", reps.min(3), || {
            enc.encode(&frames, &noise, EncodeOptions::default())
                .unwrap();
        });
    }

    // the library calls the Python package makes (benches/python_boundary.py times the same
    // work through `import ljepa` and prints the ratio): `Cjepa::predict` on slots, actions and
    // proprio; a 16-frame clip from uint8 RGB (flip, preprocessing, encode); one CEM plan
    for b in [1usize, 32] {
        let name = format!("predict_b{b}");
        if !want(&name) {
            continue;
        }
        let slots = seeded_normal(30, &[b, th, n, d], &dev).unwrap();
        let acts = seeded_normal(31, &[b, th, c.action_width()], &dev).unwrap();
        let prop = seeded_normal(32, &[b, th, c.proprio_dim], &dev).unwrap();
        let r = if b == 1 { reps * 30 } else { reps };
        measure(&name, b, "calls/s", r, || {
            model.predict(&slots, Some(&acts), Some(&prop)).unwrap();
        });
    }
    if want("encode_rgb_16_frames") {
        let mut enc =
            VideoSaur::load(&root.join("weights/videosaur_demo.safetensors"), &dev).unwrap();
        enc.set_precision(precision);
        let (t, side) = (16usize, 128usize);
        let rgb: Vec<u8> = (0..t * side * side * 3)
            .map(|i| (i * 7919 % 251) as u8)
            .collect();
        let cfg = enc.cfg.clone();
        measure("encode_rgb_16_frames", t, "frames/s", reps.min(3), || {
            let mut x = rgb.clone();
            apply_flip(&mut x, (t, side, side), Flip::Vertical);
            let f = preprocess_rgb(
                &x,
                (t, side, side),
                cfg.image_size,
                cfg.image_mean,
                cfg.image_std,
                &dev,
            )
            .unwrap()
            .reshape((1, t, 3, cfg.image_size, cfg.image_size))
            .unwrap();
            let noise = seeded_normal(0, &[1, cfg.num_slots, cfg.slot_dim], &dev).unwrap();
            enc.encode(&f, &noise, EncodeOptions::default()).unwrap();
        });
    }
    if want("plan_cem_64x4") {
        let history = PlanHistory {
            slots: seeded_normal(40, &[1, n, d], &dev).unwrap(),
            actions: None,
            proprio: Some(seeded_normal(41, &[1, c.proprio_dim], &dev).unwrap()),
        };
        let goal = Goal {
            slots: seeded_normal(42, &[n, d], &dev).unwrap(),
            proprio: Some(seeded_normal(43, &[c.proprio_dim], &dev).unwrap()),
        };
        let opts = CemOptions {
            samples: 64,
            iterations: 4,
            elites: 8,
            horizon: 5,
            width: c.action_width(),
            init_std: 1.0,
            seed: 0,
        };
        measure("plan_cem_64x4", 1, "plans/s", reps.min(3), || {
            let cost = PlanCost::new(&model, &history, &goal, 5, CostOptions::default()).unwrap();
            planning::plan(&cost, &opts, None, 300, false).unwrap();
        });
    }

    if want("finetune_step_b64_v6e") {
        let mut step =
            common::BenchStep::new(&root.join("weights/predictor_demo.safetensors"), 64, "v6e")
                .unwrap()
                .with_precision(precision);
        measure("finetune_step_b64_v6e", 1, "steps/s", reps.min(3), || {
            step.step().unwrap();
        });
    }
}
