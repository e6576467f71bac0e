//! The small GEMM's register tile and epilogue GELU in AVX2 + FMA, for x86-64 CPUs without
//! AVX-512 (AMD Zen 1–4 before AVX-512, Intel before Skylake-X, many cloud hosts).
//!
//! Why a kernel of its own rather than the `gemm` crate there: the crate's results depend on
//! the row count (its blocking and kernel choice follow the shape), so a sample's numbers
//! would change with `--batch` (docs/kernels.md §5). This tile reads the AVX-512 kernel's panel
//! layout ([K][64], 64-byte aligned) as four strips of 16 columns, 6 rows × 2 ymm = 12
//! accumulators, 2 for the strip, 1 broadcast (of 16 registers), and sums every output in the
//! AVX-512 tile's order — one FMA chain over k from zero within a K block, the block added to
//! the output after — so the two give the same bits.

use std::arch::x86_64::*;

use super::super::NR;
use crate::math::{ERF_P, ERF_Q};

/// `c[R × cols] (+)= a[R × kc] · bp[kc × 64]` (`cols` ≤ 64, the panel zero-padded past them).
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn kernel<const R: usize>(
    a: *const f32,
    lda: usize,
    bp: *const f32,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
) {
    // one pointer per row, so each broadcast is a plain [row + 4·kk] load
    let rows: [*const f32; R] = std::array::from_fn(|i| a.add(i * lda));
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for c0 in (0..cols).step_by(16) {
        let strip = bp.add(c0);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let step = |acc: &mut [[__m256; 2]; R], kk: usize| {
            let b0 = _mm256_load_ps(strip.add(kk * NR));
            let b1 = _mm256_load_ps(strip.add(kk * NR + 8));
            for (acc, row) in acc.iter_mut().zip(&rows) {
                let av = _mm256_broadcast_ss(&*row.add(kk));
                acc[0] = _mm256_fmadd_ps(av, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(av, b1, acc[1]);
            }
        };
        let mut kk = 0;
        while kk + 4 <= kc {
            step(&mut acc, kk);
            step(&mut acc, kk + 1);
            step(&mut acc, kk + 2);
            step(&mut acc, kk + 3);
            kk += 4;
        }
        while kk < kc {
            step(&mut acc, kk);
            kk += 1;
        }
        // lanes past `cols` are padding: masked out of loads and stores, in a partial strip
        // only (AMD's Zen cores microcode a masked 256-bit store, many times a plain one)
        if c0 + 16 <= cols {
            for (i, acc) in acc.iter().enumerate() {
                let row = c.add(i * ldc + c0);
                for (v, &a) in acc.iter().enumerate() {
                    let mut y = a;
                    if accumulate {
                        y = _mm256_add_ps(y, _mm256_loadu_ps(row.add(8 * v)));
                    }
                    _mm256_storeu_ps(row.add(8 * v), y);
                }
            }
            continue;
        }
        let masks: [__m256i; 2] = std::array::from_fn(|v| {
            let live = cols.saturating_sub(c0 + 8 * v).min(8) as i32;
            _mm256_cmpgt_epi32(_mm256_set1_epi32(live), lane)
        });
        for (i, acc) in acc.iter().enumerate() {
            let row = c.add(i * ldc + c0);
            for (v, (&a, &mask)) in acc.iter().zip(&masks).enumerate() {
                let mut y = a;
                if accumulate {
                    y = _mm256_add_ps(y, _mm256_maskload_ps(row.add(8 * v), mask));
                }
                _mm256_maskstore_ps(row.add(8 * v), mask, y);
            }
        }
    }
}

/// `bp[kk·64 + j] = w[(c0 + j)·k + kk]` for j < cols, 0 past them: the AVX-512 packing's
/// layout (`pack_panel`), whole 8 × 8 blocks by register transposes, the rest by the portable
/// loop. Bit-equal to `pack_panel_portable` (only moves; unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pack_panel(w: &[f32], k: usize, c0: usize, cols: usize, bp: &mut [f32]) {
    if cols < NR {
        return super::pack_panel_portable(w, k, c0, cols, bp);
    }
    assert!(w.len() >= (c0 + NR) * k && bp.len() >= k * NR);
    let full = k / 8 * 8;
    for jb in (0..NR).step_by(8) {
        let src = w.as_ptr().add((c0 + jb) * k);
        for kb in (0..full).step_by(8) {
            transpose8(src.add(kb), k, bp.as_mut_ptr().add(kb * NR + jb), NR);
        }
    }
    for kk in full..k {
        for j in 0..NR {
            bp[kk * NR + j] = w[(c0 + j) * k + kk];
        }
    }
}

/// `out[c][r] = src[r][c]` for src [rows, cols]: whole 8 × 8 blocks by [`transpose8`] (along
/// 8 source rows at a time, so the reads stream and the 8 output rows' lines are reused by the
/// next block), the ragged edges element by element. Only moves: the same values as the
/// portable transpose (unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn transpose(src: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    assert!(src.len() >= rows * cols && out.len() >= rows * cols);
    let (full_r, full_c) = (rows / 8 * 8, cols / 8 * 8);
    for r0 in (0..full_r).step_by(8) {
        for c0 in (0..full_c).step_by(8) {
            transpose8(
                src.as_ptr().add(r0 * cols + c0),
                cols,
                out.as_mut_ptr().add(c0 * rows + r0),
                rows,
            );
        }
        for r in r0..r0 + 8 {
            for c in full_c..cols {
                out[c * rows + r] = src[r * cols + c];
            }
        }
    }
    for r in full_r..rows {
        for c in 0..cols {
            out[c * rows + r] = src[r * cols + c];
        }
    }
}

/// `dst[c][r] = src[r][c]` for an 8 × 8 block (row strides `lds`, `ldd`): pairs of rows
/// interleaved, then groups of four within 128-bit lanes, then the lanes exchanged.
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose8(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
    let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(src.add(i * lds)));
    let t: [__m256; 8] = std::array::from_fn(|i| {
        let (a, b) = (r[i / 2 * 2], r[i / 2 * 2 + 1]);
        if i % 2 == 0 {
            _mm256_unpacklo_ps(a, b)
        } else {
            _mm256_unpackhi_ps(a, b)
        }
    });
    // u[c] holds rows 0–3 of columns c (low lane) and c + 4 (high lane), u[4 + c] rows 4–7
    let u = [
        _mm256_shuffle_ps::<0x44>(t[0], t[2]),
        _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
        _mm256_shuffle_ps::<0x44>(t[1], t[3]),
        _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
        _mm256_shuffle_ps::<0x44>(t[4], t[6]),
        _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
        _mm256_shuffle_ps::<0x44>(t[5], t[7]),
        _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
    ];
    for c in 0..4 {
        _mm256_storeu_ps(
            dst.add(c * ldd),
            _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c]),
        );
        _mm256_storeu_ps(
            dst.add((c + 4) * ldd),
            _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c]),
        );
    }
}

/// `y = gelu_erf(y + b)` 8 lanes at a time: the AVX-512 epilogue's rational erf with FMAs
/// (`gelu.rs`), its reciprocal replaced by a division (AVX2's estimate has 12 bits, not 14, so
/// one Newton step would leave it less accurate than the AVX-512 one). Not bit-equal to the
/// AVX-512 epilogue or to `math::gelu_f32`; within the same bound of the exact GELU (unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn bias_gelu_row(y: &mut [f32], b: &[f32]) {
    let n = y.len().min(b.len());
    let mut i = 0;
    while i + 8 <= n {
        let x = _mm256_add_ps(
            _mm256_loadu_ps(y.as_ptr().add(i)),
            _mm256_loadu_ps(b.as_ptr().add(i)),
        );
        _mm256_storeu_ps(y.as_mut_ptr().add(i), gelu8(x));
        i += 8;
    }
    if i < n {
        let mut tail = [0f32; 8];
        for (t, (&y, &b)) in tail.iter_mut().zip(y[i..n].iter().zip(&b[i..n])) {
            *t = y + b;
        }
        let g = gelu8(_mm256_loadu_ps(tail.as_ptr()));
        _mm256_storeu_ps(tail.as_mut_ptr(), g);
        y[i..n].copy_from_slice(&tail[..n - i]);
    }
}

#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn gelu8(x: __m256) -> __m256 {
    let c = |v: f32| _mm256_set1_ps(v);
    let t = _mm256_mul_ps(x, c(std::f32::consts::FRAC_1_SQRT_2));
    let t = _mm256_min_ps(_mm256_max_ps(t, c(-4.0)), c(4.0));
    let t2 = _mm256_mul_ps(t, t);
    let mut p = c(ERF_P[0]);
    for &k in &ERF_P[1..] {
        p = _mm256_fmadd_ps(p, t2, c(k));
    }
    let mut q = c(ERF_Q[0]);
    for &k in &ERF_Q[1..] {
        q = _mm256_fmadd_ps(q, t2, c(k));
    }
    let erf = _mm256_div_ps(_mm256_mul_ps(t, p), q);
    _mm256_mul_ps(_mm256_mul_ps(c(0.5), x), _mm256_add_ps(c(1.0), erf))
}
