//! Fine-tuning steps/s at a given size and batch, for the comparison with PyTorch
//! (benches/bench_finetune.py runs the same step on the same predictor with torch).
//!
//!     RAYON_NUM_THREADS=2 cargo run --release --example finetune_bench -- \
//!         weights/predictor_demo.safetensors 64 v6e 5 [f32|bf16]
//!
//! The step is `BenchStep` of benches/common (what `cargo bench --bench finetune`
//! times). The first step is a warm-up and is not timed. Prints steps/s.

use anyhow::{Context, Result};

#[path = "../benches/common/mod.rs"]
mod common;
use common::BenchStep;

fn main() -> Result<()> {
    ljepa_kernels::prepare_process();
    let a: Vec<String> = std::env::args().collect();
    let path = a
        .get(1)
        .context("usage: finetune_bench PREDICTOR [BATCH] [v6b|v6e|v6f] [STEPS] [f32|bf16]")?;
    let batch: usize = a.get(2).map(|s| s.parse()).transpose()?.unwrap_or(64);
    let variant = a.get(3).map(String::as_str).unwrap_or("v6e");
    let steps: usize = a.get(4).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let precision: libero_jepa::models::ops::Precision = match a.get(5) {
        Some(s) => s.parse().map_err(anyhow::Error::msg)?,
        None => Default::default(),
    };
    let mut bench =
        BenchStep::new(std::path::Path::new(path), batch, variant)?.with_precision(precision);
    let mut times = vec![];
    for i in 0..=steps {
        let t = bench.step()?;
        eprintln!(
            "  losses (forwards) {:.3} s, backward {:.3} s, norm + AdamW + EMA {:.3} s",
            t.losses, t.backward, t.update
        );
        eprintln!(
            "step {i}: {:.3} s, loss {:.4}, grad norm {:.3}",
            t.total, t.loss, t.grad_norm
        );
        if i > 0 {
            times.push(t.total);
        }
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    println!(
        "rust {} {variant} batch {batch}: {:.3} steps/s ({mean:.3} s/step over {} steps, threads {})",
        precision.name(),
        1.0 / mean,
        times.len(),
        candle_core::utils::get_num_threads()
    );
    Ok(())
}
