//! Branch-free erf, e^x and the exact-form GELU in f32, written so that the compiler vectorises
//! the loops that call them (libm's `erff` and `expf` are scalar calls), and the rounding to
//! bf16 that every bf16 kernel shares.
//!
//! Why: profiling the DINOv2 backbone showed ~17 % of the time in libm's scalar `erff` (exact
//! GELU), and `expf` was 5 % of the encoder's time inside candle's softmax.

use crate::cpu::simd_dispatch;

/// The coefficients of [`erf_f32`]'s P and Q, highest power first (the vector GELU epilogues
/// use the same ones).
pub(crate) const ERF_P: [f32; 7] = [
    -2.726_142_3e-10,
    2.770_681_4e-8,
    -2.101_024e-6,
    -5.692_506_4e-5,
    -7.349_906_3e-4,
    -2.954_600_1e-3,
    -1.609_603_3e-2,
];
pub(crate) const ERF_Q: [f32; 5] = [
    -1.456_607_2e-5,
    -2.133_740_6e-4,
    -1.682_827e-3,
    -7.373_329_4e-3,
    -1.426_474e-2,
];

/// erf(x) ≈ x·P(x²)/Q(x²) on x clamped to [−4, 4] (beyond that erf is ±1 in f32). The rational
/// form is the classic single-precision one (as in Eigen); max abs error ≈ 4e-7 (a few f32 ulps near ±1), checked in tests.
#[inline(always)]
pub fn erf_f32(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = ERF_P[0];
    for &k in &ERF_P[1..] {
        p = p * x2 + k;
    }
    let mut q = ERF_Q[0];
    for &k in &ERF_Q[1..] {
        q = q * x2 + k;
    }
    x * p / q
}

/// The exact-form GELU 0.5·x·(1 + erf(x/√2)) on [`erf_f32`].
#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// e^x, branch-free so it vectorises (libm's `expf` is a scalar call; it was 5 % of the encoder's
/// time inside candle's softmax). Cephes' single-precision scheme: x = n·ln2 + r with |r| ≤ ln2/2
/// (ln2 split in two for an exact reduction), a degree-6 polynomial for e^r, and 2^n put straight
/// into the exponent bits. Relative error ≤ 2e-7 on the clamped range (unit test); inputs below
/// −87.3 give ~1e-38 instead of a denormal or 0, which softmax cannot tell apart.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    // round-to-nearest of x·log2(e) with the 1.5·2²³ trick (plain adds, no rounding instruction)
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1 /* Cephes: 5.0000001e-1, which is 0.5 in f32 */;
    let y = p * r * r + r + 1.0;
    // n is in [-126, 128) here, so n + 127 is a valid biased exponent
    let bits = (t.to_bits() as i32 - SHIFT.to_bits() as i32 + 127) << 23;
    y * f32::from_bits(bits as u32)
}

/// The mask of the first `live` of 16 lanes (all 16 from 16 up): the AVX-512 kernels' loads and
/// stores of a row's tail.
#[inline(always)]
pub(crate) fn tail_mask(live: usize) -> u16 {
    if live >= 16 {
        0xFFFF
    } else {
        ((1u32 << live) - 1) as u16
    }
}

/// e^x for 16 lanes: [`exp_f32`]'s Cephes scheme (range reduction by n·ln2 in two parts,
/// degree-6 polynomial with FMAs, 2^n written into the exponent), for the AVX-512 softmaxes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
#[inline]
pub(crate) unsafe fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const SHIFT: f32 = 12_582_912.0;
    let x = _mm512_min_ps(
        _mm512_max_ps(x, _mm512_set1_ps(-87.3)),
        _mm512_set1_ps(88.3),
    );
    let shift = _mm512_set1_ps(SHIFT);
    let t = _mm512_add_ps(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        shift,
    );
    let n = _mm512_sub_ps(t, shift);
    let r = _mm512_sub_ps(x, _mm512_mul_ps(n, _mm512_set1_ps(0.693_359_4)));
    let r = _mm512_sub_ps(r, _mm512_mul_ps(n, _mm512_set1_ps(-2.121_944_4e-4)));
    let mut p = _mm512_set1_ps(1.987_569_1e-4);
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        5e-1, /* Cephes: 5.0000001e-1, which is 0.5 in f32 */
    ] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let r2 = _mm512_mul_ps(r, r);
    let y = _mm512_add_ps(_mm512_fmadd_ps(p, r2, r), _mm512_set1_ps(1.0));
    let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(
        _mm512_sub_epi32(
            _mm512_castps_si512(t),
            _mm512_set1_epi32(SHIFT.to_bits() as i32),
        ),
        _mm512_set1_epi32(127),
    ));
    _mm512_mul_ps(y, _mm512_castsi512_ps(bits))
}

/// The bits of `x` rounded to bf16 as `vcvtneps2bf16` rounds (and the tile and `vdpbf16ps`
/// instructions read): round to nearest, ties to even; a subnormal input becomes a signed zero;
/// NaN stays a NaN (quieted, sign and top payload kept). So every kernel sees the same inputs,
/// and the vector conversion of the activations equals this one bit for bit.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    (round_bf16(x).to_bits() >> 16) as u16
}

/// `x` rounded to bf16 as [`bf16_bits`] says, widened back to f32 (exactly representable).
/// Written with selects rather than early returns, so that a loop over a slice vectorises (in
/// the branchy form the rounding of the activations was ≈ 8 % of a bf16 encode on the f32 tile).
#[inline(always)]
pub fn round_bf16(x: f32) -> f32 {
    let b = x.to_bits();
    let magnitude = b & 0x7fff_ffff;
    let nearest_even = b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000;
    let quiet_nan = (b | 0x0040_0000) & 0xffff_0000;
    let signed_zero = b & 0x8000_0000;
    let r = if magnitude > 0x7f80_0000 {
        quiet_nan
    } else if magnitude < 0x0080_0000 {
        signed_zero
    } else {
        nearest_even
    };
    f32::from_bits(r)
}

// Every value of `v` rounded to bf16 as [`round_bf16`] rounds, element by element (so no result
// depends on how the rows it is given are split), compiled for the widest vectors here.
simd_dispatch!(pub(crate) round_bf16_in_place => round_bf16_slice(v: &mut [f32]));

#[inline(always)]
fn round_bf16_slice(v: &mut [f32]) {
    for x in v {
        *x = round_bf16(*x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slice_rounding_is_the_scalar_rounding() {
        // every exponent, both signs, mantissas at and around the ties, and the specials
        let mut v: Vec<f32> = Vec::new();
        for e in 0..256u32 {
            for m in [
                0u32, 1, 0x7fff, 0x8000, 0x8001, 0x1_7fff, 0x1_8000, 0x7f_ffff, 0x40_0000,
            ] {
                for s in [0u32, 1] {
                    v.push(f32::from_bits(s << 31 | e << 23 | m));
                }
            }
        }
        v.extend([
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -0.0,
        ]);
        let mut got = v.clone();
        round_bf16_in_place(&mut got);
        for (x, y) in v.iter().zip(&got) {
            assert_eq!(
                y.to_bits(),
                round_bf16(*x).to_bits(),
                "{:#010x}",
                x.to_bits()
            );
        }
    }

    /// libm's double-precision erf is the reference (exact to about 1 ulp).
    #[test]
    fn erf_approximation_is_within_5e7_of_libm() {
        let mut worst = 0f64;
        for i in -100_000..=100_000 {
            let x = i as f64 * 6e-5; // [-6, 6]
            let e = (erf_f32(x as f32) as f64 - libm::erf(x)).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max abs error {worst:e}");
    }

    #[test]
    fn exp_approximation_is_within_2e7_relative_of_libm() {
        let mut worst = 0f64;
        for i in -1_000_000..=1_000_000 {
            let x = i as f64 * 8.7e-5; // [-87, 87]
            let e = exp_f32(x as f32) as f64;
            let r = (x as f32 as f64).exp();
            worst = worst.max(((e - r) / r).abs());
        }
        assert!(worst < 2e-7, "max rel error {worst:e}");
        assert!(exp_f32(-1e30) >= 0.0 && exp_f32(-1e30) < 1e-37);
        assert!(exp_f32(1e30).is_finite());
    }
}
