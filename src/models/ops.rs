//! Fused element-wise kernels for the CPU hot paths, as candle custom ops.
//!
//! Profiling the DINOv2 backbone showed ~17 % of the time in libm's scalar `erff` (exact GELU),
//! so GELU gets a branch-free rational approximation of erf that the compiler vectorises.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// erf(x) ≈ x·P(x²)/Q(x²) on x clamped to [−4, 4] (beyond that erf is ±1 in f32). The rational
/// form is the classic single-precision one (as in Eigen); max abs error ≈ 4e-7 (a few f32 ulps near ±1), checked in tests.
#[inline(always)]
pub fn erf_f32(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_600_1e-3;
    p = p * x2 + -1.609_603_3e-2;
    let mut q = -1.456_607_2e-5_f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_4e-3;
    q = q * x2 + -1.426_474e-2;
    x * p / q
}

#[inline(always)]
fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "gelu-erf-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = s else {
            candle_core::bail!("gelu-erf-fast: f32 only")
        };
        let Some((start, end)) = l.contiguous_offsets() else {
            candle_core::bail!("gelu-erf-fast: contiguous input only")
        };
        let src = &data[start..end];
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(1 << 14)
            .zip(src.par_chunks(1 << 14))
            .for_each(|(o, i)| {
                for (o, &x) in o.iter_mut().zip(i) {
                    *o = gelu_f32(x);
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Exact-form GELU 0.5·x·(1 + erf(x/√2)). Inference only (no backward): f32 CPU tensors take the
/// fused kernel, anything else candle's `gelu_erf`.
pub fn gelu_erf_inference(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&GeluErf)
    } else {
        x.gelu_erf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// libm's double-precision erf is the reference (exact to about 1 ulp).
    #[test]
    fn erf_approximation_is_within_5e7_of_libm() {
        let mut worst = 0f64;
        for i in -100_000..=100_000 {
            let x = i as f64 * 6e-5; // [-6, 6]
            let e = (erf_f32(x as f32) as f64 - libm_erf(x)).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max abs error {worst:e}");
    }

    fn libm_erf(x: f64) -> f64 {
        extern "C" {
            fn erf(x: f64) -> f64;
        }
        unsafe { erf(x) }
    }

    #[test]
    fn fused_gelu_matches_candle() {
        let x = Tensor::arange(-3000f32, 3000f32, &candle_core::Device::Cpu)
            .unwrap()
            .affine(2e-3, 0.0)
            .unwrap();
        let a = gelu_erf_inference(&x).unwrap();
        let b = x.gelu_erf().unwrap();
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "{d}");
    }
}
