//! Predictor throughput at full size (LIBERO-JEPA demo weights: 7 slots × 128, T_h 5, T_p 3,
//! depth 6, 16 heads, MLP 2048) on CPU. Needs `just demo-weights`. Criterion's elements/s is the
//! natural unit of each group: forwards/s (samples), rollouts/s (trajectories or CEM candidates).
//!
//! `cargo bench --bench predictor [-- <filter>]`; threads from `RAYON_NUM_THREADS`.

mod common;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use libero_jepa::eval::rollout::{
    condition_actions, rollout, ActionCondition, ActionStats, Actions, RolloutOptions,
};
use libero_jepa::models::cjepa::Cjepa;
use libero_jepa::util::seeded_normal;

fn model() -> Cjepa {
    let path = common::demo_weights("predictor_demo.safetensors");
    Cjepa::load(&path, &Device::Cpu).unwrap()
}

struct RolloutInputs {
    history: Tensor,
    proprio: Tensor,
    gt: Tensor,
}

fn inputs(m: &Cjepa, b: usize, history: usize, steps: usize) -> RolloutInputs {
    let c = &m.cfg;
    let dev = Device::Cpu;
    RolloutInputs {
        history: seeded_normal(20, &[b, history, c.num_slots, c.slot_dim], &dev).unwrap(),
        proprio: seeded_normal(21, &[b, history, c.proprio_dim], &dev).unwrap(),
        gt: seeded_normal(22, &[b, history + steps - 1, c.action_width()], &dev).unwrap(),
    }
}

fn bench_predictor(cr: &mut Criterion) {
    let m = model();
    let c = m.cfg.clone();
    let mut g = cr.benchmark_group("predictor_forward");
    g.sample_size(10);
    for b in [1usize, 32, 300] {
        let x = seeded_normal(
            10,
            &[b, c.history, c.tokens_per_frame, c.slot_dim],
            &Device::Cpu,
        )
        .unwrap();
        g.throughput(Throughput::Elements(b as u64));
        g.bench_function(format!("batch_{b}"), |bn| {
            bn.iter(|| m.predictor.forward_inference(&x, None).unwrap())
        });
    }
    g.finish();

    // identity statistics: the inputs are already "normalised"
    let stats = ActionStats {
        mean: vec![0.0; c.action_width()],
        std: vec![1.0; c.action_width()],
    };
    let steps = 10;
    let opts = RolloutOptions {
        steps,
        stride: 1,
        reorder: true,
    };
    let inp = inputs(&m, 100, c.history, steps);
    let mut g = cr.benchmark_group("rollout_100x10");
    g.sample_size(10).throughput(Throughput::Elements(100));
    for (name, cond) in [
        ("gt", ActionCondition::Gt),
        ("random", ActionCondition::Random { seed: 1 }),
        ("shuffled", ActionCondition::Shuffled { seed: 2 }),
    ] {
        let a =
            condition_actions(&inp.gt, cond, c.history - 1, &stats, c.action_dim, Some(6)).unwrap();
        g.bench_function(name, |bn| {
            bn.iter(|| {
                rollout(
                    &m,
                    &inp.history,
                    Some(Actions::Raw(&a)),
                    Some(&inp.proprio),
                    &opts,
                )
                .unwrap()
            })
        });
    }
    g.finish();

    // CEM (docs/cjepa.md §5): one observed frame, 300 candidates, horizon 5
    let inp = inputs(&m, 300, 1, 5);
    let opts = RolloutOptions {
        steps: 5,
        stride: 1,
        reorder: true,
    };
    let mut g = cr.benchmark_group("cem");
    g.sample_size(10).throughput(Throughput::Elements(300));
    g.bench_function("candidates_300_horizon_5", |bn| {
        bn.iter(|| {
            rollout(
                &m,
                &inp.history,
                Some(Actions::Raw(&inp.gt)),
                Some(&inp.proprio),
                &opts,
            )
            .unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench_predictor);
criterion_main!(benches);
