//! The small GEMM's register tile in AVX2 + FMA, for x86-64 CPUs without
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

use crate::gemm::panels::NR;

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
