//! `x·Wᵀ` at the predictor's and the encoder's shapes: `small_gemm` (with its bias epilogue,
//! packing during the call and packed ahead) against the `gemm` crate (the matmul alone), in GFLOP/s at the best of many calls, so a
//! change to either kernel can be judged without a whole forward's noise.
//!
//! The last column is the bf16 GEMM (`gemm_wt_bf16`, weight packed ahead, on the best bf16
//! kernel of this CPU), and its ratio to the f32 packed column.
//!
//! `cargo run --release --example gemm_shapes -- [--reps N]`; threads: `RAYON_NUM_THREADS`.

use std::time::Instant;

use ljepa_kernels::gemm::{self as small_gemm, Bf16Kernel, Epilogue, PackedWeight, Weights};
use ljepa_kernels::gemm::{gemm_wt_bf16, PackedWeightBf16};

fn best_seconds(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let mut reps = 200usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--reps" => reps = args.next().unwrap().parse().unwrap(),
            other => panic!("unknown argument {other}"),
        }
    }
    if !small_gemm::small_gemm_available() {
        eprintln!("this CPU has neither AVX-512 nor AVX2 + FMA: small_gemm does not run here");
        return;
    }
    let threads = rayon::current_num_threads();
    let tile = if ljepa_kernels::cpu::has_avx512() {
        "AVX-512"
    } else {
        "AVX2 + FMA"
    };
    // the bf16 column where this CPU has a bf16 GEMM (AVX-512 at least)
    let bf16 = Bf16Kernel::best();
    println!(
        "threads {threads}, f32 tile {tile}, bf16 kernel {}",
        bf16.map_or("none", |k| k.name())
    );
    println!(
        "{:<28} {:>10} {:>10} {:>10} {:>7} {:>10} {:>7}",
        "m × n × k", "small GF/s", "packed", "gemm GF/s", "ratio", "bf16 GF/s", "÷packed"
    );
    // predictor b1 / b32 (72 / 2304 tokens): qkv, out-proj, fc1, fc2; DINOv2 frame (197 tokens)
    let shapes = [
        ("pred b1 qkv", 72, 384, 128),
        ("pred b1 out", 72, 128, 128),
        ("pred b1 fc1", 72, 2048, 128),
        ("pred b1 fc2", 72, 128, 2048),
        ("pred b32 fc1", 2304, 2048, 128),
        ("pred b32 fc2", 2304, 128, 2048),
        ("dino qkv", 197, 1152, 384),
        ("dino fc1", 197, 1536, 384),
        ("dino fc2", 197, 384, 1536),
        // an encoder thread's group of 8 frames
        ("dino×8 qkv", 1576, 1152, 384),
        ("dino×8 fc1", 1576, 1536, 384),
        ("dino×8 fc2", 1576, 384, 1536),
    ];
    for (name, m, n, k) in shapes {
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i % 97) as f32 - 48.0) / 97.0)
            .collect();
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i % 89) as f32 - 44.0) / 89.0)
            .collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 / n as f32).collect();
        let mut out = vec![0f32; m * n];
        let flops = 2.0 * (m * n * k) as f64;
        let ours = best_seconds(reps, || {
            small_gemm::gemm_wt(&x, Weights::Rows(&w), m, n, k, Epilogue::Bias(&b), &mut out)
        });
        let packed = PackedWeight::new(&w, n, k);
        let ours_packed = best_seconds(reps, || {
            small_gemm::gemm_wt(
                &x,
                Weights::Packed(&packed),
                m,
                n,
                k,
                Epilogue::Bias(&b),
                &mut out,
            )
        });
        let theirs = best_seconds(reps, || {
            small_gemm::gemm_crate_wt(&x, &w, m, n, k, &mut out)
        });
        let ours_bf16 = match bf16 {
            Some(_) => {
                let packed_bf16 = PackedWeightBf16::new(&w, n, k);
                best_seconds(reps, || {
                    gemm_wt_bf16(&x, &packed_bf16, m, n, k, Epilogue::Bias(&b), &mut out)
                })
            }
            None => f64::NAN,
        };
        println!(
            "{:<28} {:>10.1} {:>10.1} {:>10.1} {:>7.2} {:>10.1} {:>7.2}",
            format!("{name} {m}×{n}×{k}"),
            flops / ours / 1e9,
            flops / ours_packed / 1e9,
            flops / theirs / 1e9,
            theirs / ours,
            flops / ours_bf16 / 1e9,
            ours_packed / ours_bf16
        );
    }
}
