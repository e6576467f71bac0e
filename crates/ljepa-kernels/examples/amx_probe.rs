//! One bf16 GEMM shape on the best bf16 kernel of this CPU (AMX where present), weight packed
//! ahead, GFLOP/s at the best of `reps` calls: for judging a change to the kernel on one shape.
//! Run it interleaved with the binary of the other variant; this host's speed drifts between
//! minutes.
//!
//! `cargo run --release -p ljepa-kernels --example amx_probe -- M N K REPS`; threads:
//! `RAYON_NUM_THREADS`.

use ljepa_kernels::gemm::{gemm_wt_bf16, Epilogue, PackedWeightBf16};
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let [m, n, k, reps] = args[..] else {
        eprintln!("usage: amx_probe M N K REPS");
        std::process::exit(2);
    };
    if ljepa_kernels::gemm::Bf16Kernel::best().is_none() {
        eprintln!("no bf16 kernel on this CPU (needs AVX-512)");
        std::process::exit(1);
    }
    let x: Vec<f32> = (0..m * k)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
        .collect();
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i * 104729) % 1000) as f32 * 1e-3 - 0.5)
        .collect();
    let packed = PackedWeightBf16::new(&w, n, k);
    let mut out = vec![0f32; m * n];
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        gemm_wt_bf16(&x, &packed, m, n, k, Epilogue::None, &mut out);
        best = best.min(t.elapsed().as_secs_f64());
    }
    let rate = 2.0 * (m * n * k) as f64 / best / 1e9;
    println!("{m}x{n}x{k} {}: {rate:.0} GFLOP/s", packed.kernel().name());
}
