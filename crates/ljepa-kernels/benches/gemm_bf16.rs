//! The bf16 GEMM (AMX, AVX512-BF16) against the f32 small GEMM at the model's shapes, in GFLOP/s
//! (criterion's "elem/s" is FLOP/s: 2·m·n·k per call), each weight packed ahead as the models
//! do. After each shape's group, the best call's rate as a fraction of the AMX bf16 peak that
//! this machine measures first: `tdpbf16ps` on registers alone (no loads), one thread, times
//! the pool's threads — the ceiling of the tile unit, not a datasheet figure.
//!
//! `cargo bench -p ljepa-kernels --bench gemm_bf16`; threads: `RAYON_NUM_THREADS`.

use std::cell::Cell;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ljepa_kernels::cpu::{has_amx_bf16, has_avx512};
use ljepa_kernels::gemm::{
    gemm_wt, gemm_wt_bf16, Bf16Kernel, Epilogue, PackedWeight, PackedWeightBf16, Weights,
};

/// FLOP/s of `tdpbf16ps` on one thread, tiles only: 4 independent accumulators (tmm0–3) so the
/// instruction's latency is hidden, 16·16·32·2 FLOP each.
fn amx_peak_one_thread() -> Option<f64> {
    if !has_amx_bf16() {
        return None;
    }
    let mut cfg = [0u8; 64];
    cfg[0] = 1;
    for t in 0..8 {
        cfg[16 + 2 * t] = 64;
        cfg[48 + t] = 16;
    }
    let zeros = vec![0u16; 16 * 32];
    let rounds = 200_000u64;
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        // SAFETY: AMX checked (and the tile data granted) by has_amx_bf16; the loads read
        // 1 KB from `zeros` with a 64-byte stride.
        unsafe {
            std::arch::asm!(
                "ldtilecfg [{cfg}]",
                "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
                "tileloadd tmm4, [{z} + {s}*1]",
                "tileloadd tmm5, [{z} + {s}*1]",
                "tileloadd tmm6, [{z} + {s}*1]",
                "tileloadd tmm7, [{z} + {s}*1]",
                "3:",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "dec {n}",
                "jnz 3b",
                "tilerelease",
                cfg = in(reg) cfg.as_ptr(),
                z = in(reg) zeros.as_ptr(),
                s = in(reg) 64usize,
                n = inout(reg) rounds => _,
                options(nostack),
            );
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    Some(rounds as f64 * 4.0 * 16.0 * 16.0 * 32.0 * 2.0 / best)
}

fn values(len: usize, seed: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 - 1001.0) / 1001.0)
        .collect()
}

fn bench(c: &mut Criterion) {
    if !has_avx512() {
        eprintln!("no AVX-512 here: neither the f32 small GEMM nor a bf16 kernel runs");
        return;
    }
    let threads = rayon::current_num_threads();
    let peak = amx_peak_one_thread();
    match peak {
        Some(p) => eprintln!(
            "AMX bf16 peak (tdpbf16ps on registers): {:.0} GFLOP/s per thread, {:.0} at {threads} threads",
            p / 1e9,
            p * threads as f64 / 1e9
        ),
        None => eprintln!("no AMX here: no peak to compare with"),
    }
    // predictor batch 32 (2304 tokens) and a DINOv2 group of 8 frames (1576 tokens)
    let shapes = [
        ("pred_b32_qkv", 2304, 384, 128),
        ("pred_b32_fc1", 2304, 2048, 128),
        ("pred_b32_fc2", 2304, 128, 2048),
        ("dino8_qkv", 1576, 1152, 384),
        ("dino8_fc1", 1576, 1536, 384),
        ("dino8_fc2", 1576, 384, 1536),
        ("square_1024", 1024, 1024, 1024),
    ];
    for (name, m, n, k) in shapes {
        let x = values(m * k, 1);
        let w = values(n * k, 2);
        let flops = 2.0 * (m * n * k) as f64;
        let mut out = vec![0f32; m * n];
        let mut group = c.benchmark_group(format!("gemm/{name}"));
        group.throughput(Throughput::Elements(flops as u64));
        group
            .sample_size(20)
            .measurement_time(Duration::from_secs(3));
        let best: Cell<Vec<(&str, f64)>> = Cell::new(Vec::new());
        let mut timed = |label: &'static str, f: &mut dyn FnMut(&mut [f32])| {
            let mut fastest = f64::INFINITY;
            group.bench_function(label, |b| {
                b.iter_custom(|iters| {
                    let t = Instant::now();
                    for _ in 0..iters {
                        f(&mut out);
                    }
                    let d = t.elapsed();
                    fastest = fastest.min(d.as_secs_f64() / iters as f64);
                    d
                })
            });
            let mut v = best.take();
            v.push((label, fastest));
            best.set(v);
        };
        let p32 = PackedWeight::new(&w, n, k);
        timed("f32", &mut |o| {
            gemm_wt(&x, Weights::Packed(&p32), m, n, k, Epilogue::None, o)
        });
        for kernel in [Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16] {
            if !kernel.available() {
                continue;
            }
            let pb = PackedWeightBf16::for_kernel(kernel, &w, n, k);
            timed(kernel.name(), &mut |o| {
                gemm_wt_bf16(&x, &pb, m, n, k, Epilogue::None, o)
            });
        }
        group.finish();
        for (label, s) in best.take() {
            let rate = flops / s;
            let frac = peak
                .map(|p| {
                    format!(
                        ", {:.1} % of the AMX peak",
                        100.0 * rate / (p * threads as f64)
                    )
                })
                .unwrap_or_default();
            eprintln!("{name} {label}: best {:.1} GFLOP/s{frac}", rate / 1e9);
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
