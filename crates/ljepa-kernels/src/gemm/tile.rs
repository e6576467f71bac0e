//! The f32 GEMM itself, `out = epilogue(x·Wᵀ)`: its checks and its tasks, each running the
//! register tile of `x86/` over its rows and panels.

use super::epilogue::Epilogue;
use super::panels::{for_each_task, row_split, SharedOut, Weights, NR};
#[cfg(target_arch = "x86_64")]
use super::x86;
use crate::cpu::{has_avx2_fma, has_avx512};

/// `out[M, N] = epilogue(x[M, K] · w[N, K]ᵀ)`, all row-major and contiguous. Panics where the
/// small GEMM does not run (check [`small_gemm_available`](super::small_gemm_available)) or a
/// slice is shorter than its shape. AVX-512 and AVX2 give the same bits, except for the GELU
/// epilogue (its reciprocal).
pub fn gemm_wt(
    x: &[f32],
    w: Weights,
    m: usize,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: &mut [f32],
) {
    gemm_wt_on(x, w, m, n, k, epilogue, out, has_avx512())
}

/// [`gemm_wt`] on the AVX-512 tile (`wide`) or the AVX2 one (the tests compare the two where
/// both run).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_wt_on(
    x: &[f32],
    w: Weights,
    m: usize,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: &mut [f32],
    wide: bool,
) {
    assert!(
        if wide { has_avx512() } else { has_avx2_fma() },
        "small_gemm needs AVX-512F or AVX2 + FMA"
    );
    assert!(x.len() >= m * k && out.len() >= m * n);
    match w {
        Weights::Rows(w) => assert!(w.len() >= n * k),
        Weights::Packed(p) => assert_eq!(p.dims(), (n, k), "packed weight of another shape"),
    }
    epilogue.assert_fits(m, n);
    if m == 0 || n == 0 {
        return;
    }
    let panels = n.div_ceil(NR);
    let (row_chunks, chunk_rows) = row_split(m);
    let dst = SharedOut(out.as_mut_ptr());
    for_each_task(m, (row_chunks, chunk_rows), panels, |r0, rows, p0, p1| {
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; the task's rows r0..r0+rows
        // and columns of panels p0..p1 are its own; the slices cover the shapes (asserted above).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            if wide {
                x86::task(x, w, n, k, epilogue, dst.ptr(), r0, rows, p0, p1);
            } else {
                x86::task_avx2(x, w, n, k, epilogue, dst.ptr(), r0, rows, p0, p1);
            }
        }
    });
}
