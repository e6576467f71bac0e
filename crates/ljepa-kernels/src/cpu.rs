//! The crate's CPU-feature checks and the one dispatch macro built on them.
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

/// Whether the `gemm` crate (0.19) can run its matrix products on this CPU, or why not. It is
/// candle's CPU matmul and this crate's fallback (`gemm::fallback`), and it picks its kernel from
/// one feature bit — its FMA kernel where FMA is detected, its AVX-512 one where AVX-512F is —
/// and then asks `pulp` for that kernel's whole level (x86-64-v3: AVX2, BMI1, BMI2, LZCNT,
/// FMA, ...; v4: also AVX-512 F, BW, CD, DQ, VL), unwrapping the answer: on a CPU with FMA but
/// not AVX2 (AMD's Piledriver and Steamroller cores, or Bochs's Ivy Bridge model, where
/// `scripts/isa_emulation.py` met it) its first product panics. The command line checks this
/// first and says so instead.
pub fn gemm_crate_runs_here() -> Result<(), String> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::is_x86_feature_detected as has;
        let detected = |f: &str| match f {
            "fma" => has!("fma"),
            "avx2" => has!("avx2"),
            "bmi1" => has!("bmi1"),
            "bmi2" => has!("bmi2"),
            "lzcnt" => has!("lzcnt"),
            "popcnt" => has!("popcnt"),
            "avx" => has!("avx"),
            "sse4.2" => has!("sse4.2"),
            "avx512f" => has!("avx512f"),
            "avx512bw" => has!("avx512bw"),
            "avx512cd" => has!("avx512cd"),
            "avx512dq" => has!("avx512dq"),
            "avx512vl" => has!("avx512vl"),
            _ => false,
        };
        gemm_crate_runs_with(detected)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Ok(())
    }
}

/// [`gemm_crate_runs_here`] for a CPU with the features `has` names.
fn gemm_crate_runs_with(has: impl Fn(&str) -> bool) -> Result<(), String> {
    const V3: [&str; 8] = [
        "sse4.2", "popcnt", "avx", "avx2", "bmi1", "bmi2", "fma", "lzcnt",
    ];
    const V4: [&str; 5] = ["avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"];
    let missing = |level: &[&'static str]| -> Vec<&'static str> {
        level.iter().copied().filter(|f| !has(f)).collect()
    };
    let (v3, v4) = (missing(&V3), missing(&V4));
    let why = |bit: &str, lacks: &[&str]| {
        format!(
            "this CPU has {bit} but not {}: the `gemm` crate, which candle's CPU matrix products run on, \
             takes its {bit} kernels from that bit alone and panics without the rest of their level",
            lacks.join(", ")
        )
    };
    if has("avx512f") && !(v4.is_empty() && v3.is_empty()) {
        return Err(why("AVX-512F", &[v4, v3].concat()));
    }
    if has("fma") && !v3.is_empty() {
        return Err(why("FMA", &v3));
    }
    Ok(())
}

/// Whether this CPU has AVX512-BF16 (`vdpbf16ps`) beside the AVX-512 set of [`has_avx512`]:
/// the middle kernel of the bf16 GEMM (`gemm::bf16`).
#[inline]
pub fn has_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_avx512() && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AMX tiles can run `tdpbf16ps` in this process: the CPU has AMX-TILE and AMX-BF16
/// (CPUID leaf 7), the OS saves the tile state (XCR0 bits 17 and 18), and Linux granted this
/// process the tile data (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`; without it the
/// first tile load faults with SIGILL). Asked once per process, on the first call; the grant is
/// process-wide, so threads started before or after it may all use the tiles.
pub fn has_amx_bf16() -> bool {
    static AMX: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AMX.get_or_init(amx_usable)
}

#[cfg(target_arch = "x86_64")]
fn amx_usable() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};
    // leaf 7 only where the maximum leaf allows
    let max_leaf = __cpuid(0).eax;
    let leaf1 = __cpuid(1);
    let leaf7 = if max_leaf >= 7 {
        __cpuid_count(7, 0).edx
    } else {
        0
    };
    let (amx_bf16, amx_tile) = (leaf7 & (1 << 22) != 0, leaf7 & (1 << 24) != 0);
    let osxsave = leaf1.ecx & (1 << 27) != 0;
    if max_leaf < 7 || !amx_bf16 || !amx_tile || !osxsave || !has_avx512_bf16() {
        return false;
    }
    // SAFETY: OSXSAVE is set, so XGETBV is enabled.
    let xcr0 = unsafe { _xgetbv(0) };
    if xcr0 & (0b11 << 17) != 0b11 << 17 {
        return false;
    }
    request_tile_data()
}

#[cfg(not(target_arch = "x86_64"))]
fn amx_usable() -> bool {
    false
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` on Linux (raw syscall 158: the crate
/// has no libc binding); true when the kernel granted it.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_data() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl with these arguments only changes this process's permitted XSAVE
    // features; the syscall clobbers rcx and r11, declared here.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

/// Other systems: no known way to ask, so no tiles.
#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_data() -> bool {
    false
}

/// Sets the calling thread's MXCSR to flush subnormal results to zero (FTZ) and to read
/// subnormal inputs as zero (DAZ). Why: x86 cores take a microcode assist of ~100 cycles on every
/// SSE/AVX operation that produces or reads a subnormal, and training makes them: softmax
/// probabilities of far-off tokens (clamped near 1e-38) times small gradients in the attention
/// backward land below f32's normal range. Values that small change no result at f32 precision;
/// the assists cost whole multiples of a step's time (docs/kernels.md §6). Affects the calling
/// thread only: [`flush_subnormals_everywhere`] covers rayon's pool.
pub fn flush_subnormals_on_this_thread() {
    #[cfg(target_arch = "x86_64")]
    {
        let csr = mxcsr() | MXCSR_FTZ_DAZ;
        // SAFETY: ldmxcsr loads the SSE control register of this thread from a valid u32 that
        // differs from its current value in the FTZ and DAZ bits only (SSE2 is baseline).
        unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags)) };
    }
}

/// Whether the calling thread flushes subnormals ([`flush_subnormals_on_this_thread`]).
pub fn flushes_subnormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        mxcsr() & MXCSR_FTZ_DAZ == MXCSR_FTZ_DAZ
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6) flags.
#[cfg(target_arch = "x86_64")]
const MXCSR_FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

/// The calling thread's MXCSR.
#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr: u32 = 0;
    // SAFETY: stmxcsr writes the control register into a valid u32.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags)) };
    csr
}

/// Builds rayon's global pool with every worker flushing subnormals, and sets the calling
/// thread too. Call it first thing in a program (the pool can be built once; if something built
/// it already, its workers are reached by a broadcast instead).
pub fn flush_subnormals_everywhere() {
    flush_subnormals_everywhere_on(0);
}

/// [`flush_subnormals_everywhere`] with a global pool of `threads` workers (0: rayon's own
/// choice, `RAYON_NUM_THREADS` or one per CPU). A pool built already keeps its size.
pub fn flush_subnormals_everywhere_on(threads: usize) {
    flush_subnormals_on_this_thread();
    let built = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .start_handler(|_| flush_subnormals_on_this_thread())
        .build_global();
    if built.is_err() {
        rayon::broadcast(|_| flush_subnormals_on_this_thread());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gemm_crate_check_names_the_cpus_it_panics_on() {
        fn cpu<'a>(features: &'a [&'a str]) -> impl Fn(&str) -> bool + 'a {
            move |f| features.contains(&f)
        }
        let v3 = [
            "sse4.2", "popcnt", "avx", "avx2", "bmi1", "bmi2", "fma", "lzcnt",
        ];
        assert_eq!(gemm_crate_runs_with(cpu(&[])), Ok(()), "baseline x86-64");
        assert_eq!(
            gemm_crate_runs_with(cpu(&["sse4.2", "popcnt", "avx"])),
            Ok(()),
            "Sandy Bridge"
        );
        assert_eq!(gemm_crate_runs_with(cpu(&v3)), Ok(()), "Haswell");
        // Piledriver: AVX and FMA3, BMI1, LZCNT, no AVX2 or BMI2
        let piledriver = cpu(&["sse4.2", "popcnt", "avx", "fma", "bmi1", "lzcnt"]);
        let err = gemm_crate_runs_with(piledriver).unwrap_err();
        assert!(err.contains("has FMA but not avx2, bmi2"), "{err}");
        let skylake_x = [
            "sse4.2", "popcnt", "avx", "avx2", "bmi1", "bmi2", "fma", "lzcnt", "avx512f",
            "avx512bw", "avx512cd", "avx512dq", "avx512vl",
        ];
        assert_eq!(gemm_crate_runs_with(cpu(&skylake_x)), Ok(()), "Skylake-X");
        // Knights Landing: AVX-512 F and CD without BW, DQ and VL
        let knl = cpu(&[
            "sse4.2", "popcnt", "avx", "avx2", "bmi1", "bmi2", "fma", "lzcnt", "avx512f",
            "avx512cd",
        ]);
        let err = gemm_crate_runs_with(knl).unwrap_err();
        assert!(
            err.contains("has AVX-512F but not avx512bw, avx512dq, avx512vl"),
            "{err}"
        );
        // this machine: the suite runs here, so the gemm crate does
        assert_eq!(gemm_crate_runs_here(), Ok(()));
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn a_flushing_thread_reads_and_makes_no_subnormals() {
        // a thread of its own: the flag stays with it and leaves the test harness's threads alone
        std::thread::spawn(|| {
            let tiny = std::hint::black_box(1e-39f32); // subnormal
            let normal = std::hint::black_box(f32::MIN_POSITIVE);
            assert!(!flushes_subnormals());
            assert_eq!(tiny * 1.0, 1e-39);
            assert!((normal * 0.5).is_subnormal());
            flush_subnormals_on_this_thread();
            assert!(flushes_subnormals());
            assert_eq!(
                std::hint::black_box(tiny) * 1.0,
                0.0,
                "DAZ: a subnormal input reads as 0"
            );
            assert_eq!(
                std::hint::black_box(normal) * 0.5,
                0.0,
                "FTZ: a subnormal result is 0"
            );
        })
        .join()
        .unwrap();
    }
}
