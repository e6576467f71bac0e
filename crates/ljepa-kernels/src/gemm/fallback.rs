//! The `gemm` crate as the fallback matmul of the inference paths: where the small GEMM does
//! not run (neither AVX-512 nor AVX2 + FMA) or `LJEPA_GEMM=crate` asks for it, to measure the
//! two against each other.
//!
//! The `gemm` crate picks its kernel from the product's shape: a row's sums come out in other
//! bits in a 1-row product than in a 64-row one (docs/kernels.md §5), so a sample's numbers
//! would follow `--batch`. Here every call of it has one shape — [`GEMM_CRATE_ROW_BLOCK`] rows
//! of x by [`GEMM_CRATE_COL_BLOCK`] rows of W, the tails zero-padded — and within one shape an
//! element's sum does not depend on where it sits or what the other rows hold. The tiles run
//! on rayon's pool, each one single-threaded call, so the thread count does not reach the sums
//! either; splitting W as well keeps both threads busy on a batch-1 window's single row block.

use std::borrow::Cow;

use rayon::prelude::*;

/// Rows of x per call of the `gemm` crate: a batch-1 predictor window (45 tokens) in one block,
/// a single row padded 64-fold (a 1-row product is bound by reading the weight, which a block
/// reads once too).
pub const GEMM_CRATE_ROW_BLOCK: usize = 64;

/// Rows of W (output columns) per call of the `gemm` crate.
pub const GEMM_CRATE_COL_BLOCK: usize = 128;

/// `out[M, N] = x[M, K] · w[N, K]ᵀ` through the `gemm` crate in tiles of one shape (see the
/// module note); `out` is only written, never read.
pub fn gemm_crate_wt(x: &[f32], w: &[f32], m: usize, n: usize, k: usize, out: &mut [f32]) {
    const B: usize = GEMM_CRATE_ROW_BLOCK;
    const C: usize = GEMM_CRATE_COL_BLOCK;
    assert!(x.len() >= m * k && w.len() >= n * k && out.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    // block `i` of `len` rows of a row-major [.., k] matrix, zero-padded to `size` rows where it
    // is the short last one (only that one is copied)
    let block = |v: &'_ [f32], len: usize, size: usize, i: usize| -> Vec<f32> {
        let rows = size.min(len - i * size);
        let mut b = vec![0.0f32; size * k];
        b[..rows * k].copy_from_slice(&v[i * size * k..(i * size + rows) * k]);
        b
    };
    let w_tail = (!n.is_multiple_of(C)).then(|| block(w, n, C, n / C));
    let col_blocks = n.div_ceil(C);
    out[..m * n]
        .par_chunks_mut(B * n)
        .enumerate()
        .for_each(|(rb, o)| {
            let rows = o.len() / n;
            let xb: Cow<[f32]> = if rows == B {
                Cow::Borrowed(&x[rb * B * k..(rb + 1) * B * k])
            } else {
                Cow::Owned(block(x, m, B, rb))
            };
            let tiles: Vec<Vec<f32>> = (0..col_blocks)
                .into_par_iter()
                .map(|cb| {
                    let wb = match &w_tail {
                        Some(tail) if cb == n / C => tail.as_slice(),
                        _ => &w[cb * C * k..(cb + 1) * C * k],
                    };
                    let mut tile = vec![0.0f32; B * C];
                    tile_wt(&xb, wb, k, &mut tile);
                    tile
                })
                .collect();
            for (cb, tile) in tiles.iter().enumerate() {
                let (c0, cols) = (cb * C, C.min(n - cb * C));
                for r in 0..rows {
                    o[r * n + c0..r * n + c0 + cols].copy_from_slice(&tile[r * C..r * C + cols]);
                }
            }
        });
}

/// One tile: `o[B, C] = xb[B, K] · wb[C, K]ᵀ` on the calling thread.
fn tile_wt(xb: &[f32], wb: &[f32], k: usize, o: &mut [f32]) {
    const B: usize = GEMM_CRATE_ROW_BLOCK;
    const C: usize = GEMM_CRATE_COL_BLOCK;
    assert!(xb.len() == B * k && wb.len() == C * k && o.len() == B * C);
    // SAFETY: the pointers cover B·k, C·k and B·C f32 values with the strides given (asserted
    // above); the destination is not read (read_dst false), so its contents do not matter.
    unsafe {
        ::gemm::gemm(
            B,
            C,
            k,
            o.as_mut_ptr(),
            1,
            C as isize,
            false,
            xb.as_ptr(),
            1,
            k as isize,
            wb.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            ::gemm::Parallelism::None,
        )
    };
}
