//! The epilogues of the GEMM: what is applied to each output row while its tile is in cache
//! (instead of a second pass over the output). The GELU's vector kernels are in `x86.rs`.

#[cfg(target_arch = "x86_64")]
mod x86;

/// What is applied to each output row `y` (the N values of x_r·Wᵀ) before it is stored.
#[derive(Clone, Copy)]
pub enum Epilogue<'a> {
    /// `y`
    None,
    /// `y + bias`
    Bias(&'a [f32]),
    /// `gelu_erf(y + bias)`
    BiasGelu(&'a [f32]),
    /// `max(y + bias, 0)`: ReLU (the ALOE head), bit-equal to the bias add followed by a ReLU
    BiasRelu(&'a [f32]),
    /// `residual + (y + bias)`, with `residual` [M, N] row-major
    BiasResidual {
        /// [N], added to every row.
        bias: &'a [f32],
        /// [M, N] row-major, added after the bias.
        residual: &'a [f32],
    },
}

impl Epilogue<'_> {
    /// Panics unless the epilogue's operands fit an [M, N] output.
    pub(crate) fn assert_fits(&self, m: usize, n: usize) {
        match *self {
            Epilogue::None => {}
            Epilogue::Bias(b) | Epilogue::BiasGelu(b) | Epilogue::BiasRelu(b) => {
                assert_eq!(b.len(), n)
            }
            Epilogue::BiasResidual { bias, residual } => {
                assert_eq!(bias.len(), n);
                assert!(residual.len() >= m * n);
            }
        }
    }
}

/// The epilogue of row `r` of the output, columns `c0..c0 + y.len()`, applied in place.
#[inline(always)]
pub(crate) fn finish_row(y: &mut [f32], epilogue: Epilogue, n: usize, r: usize, c0: usize) {
    let cols = c0..c0 + y.len();
    match epilogue {
        Epilogue::None => {}
        Epilogue::Bias(b) => {
            for (y, &b) in y.iter_mut().zip(&b[cols]) {
                *y += b;
            }
        }
        Epilogue::BiasGelu(b) => {
            // SAFETY: every caller runs only where `has_avx512()` or `has_avx2_fma()` holds,
            // and each kernel is called only where its own check holds
            #[cfg(target_arch = "x86_64")]
            unsafe {
                if crate::cpu::has_avx512() {
                    x86::bias_gelu_row(y, &b[cols])
                } else {
                    x86::bias_gelu_row_avx2(y, &b[cols])
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            for (y, &b) in y.iter_mut().zip(&b[cols]) {
                *y = crate::math::gelu_f32(*y + b);
            }
        }
        Epilogue::BiasRelu(b) => {
            for (y, &b) in y.iter_mut().zip(&b[cols]) {
                let z = *y + b;
                *y = if z > 0.0 { z } else { 0.0 };
            }
        }
        Epilogue::BiasResidual { bias, residual } => {
            let res = &residual[r * n + c0..r * n + c0 + y.len()];
            for ((y, &b), &x) in y.iter_mut().zip(&bias[cols]).zip(res) {
                *y = x + (*y + b);
            }
        }
    }
}
