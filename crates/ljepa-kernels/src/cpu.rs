//! The one CPU-feature check of the crate and the one dispatch macro built on it.
//!
//! The crate is compiled for baseline x86-64 (SSE2), so the compiler vectorises the portable
//! loops 4 lanes wide; `simd_dispatch!` compiles a kernel twice more, with AVX-512 and with
//! AVX2+FMA enabled, and picks one at run time. No fast-math: mul and add are not contracted
//! into FMA, so every variant gives the same bits.

/// Whether this CPU has AVX-512 F, VL, DQ and BW: the set that the small GEMM, the small-head
/// attention and the widest variant of [`simd_dispatch!`] are compiled for. (std caches the
/// detection; a call is a load and a test.)
#[inline]
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU has AVX2 and FMA (the middle variant of [`simd_dispatch!`]).
#[inline]
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines `$vis fn $name(args)` that runs the `#[inline(always)]` body `$generic(args)` compiled
/// with AVX-512 or AVX2+FMA when the CPU has them ([`has_avx512`], [`has_avx2_fma`], checked once
/// per call).
macro_rules! simd_dispatch {
    ($vis:vis $name:ident => $generic:ident $(::<$t:tt>)? ( $($arg:ident : $ty:ty),* )) => {
        // the dispatcher takes what the kernel takes, however many that is
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                unsafe fn v4($($arg: $ty),*) { $generic $(::<$t>)? ($($arg),*) }
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) { $generic $(::<$t>)? ($($arg),*) }
                if $crate::cpu::has_avx512() {
                    // SAFETY: the CPU has every feature v4 is compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if $crate::cpu::has_avx2_fma() {
                    // SAFETY: as above, for v3.
                    return unsafe { v3($($arg),*) };
                }
            }
            $generic $(::<$t>)? ($($arg),*)
        }
    };
}
pub(crate) use simd_dispatch;
