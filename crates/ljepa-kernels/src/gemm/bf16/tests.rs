//! The bf16 GEMM against a float64 reference of the bf16-rounded inputs, its kernels against
//! each other, and its results against the row count, the row chunking and the thread count.

use super::*;
use crate::on_threads;
use crate::rng::test_values as values;

/// Every kernel this CPU runs (the tests skip the others).
fn kernels() -> Vec<Bf16Kernel> {
    let all = [Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16, Bf16Kernel::F32];
    let here: Vec<_> = all.into_iter().filter(|k| k.available()).collect();
    for k in all {
        if !k.available() {
            eprintln!("skipped here: {} (not on this CPU)", k.name());
        }
    }
    here
}

/// f64 sums of the rounded inputs, and Σ|products| per output (the scale of the f32 error).
fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut sum, mut mag) = (vec![0f64; m * n], vec![0f64; m * n]);
    for r in 0..m {
        for c in 0..n {
            for kk in 0..k {
                let p = round_bf16(x[r * k + kk]) as f64 * round_bf16(w[c * k + kk]) as f64;
                sum[r * n + c] += p;
                mag[r * n + c] += p.abs();
            }
        }
    }
    (sum, mag)
}

fn run(kernel: Bf16Kernel, x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
    let packed = PackedWeightBf16::for_kernel(kernel, w, n, k);
    let mut out = vec![f32::NAN; m * n];
    gemm_wt_bf16(x, &packed, m, n, k, Epilogue::None, &mut out);
    out
}

/// The vector conversion of the activations (`vcvtneps2bf16`) against `bf16_bits`, bit for bit,
/// over every sign and exponent with assorted mantissas (ties, subnormals, NaNs, infinities).
#[cfg(target_arch = "x86_64")]
#[test]
fn vector_conversion_equals_the_scalar_rounding() {
    if !crate::cpu::has_avx512_bf16() {
        eprintln!("skipped: no AVX512-BF16");
        return;
    }
    let mantissas = [
        0u32, 1, 0x7fff, 0x8000, 0x8001, 0x1_8000, 0x7f_ffff, 0x40_0000, 0x12_3456,
    ];
    let src: Vec<f32> = (0..512u32)
        .flat_map(|se| mantissas.iter().map(move |&m| f32::from_bits(se << 23 | m)))
        .collect();
    let mut got = vec![0u16; src.len()];
    convert(&src, &mut got);
    for (i, (&v, &g)) in src.iter().zip(&got).enumerate() {
        assert_eq!(g, bf16_bits(v), "at {i}: {:#010x}", v.to_bits());
    }
}

#[test]
fn rounding_is_to_nearest_even_with_subnormals_flushed() {
    // exactly representable values pass through
    for v in [
        0.0f32,
        -0.0,
        1.0,
        -2.5,
        0.15625,
        f32::INFINITY,
        f32::NEG_INFINITY,
    ] {
        assert_eq!(round_bf16(v).to_bits(), v.to_bits(), "{v}");
    }
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to the even one (1)
    assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
    // 1 + 3·2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: to 1 + 2^-6
    assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
    // just above halfway rounds up
    assert_eq!(
        round_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)),
        1.0 + 2f32.powi(-7)
    );
    // the largest finite f32 rounds to infinity, as in every bf16 conversion
    assert_eq!(round_bf16(f32::MAX), f32::INFINITY);
    // subnormal inputs become signed zeros, even the largest (which would round up to normal)
    assert_eq!(round_bf16(f32::from_bits(0x007f_ffff)).to_bits(), 0);
    assert_eq!(round_bf16(1e-40).to_bits(), 0);
    assert_eq!(round_bf16(-1e-40).to_bits(), 0x8000_0000);
    assert!(round_bf16(f32::NAN).is_nan());
    // the smallest normal stays
    assert_eq!(round_bf16(f32::MIN_POSITIVE), f32::MIN_POSITIVE);
}

/// Each kernel equals the f64 sum of the rounded inputs up to the f32 accumulation error
/// (|error| ≤ K·2⁻²⁴·Σ|products|, the classic bound for a sum of K terms), for shapes with
/// partial tiles, panels and K steps. An unrounded input would miss by ~2⁻⁹ relative.
#[test]
fn matches_a_float64_reference_of_the_rounded_inputs() {
    for &(m, n, k) in &[
        (1, 32, 16),
        (5, 7, 3),
        (13, 45, 37),
        (17, 33, 64),
        (72, 384, 128),
        (72, 128, 2048),
        (401, 70, 300),
        (600, 96, 40),
    ] {
        let x = values(m * k, 1);
        let w = values(n * k, 2);
        let (want, mag) = reference(&x, &w, m, n, k);
        let within = |got: &[f32], i: usize| {
            (got[i] as f64 - want[i]).abs() <= k as f64 * 2f64.powi(-24) * mag[i] + 1e-30
        };
        // the bound tells rounded inputs from unrounded ones: the f32 GEMM misses it
        if crate::cpu::has_avx512() && k >= 16 {
            let mut f32_out = vec![0f32; m * n];
            let ep = Epilogue::None;
            gemm_wt(&x, Weights::Rows(&w), m, n, k, ep, &mut f32_out);
            assert!((0..m * n).any(|i| !within(&f32_out, i)), "{m}×{n}×{k}");
        }
        for kernel in kernels() {
            let got = run(kernel, &x, &w, m, n, k);
            for (i, &g) in got.iter().enumerate() {
                let tol = k as f64 * 2f64.powi(-24) * mag[i] + 1e-30;
                let err = (g as f64 - want[i]).abs();
                assert!(
                    err <= tol,
                    "{} {m}×{n}×{k} at {i}: {g} vs {} (err {err:e} > {tol:e})",
                    kernel.name(),
                    want[i]
                );
            }
        }
    }
}

/// The epilogue is the f32 GEMM's, applied to the finished sums: bit-equal to running it on
/// the plain product afterwards.
#[test]
fn epilogues_apply_to_the_finished_sums() {
    let (m, n, k) = (45, 70, 96);
    let x = values(m * k, 3);
    let w = values(n * k, 4);
    let b = values(n, 5);
    let res = values(m * n, 6);
    for kernel in kernels() {
        let plain = run(kernel, &x, &w, m, n, k);
        let packed = PackedWeightBf16::for_kernel(kernel, &w, n, k);
        for ep in [
            Epilogue::Bias(&b),
            Epilogue::BiasGelu(&b),
            Epilogue::BiasRelu(&b),
            Epilogue::BiasResidual {
                bias: &b,
                residual: &res,
            },
        ] {
            let mut want = plain.clone();
            for (r, y) in want.chunks_exact_mut(n).enumerate() {
                finish_row(y, ep, n, r, 0);
            }
            let mut got = vec![f32::NAN; m * n];
            gemm_wt_bf16(&x, &packed, m, n, k, ep, &mut got);
            assert_eq!(got, want, "{}", kernel.name());
        }
    }
}

/// A row's result is the same computed alone, in any slice of the rows (other tile and task
/// boundaries, including the tall split into several chunks), and on 1 or 3 threads.
#[test]
fn results_do_not_depend_on_rows_chunking_or_threads() {
    let (m, n, k) = (1100, 96, 200);
    let x = values(m * k, 7);
    let w = values(n * k, 8);
    for kernel in kernels() {
        let packed = PackedWeightBf16::for_kernel(kernel, &w, n, k);
        let go = |threads: usize, r0: usize, rows: usize| {
            let mut out = vec![f32::NAN; rows * n];
            on_threads(threads, || {
                gemm_wt_bf16(
                    &x[r0 * k..(r0 + rows) * k],
                    &packed,
                    rows,
                    n,
                    k,
                    Epilogue::None,
                    &mut out,
                )
            });
            out
        };
        let all = go(1, 0, m);
        assert_eq!(go(3, 0, m), all, "{}: 1 vs 3 threads", kernel.name());
        for &(r0, rows) in &[(0, 1), (5, 1), (3, 70), (31, 17), (500, 600), (999, 101)] {
            assert_eq!(
                go(2, r0, rows),
                all[r0 * n..(r0 + rows) * n],
                "{}: rows {r0}..{}",
                kernel.name(),
                r0 + rows
            );
        }
    }
}

#[test]
fn an_empty_k_gives_the_epilogue_of_zeros() {
    let b = values(40, 9);
    for kernel in kernels() {
        let packed = PackedWeightBf16::for_kernel(kernel, &[], 40, 0);
        let mut out = vec![f32::NAN; 3 * 40];
        gemm_wt_bf16(&[], &packed, 3, 40, 0, Epilogue::Bias(&b), &mut out);
        for row in out.chunks(40) {
            assert_eq!(row, &b[..]);
        }
    }
}

/// The fused MLP half equals its three parts (LayerNorm rows, fc1 + GELU, fc2 + residual) bit
/// for bit, for short and tall inputs, on 1 and 3 threads (other block sizes).
#[test]
fn fused_mlp_is_bit_equal_to_its_parts() {
    use crate::rows::{layer_norm_rows, RowNorm};
    for &(m, d, hidden) in &[(72, 128, 2048), (13, 40, 300), (500, 96, 600)] {
        let x = values(m * d, 10);
        let (lw, lb) = (values(d, 11), values(d, 12));
        let norm = RowNorm {
            weight: &lw,
            bias: &lb,
            eps: 1e-6,
        };
        let (w1, b1) = (values(hidden * d, 13), values(hidden, 14));
        let (w2, b2) = (values(d * hidden, 15), values(d, 16));
        for kernel in kernels() {
            let p1 = PackedWeightBf16::for_kernel(kernel, &w1, hidden, d);
            let p2 = PackedWeightBf16::for_kernel(kernel, &w2, d, hidden);
            let mut ln = vec![0f32; m * d];
            layer_norm_rows(&x, d, norm, &mut ln);
            let mut h = vec![0f32; m * hidden];
            gemm_wt_bf16(&ln, &p1, m, hidden, d, Epilogue::BiasGelu(&b1), &mut h);
            let mut want = vec![0f32; m * d];
            let ep = Epilogue::BiasResidual {
                bias: &b2,
                residual: &x,
            };
            gemm_wt_bf16(&h, &p2, m, d, hidden, ep, &mut want);
            for threads in [1, 3] {
                let mut got = vec![f32::NAN; m * d];
                on_threads(threads, || {
                    residual_mlp_bf16(&x, m, norm, &p1, &b1, &p2, &b2, &mut got)
                });
                assert_eq!(
                    got,
                    want,
                    "{} {m}×{d}×{hidden}, {threads} threads",
                    kernel.name()
                );
            }
        }
    }
}

#[test]
fn a_weight_packed_from_its_transpose_is_the_same_pack() {
    if Bf16Kernel::best().is_none() {
        eprintln!("skipped: no bf16 kernel on this CPU");
        return;
    }
    // sizes off the panel and step multiples of both kernels
    let (n, k, m) = (37, 45, 20);
    let w = values(n * k, 7);
    let wt = crate::gemm::transpose(&w, n, k);
    assert_eq!(wt[3 * n + 5], w[5 * k + 3], "transpose: [c][r] = [r][c]");
    assert_eq!(
        crate::gemm::transpose(&wt, k, n),
        w,
        "transposing twice gives the input"
    );
    let x = values(m * k, 8);
    let (a, b) = (
        PackedWeightBf16::new(&w, n, k),
        PackedWeightBf16::new_transposed(&wt, n, k),
    );
    let (mut ya, mut yb) = (vec![0f32; m * n], vec![0f32; m * n]);
    gemm_wt_bf16(&x, &a, m, n, k, Epilogue::None, &mut ya);
    gemm_wt_bf16(&x, &b, m, n, k, Epilogue::None, &mut yb);
    assert_eq!(ya, yb);
}

/// The in-place AMX packer (attention's per-head k and vᵀ) writes the general packer's layout,
/// padding included, for both orientations and shapes off every tile edge; refilling a pack
/// that held a larger weight leaves nothing of it behind.
#[test]
fn amx_refill_matches_the_general_packer() {
    if !Bf16Kernel::Amx.available() {
        eprintln!("skipped here: no AMX");
        return;
    }
    let mut reused = PackedWeightBf16::empty_amx();
    for &(n, k) in &[(197, 64), (64, 197), (5, 3), (33, 31), (1, 1), (48, 96)] {
        let src = values(n * k, 71 + n as u64);
        for transposed in [false, true] {
            let want = PackedWeightBf16::pack(Bf16Kernel::Amx, &src, n, k, transposed);
            let mut bits = vec![0u16; n * k];
            convert(&src, &mut bits);
            reused.refill_amx(&bits, n, k, transposed);
            assert_eq!((reused.n, reused.k, reused.kp), (want.n, want.k, want.kp));
            let len = want.store.len() - 32;
            assert_eq!(
                reused.store[reused.skip..reused.skip + len],
                want.store[want.skip..want.skip + len],
                "{n}×{k}, transposed {transposed}"
            );
        }
    }
}

/// The bf16 wide-head attention: every head equal to its own computation alone (a sample's
/// result does not depend on the batch), on 1 and 3 threads bit for bit.
#[test]
fn wide_head_attention_bf16_is_batch_and_thread_independent() {
    if Bf16Kernel::best().is_none() {
        return;
    }
    let (l, heads, hd) = (37, 3, 64);
    let d = heads * hd;
    let y = values(4 * l * 3 * d, 81);
    let bias = values(3 * d, 82);
    let run = |b: usize, y: &[f32], threads: usize| {
        let mut out = vec![f32::NAN; b * l * d];
        on_threads(threads, || {
            wide_head_attention_bf16(y, &bias, (b, l), heads, &mut out)
        });
        out
    };
    let all = run(4, &y, 3);
    assert_eq!(all, run(4, &y, 1));
    for s in 0..4 {
        let alone = run(1, &y[s * l * 3 * d..(s + 1) * l * 3 * d], 2);
        assert_eq!(alone, all[s * l * d..(s + 1) * l * d], "sample {s}");
    }
}

/// The AMX attention's fused softmax → bf16 against the f32 softmax rounded: every probability
/// within one bf16 step of it (FMA vs mul + add can move a value across a rounding boundary),
/// most equal, at row lengths off the 16-lane vectors and with large logits.
#[cfg(target_arch = "x86_64")]
#[test]
fn fused_softmax_to_bf16_matches_the_f32_softmax_rounded() {
    if !has_avx512_bf16() {
        eprintln!("skipped here: no AVX512-BF16");
        return;
    }
    for &(n, scale) in &[
        (197usize, 3.0f32),
        (5, 1.0),
        (16, 40.0),
        (33, 0.1),
        (1, 1.0),
    ] {
        let x: Vec<f32> = values(n, 101 + n as u64)
            .iter()
            .map(|v| v * scale)
            .collect();
        let mut want = vec![0f32; n];
        crate::rows::softmax_rows(&mut want, &x, n);
        let (mut tmp, mut got) = (vec![0f32; n], vec![0u16; n]);
        // SAFETY: AVX512-BF16 checked above (FMA comes with it on every such CPU)
        unsafe { softmax_to_bf16(&x, &mut tmp, &mut got) };
        let mut equal = 0;
        for (g, w) in got.iter().zip(&want) {
            let (g, w) = (f32::from_bits((*g as u32) << 16), round_bf16(*w));
            assert!(
                (g - w).abs() <= w.abs() * 2f32.powi(-7) + 1e-30,
                "n {n}: {g} vs {w}"
            );
            equal += (g == w) as usize;
        }
        assert!(equal * 10 >= n * 9, "n {n}: only {equal} equal");
    }
}
