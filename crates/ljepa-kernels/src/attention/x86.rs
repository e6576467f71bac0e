//! Softmax attention of one head over a short sequence (the predictor's 72 tokens × 8
//! features), with AVX-512 intrinsics: the portable kernel (`attention_head_generic`) sweeps the whole [L][L] logits
//! and the [hd][L] output from memory once per head feature, and the compiler would not
//! vectorise a blocked version of it well (it chose 8-lane ops and shuffles).
//!
//! Queries go 16 at a time, one per vector lane: a block's logits against every key ([L][16],
//! in L1), their max, `exp(s − max)` and its sum, and the values weighted by it accumulated in
//! HD registers; then the next block. Exact softmax (two passes over the block's logits), the
//! same arithmetic as the portable kernel up to the order of the feature sums.

use std::arch::x86_64::*;

use crate::math::exp16;

#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
pub(super) unsafe fn head<const HD: usize>(
    qkv: &[f32],
    ot: &mut [f32],
    l: usize,
    heads: usize,
    h: usize,
    scale: f32,
) {
    let d = HD * heads;
    let stride = 3 * d;
    assert!(qkv.len() >= l * stride);
    let base = qkv.as_ptr();
    let (qo, ko, vo) = (h * HD, d + h * HD, 2 * d + h * HD);
    let mut logits = vec![_mm512_setzero_ps(); l];
    for i0 in (0..l).step_by(16) {
        let nq = 16.min(l - i0);
        let lanes: __mmask16 = if nq == 16 { 0xFFFF } else { (1u16 << nq) - 1 };
        // the block's queries, scaled, one vector per feature (missing queries are 0:
        // their outputs are computed and not stored)
        let mut q = [_mm512_setzero_ps(); HD];
        let mut col = [0f32; 16];
        for (c, q) in q.iter_mut().enumerate() {
            for (t, x) in col.iter_mut().enumerate().take(nq) {
                *x = *base.add((i0 + t) * stride + qo + c) * scale;
            }
            *q = _mm512_loadu_ps(col.as_ptr());
        }
        let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
        for (j, s) in logits.iter_mut().enumerate() {
            let k = base.add(j * stride + ko);
            let mut acc = _mm512_setzero_ps();
            for (c, q) in q.iter().enumerate() {
                acc = _mm512_fmadd_ps(_mm512_set1_ps(*k.add(c)), *q, acc);
            }
            max = _mm512_max_ps(max, acc);
            *s = acc;
        }
        let mut sum = _mm512_setzero_ps();
        let mut o = [_mm512_setzero_ps(); HD];
        for (j, s) in logits.iter().enumerate() {
            let p = exp16(_mm512_sub_ps(*s, max));
            sum = _mm512_add_ps(sum, p);
            let v = base.add(j * stride + vo);
            for (c, o) in o.iter_mut().enumerate() {
                *o = _mm512_fmadd_ps(_mm512_set1_ps(*v.add(c)), p, *o);
            }
        }
        for (c, o) in o.iter().enumerate() {
            _mm512_mask_storeu_ps(
                ot.as_mut_ptr().add(c * l + i0),
                lanes,
                _mm512_div_ps(*o, sum),
            );
        }
    }
}
