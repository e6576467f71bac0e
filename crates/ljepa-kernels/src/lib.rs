//! The CPU kernels of libero-jepa, on plain slices: no tensor library, slices in and slices out.
//! The main crate's `models::ops` wraps them as candle custom ops (with the fallbacks to candle's
//! own ops on other devices and dtypes); this crate knows nothing of tensors. The design and the
//! measurements behind each kernel are in docs/kernels.md.
//!
//! The modules import downward only, in this order (each uses only those above it):
//!
//! * [`cpu`]: the CPU-feature checks and the one dispatch macro (`simd_dispatch!`);
//! * [`alloc`]: output buffers that are not zero-filled, and the allocator set-up
//!   ([`keep_freed_memory`]);
//! * [`math`]: branch-free erf, exp and GELU that the compiler vectorises;
//! * [`rows`]: row kernels of the inference paths (softmax, LayerNorm, bias + GELU,
//!   bias + residual, the head split);
//! * [`attention`]: softmax attention over a packed qkv (the portable kernel and the AVX-512
//!   small-head kernel);
//! * [`gemm`]: the small AVX-512 GEMM `x·Wᵀ` with its epilogues, its packed weights, and the
//!   fused blocks built on its tiles (the MLP half, the attention half, wide-head attention);
//! * [`train`]: the training kernels with their backward, generic over f32 and f64;
//! * [`rng`]: SplitMix64, the one small generator (the report's bootstrap, the dropout masks);
//! * [`dropout`]: counter-based dropout keep masks.
//!
//! No fast-math anywhere: every variant of a kernel gives the same bits (except where a comment
//! says otherwise, e.g. the GEMM's FMA epilogue), and no result depends on the thread count.

pub mod alloc;
pub mod attention;
pub mod cpu;
pub mod dropout;
pub mod gemm;
pub mod math;
pub mod rng;
pub mod rows;
pub mod train;

pub use alloc::keep_freed_memory;

/// `f` on a pool of its own with `threads` threads: the kernel tests' thread-count comparisons.
#[cfg(test)]
pub(crate) fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// The process set-up of the programs built on this crate (`ljepa`, the benchmarks, the
/// examples): glibc's malloc keeps freed memory ([`keep_freed_memory`]; `LJEPA_NO_MALLOPT=1`
/// opts out) and every thread of rayon's pool and the caller flushes subnormals
/// ([`cpu::flush_subnormals_everywhere`]; `LJEPA_KEEP_SUBNORMALS=1` opts out). Call it first.
pub fn prepare_process() {
    prepare_process_on(0);
}

/// [`prepare_process`] with rayon's global pool built once, with `threads` workers (0: rayon's
/// own choice, `RAYON_NUM_THREADS` or one per CPU; `ljepa --threads`), flushing subnormals
/// unless `LJEPA_KEEP_SUBNORMALS=1` says otherwise.
pub fn prepare_process_on(threads: usize) {
    if std::env::var_os("LJEPA_NO_MALLOPT").is_none() {
        keep_freed_memory();
    }
    if std::env::var_os("LJEPA_KEEP_SUBNORMALS").is_none() {
        cpu::flush_subnormals_everywhere_on(threads);
    } else if threads > 0 {
        // an error means the pool was built already: it keeps its size
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global();
    }
}
