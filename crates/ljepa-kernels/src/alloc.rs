//! Memory: output buffers that the kernels write whole (no zero fill), and the allocator set-up
//! that binaries opt into.

/// An output buffer that the kernel overwrites completely before anything reads it: a zeroed
/// `vec!` costs a `memset` pass (7 % of an encode, with candle's own zero-filled matmul outputs).
pub fn output_buffer(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: f32 has no invalid bit patterns, and every caller writes all n elements before
    // the buffer is read or returned.
    #[allow(clippy::uninit_vec)]
    unsafe {
        v.set_len(n)
    };
    v
}

/// Makes glibc's malloc keep freed memory instead of handing it back to the kernel. candle
/// allocates a fresh Vec for every op output; above glibc's mmap threshold each one is a new
/// mapping whose pages fault in and get zeroed by the kernel (page faults, `clear_page`, cgroup
/// accounting: ~18 % of a batch-300 predictor forward in `perf`). With mmap off and trimming off,
/// freed blocks are reused from the heap. Measured: 4.2 → 3.1-3.3 CPU-s per batch-300 forward.
/// Costs resident memory (the heap keeps its high-water mark), so binaries opt in; a no-op off
/// glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_MAX: i32 = -4;
        // SAFETY: mallopt only changes allocator parameters; called before heavy allocation.
        unsafe {
            mallopt(M_MMAP_MAX, 0);
            mallopt(M_TRIM_THRESHOLD, i32::MAX);
        }
    }
}
