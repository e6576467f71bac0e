//! The GELU epilogue of the GEMM in AVX-512 (`Epilogue::BiasGelu` on x86-64).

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
