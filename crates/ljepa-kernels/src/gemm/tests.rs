//! The GEMM, its epilogues and the fused MLP against float64 references and against each other.

use super::epilogue::finish_row;
use super::panels::x86::{pack_panel, pack_panel_avx2, pack_panel_portable, transpose16_for_test};
use super::panels::{transpose_portable, NR};
use super::tile::gemm_wt_on;
use super::*;
use crate::cpu::{has_avx2_fma, has_avx512};
use crate::on_threads;
use crate::rng::test_values as values;
use crate::rows::{layer_norm_rows, RowNorm};

fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize, ep: Epilogue) -> Vec<f32> {
    let mut out = vec![0f32; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut s = 0f64;
            for kk in 0..k {
                s += x[r * k + kk] as f64 * w[c * k + kk] as f64;
            }
            out[r * n + c] = s as f32;
        }
        finish_row(&mut out[r * n..(r + 1) * n], ep, n, r, 0);
    }
    out
}

#[test]
fn transpose16_transposes() {
    if !has_avx512() {
        eprintln!("skipped: no AVX-512F");
        return;
    }
    let src: Vec<f32> = (0..16 * 20).map(|i| i as f32).collect();
    let mut dst = vec![-1f32; 16 * 40];
    transpose16_for_test(&src[3..], 20, &mut dst, 40);
    for r in 0..16 {
        for c in 0..16 {
            assert_eq!(dst[c * 40 + r], src[3 + r * 20 + c], "row {r} col {c}");
        }
    }
}

#[test]
fn matches_a_float64_reference_for_odd_shapes_and_every_epilogue() {
    if !small_gemm_available() {
        eprintln!("skipped: neither AVX-512F nor AVX2 + FMA");
        return;
    }
    // rows below and above one tile and one task chunk, K with a remainder of 16 and above
    // one block, N with a partial panel
    for &(m, n, k) in &[
        (1, 32, 16),
        (5, 7, 3),
        (13, 45, 37),
        (72, 384, 128),
        (72, 128, 2048),
        (401, 70, 300),
    ] {
        let x = values(m * k, 1);
        let w = values(n * k, 2);
        let b = values(n, 3);
        let res = values(m * n, 4);
        for ep in [
            Epilogue::None,
            Epilogue::Bias(&b),
            Epilogue::BiasGelu(&b),
            Epilogue::BiasRelu(&b),
            Epilogue::BiasResidual {
                bias: &b,
                residual: &res,
            },
        ] {
            let want = reference(&x, &w, m, n, k, ep);
            let packed = PackedWeight::new(&w, n, k);
            let mut rows = vec![f32::NAN; m * n];
            gemm_wt(&x, Weights::Rows(&w), m, n, k, ep, &mut rows);
            let tol = 2e-6 * (k as f32).sqrt() + 1e-6;
            for (i, (g, r)) in rows.iter().zip(&want).enumerate() {
                assert!(
                    (g - r).abs() <= tol * (1.0 + r.abs()),
                    "{m}×{n}×{k} at {i}: {g} vs {r}"
                );
            }
            // packed ahead or during the call: the same panels, the same sums
            let mut pre = vec![f32::NAN; m * n];
            gemm_wt(&x, Weights::Packed(&packed), m, n, k, ep, &mut pre);
            assert_eq!(rows, pre, "{m}×{n}×{k}: packed ahead differs");
        }
    }
}

/// The fused MLP against its parts (LN rows, fc1 + GELU, fc2 + residual): bit-equal, in
/// both task splits (chunks for short inputs, rows only for tall ones), with partial panels
/// and a partial last chunk, on 1 and 3 threads.
#[test]
fn fused_mlp_is_bit_equal_to_its_two_gemms() {
    if !small_gemm_available() {
        eprintln!("skipped: neither AVX-512F nor AVX2 + FMA");
        return;
    }
    for &(m, d, hidden) in &[
        (72, 128, 2048),
        (13, 40, 300),
        (500, 96, 600),
        (800, 64, 520),
    ] {
        let x = values(m * d, 10);
        let (lw, lb) = (values(d, 11), values(d, 12));
        let norm = RowNorm {
            weight: &lw,
            bias: &lb,
            eps: 1e-6,
        };
        let (w1, b1) = (values(hidden * d, 13), values(hidden, 14));
        let (w2, b2) = (values(d * hidden, 15), values(d, 16));
        let (p1, p2) = (
            PackedWeight::new(&w1, hidden, d),
            PackedWeight::new(&w2, d, hidden),
        );
        let mut ln = vec![0f32; m * d];
        layer_norm_rows(&x, d, norm, &mut ln);
        let mut h = vec![0f32; m * hidden];
        gemm_wt(
            &ln,
            Weights::Packed(&p1),
            m,
            hidden,
            d,
            Epilogue::BiasGelu(&b1),
            &mut h,
        );
        let mut want = vec![0f32; m * d];
        let ep = Epilogue::BiasResidual {
            bias: &b2,
            residual: &x,
        };
        gemm_wt(&h, Weights::Packed(&p2), m, d, hidden, ep, &mut want);
        for threads in [1, 3] {
            let mut got = vec![f32::NAN; m * d];
            on_threads(threads, || {
                residual_mlp(&x, m, norm, &p1, &b1, &p2, &b2, &mut got)
            });
            assert_eq!(got, want, "{m}×{d}×{hidden} on {threads} threads");
        }
    }
}

#[test]
fn gelu_epilogue_is_as_close_to_the_exact_gelu_as_the_scalar_kernel() {
    if !small_gemm_available() {
        eprintln!("skipped: neither AVX-512F nor AVX2 + FMA");
        return;
    }
    // 37 values per row: two full vectors and a masked tail
    let xs: Vec<f32> = (-120_000..=120_000).map(|i| i as f32 * 5e-5).collect();
    let (mut worst, mut worst_scalar) = (0f64, 0f64);
    for row in xs.chunks(37) {
        let mut y = row.to_vec();
        let b = vec![0f32; row.len()];
        finish_row(&mut y, Epilogue::BiasGelu(&b), row.len(), 0, 0);
        for (&x, &g) in row.iter().zip(&y) {
            let x = x as f64;
            let want = 0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2));
            let scalar = crate::math::gelu_f32(x as f32) as f64;
            worst = worst.max((g as f64 - want).abs() / (1.0 + want.abs()));
            worst_scalar = worst_scalar.max((scalar - want).abs() / (1.0 + want.abs()));
        }
    }
    // measured: AVX-512 1.09e-6, AVX2 1.237e-6 (its exact division and FMAs round apart from
    // the scalar kernel's plain mul-adds), the scalar kernel 1.232e-6 (the erf approximation's own)
    assert!(
        worst < 1.5e-6 && worst <= 1.01 * worst_scalar,
        "max error {worst:e} vs {worst_scalar:e}"
    );
}

#[test]
fn result_does_not_depend_on_the_thread_count() {
    if !small_gemm_available() {
        eprintln!("skipped: neither AVX-512F nor AVX2 + FMA");
        return;
    }
    let (m, n, k) = (500, 96, 600);
    let x = values(m * k, 5);
    let w = values(n * k, 6);
    let run = |threads: usize| {
        let mut out = vec![0f32; m * n];
        on_threads(threads, || {
            gemm_wt(&x, Weights::Rows(&w), m, n, k, Epilogue::None, &mut out)
        });
        out
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn avx2_tile_gives_the_avx512_tiles_bits() {
    if !(has_avx512() && has_avx2_fma()) {
        eprintln!("skipped: needs AVX-512F and AVX2 + FMA to compare them");
        return;
    }
    // a partial panel, a K remainder and a second K block, rows past one tile and one chunk
    for &(m, n, k) in &[(5, 7, 3), (13, 45, 37), (72, 384, 128), (401, 70, 300)] {
        let x = values(m * k, 11);
        let w = values(n * k, 12);
        let b = values(n, 13);
        let res = values(m * n, 14);
        let packed = PackedWeight::new(&w, n, k);
        for ep in [
            Epilogue::None,
            Epilogue::Bias(&b),
            Epilogue::BiasRelu(&b),
            Epilogue::BiasResidual {
                bias: &b,
                residual: &res,
            },
        ] {
            for weights in [Weights::Rows(&w), Weights::Packed(&packed)] {
                let run = |wide: bool| {
                    let mut out = vec![f32::NAN; m * n];
                    gemm_wt_on(&x, weights, m, n, k, ep, &mut out, wide);
                    out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                assert_eq!(run(true), run(false), "{m}×{n}×{k}");
            }
        }
    }
}

#[test]
fn every_packing_gives_the_portable_packings_panels() {
    if !small_gemm_available() {
        eprintln!("skipped: neither AVX-512F nor AVX2 + FMA");
        return;
    }
    // whole panels with and without a K remainder of 8 or 16, a partial panel, one past the first
    for &(n, k, c0) in &[
        (64, 37, 0),
        (64, 64, 0),
        (200, 300, 128),
        (100, 19, 64),
        (7, 16, 0),
    ] {
        let w = values(n * k, 16);
        let cols = NR.min(n - c0);
        let mut want = vec![f32::NAN; k * NR];
        pack_panel_portable(&w, k, c0, cols, &mut want);
        let mut got = vec![f32::NAN; k * NR];
        if has_avx2_fma() {
            // SAFETY: AVX2 + FMA checked
            unsafe { pack_panel_avx2(&w, k, c0, cols, &mut got) };
            assert_eq!(got, want, "AVX2: {n}×{k} from column {c0}");
        }
        if has_avx512() {
            // SAFETY: AVX-512F checked
            unsafe { pack_panel(&w, k, c0, cols, &mut got) };
            assert_eq!(got, want, "AVX-512: {n}×{k} from column {c0}");
        }
    }
}

#[test]
fn a_pack_from_the_transpose_is_the_pack_of_the_weight() {
    if !small_gemm_available() {
        eprintln!("skipped: no AVX-512F or AVX2 + FMA");
        return;
    }
    // a partial last panel, a single panel, one reduction step, nothing to reduce
    for (n, k) in [(130, 45), (64, 8), (3, 1), (70, 0)] {
        let w = values(n * k, 11);
        let wt = transpose(&w, n, k);
        let (a, b) = (
            PackedWeight::new(&w, n, k),
            PackedWeight::from_transposed(&wt, n, k),
        );
        assert_eq!(b.dims(), (n, k));
        assert_eq!(a.panels().len(), n.div_ceil(NR) * k * NR);
        assert_eq!(a.panels(), b.panels(), "[{n}, {k}]");
        assert_eq!(b.panel(0) as usize % 64, 0, "panels 64-byte aligned");
    }
}

#[test]
fn the_simd_transpose_moves_what_the_portable_one_does() {
    // whole 8 × 8 blocks, ragged edges on either side, a single row or column, nothing
    for (rows, cols) in [(16, 24), (21, 13), (7, 9), (1, 17), (17, 1), (0, 5)] {
        let src = values(rows * cols, 5);
        let mut want = vec![f32::NAN; rows * cols];
        transpose_portable(&src, rows, cols, &mut want);
        for r in 0..rows {
            for c in 0..cols {
                assert_eq!(want[c * rows + r], src[r * cols + c]);
            }
        }
        let got = transpose(&src, rows, cols);
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "[{rows}, {cols}]"
        );
    }
}

#[test]
fn gemm_crate_sums_do_not_depend_on_the_shape_position_or_threads() {
    // shapes of the predictor's and DINOv2-S's products; without the fixed blocks a 1-row
    // product gives other bits than a larger one (docs/kernels.md §5)
    for (n, k) in [(128, 128), (512, 128), (1536, 384), (384, 1536)] {
        let rows = 200;
        let x = values(rows * k, 7);
        let w = values(n * k, 8);
        let run = |from: usize, m: usize, threads: usize| {
            let mut out = vec![f32::NAN; m * n];
            on_threads(threads, || {
                gemm_crate_wt(&x[from * k..(from + m) * k], &w, m, n, k, &mut out)
            });
            out
        };
        let all = run(0, rows, 2);
        let want = reference(&x, &w, rows, n, k, Epilogue::None);
        for (i, (a, b)) in all.iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "{n}×{k} element {i}: {a} vs {b}"
            );
        }
        // rows alone, and in runs that start and end inside other blocks, on 1 and 3 threads
        for (from, m, threads) in [(0, 1, 1), (17, 1, 2), (63, 2, 1), (5, 70, 3), (64, 136, 1)] {
            let part = run(from, m, threads);
            assert!(
                part == all[from * n..(from + m) * n],
                "{n}×{k}: rows {from}..{} on {threads} thread(s) differ from the same rows in 200",
                from + m
            );
        }
        // output columns from a part of W: the same as those columns of the whole product
        for (c0, nc) in [(0, 1), (3, 100), (n / 2 - 1, n / 2 + 1)] {
            let mut part = vec![f32::NAN; rows * nc];
            gemm_crate_wt(&x, &w[c0 * k..(c0 + nc) * k], rows, nc, k, &mut part);
            for r in 0..rows {
                assert!(
                    part[r * nc..(r + 1) * nc] == all[r * n + c0..r * n + c0 + nc],
                    "{n}×{k}: columns {c0}..{} of row {r} differ from the whole product's",
                    c0 + nc
                );
            }
        }
    }
}
