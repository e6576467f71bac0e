//! One fine-tuning step at full size, batch 64 (the LIBERO-JEPA demo predictor, v6e: H-MSE +
//! contrastive, dropout on, AdamW with two groups, EMA) on CPU, in steps/s. Needs
//! `just demo-weights`. A step takes seconds, so criterion takes its minimum of 10 samples.
//!
//! `cargo bench --bench finetune`; threads from `RAYON_NUM_THREADS`.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

mod common;
use common::BenchStep;

fn bench_finetune(cr: &mut Criterion) {
    let path = common::demo_weights("predictor_demo.safetensors");
    let mut g = cr.benchmark_group("finetune_step");
    g.sample_size(10)
        .warm_up_time(std::time::Duration::from_secs(1))
        .measurement_time(std::time::Duration::from_secs(60))
        .throughput(Throughput::Elements(1));
    let variant = "v6e";
    let mut step = BenchStep::new(&path, 64, variant).unwrap();
    g.bench_function(format!("{variant}_batch_64"), |bn| {
        bn.iter(|| step.step().unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_finetune);
criterion_main!(benches);
