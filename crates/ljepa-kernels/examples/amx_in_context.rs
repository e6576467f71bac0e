//! Why the AMX GEMM runs below its peak inside the DINOv2 backbone (docs/kernels.md §8): three
//! measurements, one thread unless `RAYON_NUM_THREADS` says otherwise.
//!
//! * `layers [FRAMES]`: the ops of a DINOv2-S/14 layer under bf16 (LayerNorm, qkv, the wide-head
//!   attention, dense with the residual, the fused MLP) on FRAMES × 197 rows, over 12 layers of
//!   seeded weights, each op timed where it runs, with fresh output buffers as the model has.
//! * `gap SPIN_US`: the qkv GEMM (8 frames' rows) called back to back after SPIN_US µs of scalar
//!   work, 20 times; prints the first calls' times (how long the tiles take to get back to
//!   speed after a stretch without tile instructions).
//! * `overlap`: register-only `tdpbf16ps` beside vector load-FMA-stores, alone and interleaved
//!   (whether the two kinds of work overlap on one core).
//!
//! `cargo run --release -p ljepa-kernels --example amx_in_context -- layers 8`

use std::hint::black_box;
use std::time::Instant;

use ljepa_kernels::alloc::output_buffer;
use ljepa_kernels::gemm::{
    gemm_wt_bf16, residual_mlp_bf16, wide_head_attention_bf16, Epilogue, PackedWeightBf16,
};
use ljepa_kernels::rows::{layer_norm_rows, RowNorm};

const TOKENS: usize = 197;
const D: usize = 384;
const HIDDEN: usize = 1536;
const HEADS: usize = 6;
const LAYERS: usize = 12;

/// `println!` that ends the probe quietly when stdout is closed (`… | head`) instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stdout(), $($arg)*).is_err() {
            std::process::exit(0);
        }
    }};
}

fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) as f32 * scale
        })
        .collect()
}

fn packed(n: usize, k: usize, seed: u64) -> PackedWeightBf16 {
    PackedWeightBf16::new(&values(n * k, seed, 0.1), n, k)
}

fn gflops(flop: f64, secs: f64) -> f64 {
    flop / secs / 1e9
}

fn layers(frames: usize) {
    let m = frames * TOKENS;
    let qkv: Vec<_> = (0..LAYERS)
        .map(|i| packed(3 * D, D, 10 + i as u64))
        .collect();
    let dense: Vec<_> = (0..LAYERS).map(|i| packed(D, D, 30 + i as u64)).collect();
    let fc1: Vec<_> = (0..LAYERS)
        .map(|i| packed(HIDDEN, D, 50 + i as u64))
        .collect();
    let fc2: Vec<_> = (0..LAYERS)
        .map(|i| packed(D, HIDDEN, 70 + i as u64))
        .collect();
    let x = values(m * D, 1, 2.0);
    let (bias3, bias1, bias) = (vec![0.01; 3 * D], vec![0.01; HIDDEN], vec![0.01; D]);
    let ones = vec![1.0; D];
    let norm = RowNorm {
        weight: &ones,
        bias: &bias,
        eps: 1e-6,
    };
    // [LayerNorm, qkv, attention, dense, MLP], seconds over the 12 layers; the best of 3 passes
    let mut best = [f64::INFINITY; 5];
    for _ in 0..4 {
        let mut t = [0f64; 5];
        for i in 0..LAYERS {
            let clock = Instant::now();
            let mut h = output_buffer(m * D);
            layer_norm_rows(&x, D, norm, &mut h);
            t[0] += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let mut y = output_buffer(m * 3 * D);
            gemm_wt_bf16(&h, &qkv[i], m, 3 * D, D, Epilogue::None, &mut y);
            t[1] += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let mut o = output_buffer(m * D);
            wide_head_attention_bf16(&y, &bias3, (frames, TOKENS), HEADS, &mut o);
            t[2] += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let mut x2 = output_buffer(m * D);
            let residual = Epilogue::BiasResidual {
                bias: &bias,
                residual: &x,
            };
            gemm_wt_bf16(&o, &dense[i], m, D, D, residual, &mut x2);
            t[3] += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let mut x3 = output_buffer(m * D);
            residual_mlp_bf16(&x2, m, norm, &fc1[i], &bias1, &fc2[i], &bias, &mut x3);
            t[4] += clock.elapsed().as_secs_f64();
            black_box(&x3);
        }
        for (b, t) in best.iter_mut().zip(t) {
            *b = b.min(t);
        }
    }
    let flop = |n: usize, k: usize| 2.0 * (m * n * k * LAYERS) as f64;
    let attention = 4.0 * (frames * HEADS * TOKENS * TOKENS * (D / HEADS) * LAYERS) as f64;
    let total: f64 = best.iter().sum();
    out!(
        "{frames} frames, {LAYERS} layers: {:.1} ms ({:.1} frames/s)",
        total * 1e3,
        frames as f64 / total
    );
    out!("  layernorm  {:7.1} ms", best[0] * 1e3);
    for (name, t, f) in [
        ("qkv", best[1], flop(3 * D, D)),
        ("attention", best[2], attention),
        ("dense", best[3], flop(D, D)),
        ("mlp", best[4], 2.0 * flop(HIDDEN, D)),
    ] {
        out!(
            "  {name:10} {:7.1} ms {:6.0} GFLOP/s",
            t * 1e3,
            gflops(f, t)
        );
    }
}

fn gap(spin_us: u128) {
    let m = 8 * TOKENS;
    let w = packed(3 * D, D, 10);
    let x = values(m * D, 1, 1.0);
    let mut out = vec![0f32; m * 3 * D];
    let calls = 12;
    let mut mean = vec![0f64; calls];
    let rounds = 20;
    for _ in 0..rounds {
        let clock = Instant::now();
        let mut a = 1u64;
        while clock.elapsed().as_micros() < spin_us {
            for _ in 0..100 {
                a = a.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            }
        }
        black_box(a);
        for t in mean.iter_mut() {
            let clock = Instant::now();
            gemm_wt_bf16(&x, &w, m, 3 * D, D, Epilogue::None, &mut out);
            *t += clock.elapsed().as_secs_f64() / rounds as f64;
        }
    }
    let flop = 2.0 * (m * 3 * D * D) as f64;
    out!(
        "{m} x {} x {D} after {spin_us} us of scalar work (mean of {rounds}):",
        3 * D
    );
    for (i, t) in mean.iter().enumerate() {
        out!(
            "  call {i:2}: {:7.0} us {:6.0} GFLOP/s",
            t * 1e6,
            gflops(flop, *t)
        );
    }
}

#[cfg(target_arch = "x86_64")]
fn overlap() {
    use std::arch::asm;
    use std::arch::x86_64::*;

    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);
    let mut c = [0u8; 64];
    c[0] = 1;
    for t in 0..8 {
        c[16 + 2 * t] = 64;
        c[48 + t] = 16;
    }
    let config = TileConfig(c);

    /// `steps` × four `tdpbf16ps` on registers, then `passes` × 64 vector load-FMA-stores.
    #[target_feature(enable = "avx512f")]
    unsafe fn work(steps: usize, passes: usize, buf: &mut [f32]) {
        for _ in 0..steps {
            asm!(
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                options(nostack, nomem)
            );
        }
        let b = _mm512_set1_ps(1.0001);
        for _ in 0..passes {
            for c in buf.chunks_exact_mut(16) {
                let v = _mm512_loadu_ps(c.as_ptr());
                _mm512_storeu_ps(c.as_mut_ptr(), _mm512_fmadd_ps(v, b, b));
            }
        }
    }

    let mut buf = vec![0f32; 1024];
    // SAFETY: AMX checked by the caller; palette 1 with 16 × 64-byte tiles is valid on every
    // AMX CPU, and the tiles are released before returning.
    unsafe {
        asm!("ldtilecfg [{}]", "tilezero tmm4", "tilezero tmm5", "tilezero tmm6", "tilezero tmm7",
             in(reg) config.0.as_ptr(), options(nostack, readonly));
    }
    for (steps, passes) in [(12, 0), (0, 1), (12, 1), (0, 4), (12, 4)] {
        let mut best = f64::INFINITY;
        for _ in 0..20 {
            let clock = Instant::now();
            for _ in 0..2000 {
                // SAFETY: tiles configured above; AVX-512 comes with AMX
                unsafe { work(steps, passes, &mut buf) }
            }
            best = best.min(clock.elapsed().as_secs_f64() / 2000.0);
        }
        out!(
            "{:2} tdpbf16ps, {:3} vector load-FMA-stores: {:6.1} ns",
            4 * steps,
            64 * passes,
            best * 1e9
        );
    }
    // SAFETY: back to the init state
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}

fn main() {
    ljepa_kernels::prepare_process();
    let args: Vec<String> = std::env::args().skip(1).collect();
    if !ljepa_kernels::cpu::has_amx_bf16() {
        eprintln!("no AMX on this CPU");
        std::process::exit(1);
    }
    let num = |i: usize, default: usize| {
        args.get(i)
            .map(|a| a.parse::<usize>())
            .unwrap_or(Ok(default))
    };
    match (args.first().map(String::as_str), num(1, 8)) {
        (Some("layers"), Ok(frames)) if frames > 0 => layers(frames),
        (Some("gap"), Ok(spin)) => gap(spin as u128),
        #[cfg(target_arch = "x86_64")]
        (Some("overlap"), _) => overlap(),
        _ => {
            eprintln!("usage: amx_in_context layers [FRAMES] | gap SPIN_US | overlap");
            std::process::exit(2);
        }
    }
}
