//! The `gemm` crate as the fallback matmul of the inference paths: where the small GEMM does
//! not run (no AVX-512) or `LJEPA_GEMM=crate` asks for it, to measure the two against each other.

/// `out[M, N] = x[M, K] · w[N, K]ᵀ` through the `gemm` crate on rayon's pool (`out` is only
/// written, never read).
pub fn gemm_crate_wt(x: &[f32], w: &[f32], m: usize, n: usize, k: usize, out: &mut [f32]) {
    assert!(x.len() >= m * k && w.len() >= n * k && out.len() >= m * n);
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        ::gemm::Parallelism::Rayon(threads)
    } else {
        ::gemm::Parallelism::None
    };
    // SAFETY: the pointers cover m·k, n·k and m·n f32 values with the strides given (asserted
    // above); the destination is not read (read_dst false), so its contents do not matter.
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    };
}
