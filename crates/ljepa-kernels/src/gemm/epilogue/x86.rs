//! The GELU epilogue of the GEMM (`Epilogue::BiasGelu` on x86-64): 16 lanes with AVX-512, 8 with
//! AVX2 + FMA (`_avx2`).

use std::arch::x86_64::*;

use crate::math::{tail_mask, ERF_P, ERF_Q};

/// `y = gelu_erf(y + b)` 16 lanes at a time: `math::erf_f32`'s rational form with FMAs,
/// and its division as a reciprocal estimate refined by one Newton step (the division's
/// latency stalled the epilogue: 4 % of a batch-1 forward). Relative error 1.1e-6 against the
/// exact GELU (unit test; the scalar kernel's is 1.2e-6), not bit-equal to `math::gelu_f32`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn bias_gelu_row(y: &mut [f32], b: &[f32]) {
    let n = y.len().min(b.len());
    let mut i = 0;
    while i < n {
        let live = (n - i).min(16);
        let m: __mmask16 = tail_mask(live);
        let x = _mm512_add_ps(
            _mm512_maskz_loadu_ps(m, y.as_ptr().add(i)),
            _mm512_maskz_loadu_ps(m, b.as_ptr().add(i)),
        );
        _mm512_mask_storeu_ps(y.as_mut_ptr().add(i), m, gelu16(x));
        i += 16;
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn gelu16(x: __m512) -> __m512 {
    let c = |v: f32| _mm512_set1_ps(v);
    let t = _mm512_mul_ps(x, c(std::f32::consts::FRAC_1_SQRT_2));
    let t = _mm512_min_ps(_mm512_max_ps(t, c(-4.0)), c(4.0));
    let t2 = _mm512_mul_ps(t, t);
    let mut p = c(ERF_P[0]);
    for &k in &ERF_P[1..] {
        p = _mm512_fmadd_ps(p, t2, c(k));
    }
    let mut q = c(ERF_Q[0]);
    for &k in &ERF_Q[1..] {
        q = _mm512_fmadd_ps(q, t2, c(k));
    }
    // 1/q: a 14-bit estimate, then r·(2 − q·r)
    let r = _mm512_rcp14_ps(q);
    let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, c(2.0)));
    let erf = _mm512_mul_ps(_mm512_mul_ps(t, p), r);
    _mm512_mul_ps(_mm512_mul_ps(c(0.5), x), _mm512_add_ps(c(1.0), erf))
}

/// `y = gelu_erf(y + b)` 8 lanes at a time: the AVX-512 epilogue's rational erf with FMAs
/// (above), its reciprocal replaced by a division (AVX2's estimate has 12 bits, not 14, so
/// one Newton step would leave it less accurate than the AVX-512 one). Not bit-equal to the
/// AVX-512 epilogue or to `math::gelu_f32`; within the same bound of the exact GELU (unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn bias_gelu_row_avx2(y: &mut [f32], b: &[f32]) {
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
