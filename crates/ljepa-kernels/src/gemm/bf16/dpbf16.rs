//! The AVX512-BF16 kernel of the bf16 GEMM (CPUs with `vdpbf16ps` and no AMX tiles): the f32
//! small GEMM's register tile, 6 rows × 64 columns in 24 accumulators, each `vdpbf16ps` adding
//! the products of one pair of k for 16 columns. A row's pair of bf16 values is one 32-bit
//! broadcast; the panel holds the 64 columns' pairs for each pair of k. The whole K stays in
//! the accumulators (no K blocks), so each output is one f32 sum in k order.

use std::arch::x86_64::*;
use std::cell::RefCell;

use super::{round_rows, PackedWeightBf16, DP_NR};
use crate::gemm::epilogue::{finish_row, Epilogue};
use crate::math::tail_mask;

/// Rows per register tile.
const MR: usize = 6;
/// zmm vectors per panel row
const V: usize = DP_NR / 16;

thread_local! {
    /// One thread's activations rounded to bf16, [rows][kp].
    static ROWS: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// One task: `rows` rows of `x` ([rows, k]; row 0 is row `r0` of the output at `out`) × the
/// columns of panels `p0..p1`.
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx512bf16,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn task(
    x: &[f32],
    rows: usize,
    w: &PackedWeightBf16,
    epilogue: Epilogue,
    r0: usize,
    out: *mut f32,
    p0: usize,
    p1: usize,
) {
    let (n, k, kp) = (w.n, w.k, w.kp);
    ROWS.with(|buf| {
        let mut buf = buf.borrow_mut();
        let a = round_rows(x, rows, rows, k, kp, &mut buf);
        for p in p0..p1 {
            let c0 = p * DP_NR;
            let cols = DP_NR.min(n - c0);
            let bp = w.panel(p, DP_NR);
            let mut r = 0;
            while r < rows {
                let tr = MR.min(rows - r);
                let ar = a.as_ptr().add(r * kp);
                let c = out.add(r * n + c0);
                macro_rules! go {
                    ($($r:literal)*) => {
                        match tr {
                            $($r => kernel::<$r>(ar, kp, bp, c, n, cols),)*
                            _ => unreachable!("tile of {tr} rows"),
                        }
                    };
                }
                go!(1 2 3 4 5 6);
                r += tr;
            }
            for r in 0..rows {
                let y = std::slice::from_raw_parts_mut(out.add(r * n + c0), cols);
                finish_row(y, epilogue, n, r0 + r, c0);
            }
        }
    });
}

/// `c[R × cols] = a[R × kp] · bp` (bf16 in, f32 out), `a` rows `kp` apart, `c` rows `ldc` apart.
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn kernel<const R: usize>(
    a: *const u16,
    kp: usize,
    bp: *const u16,
    c: *mut f32,
    ldc: usize,
    cols: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); V]; R];
    let rows: [*const u32; R] = std::array::from_fn(|i| a.add(i * kp) as *const u32);
    for q in 0..kp / 2 {
        let b: [__m512bh; V] = std::array::from_fn(|v| {
            std::mem::transmute::<__m512i, __m512bh>(_mm512_load_si512(
                bp.add(q * 2 * DP_NR + 32 * v) as *const __m512i,
            ))
        });
        for (acc, row) in acc.iter_mut().zip(&rows) {
            let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(
                row.add(q).read_unaligned() as i32,
            ));
            for v in 0..V {
                acc[v] = _mm512_dpbf16_ps(acc[v], av, b[v]);
            }
        }
    }
    // columns beyond `cols` are padding: masked out of the stores
    let masks: [__mmask16; V] = std::array::from_fn(|v| tail_mask(cols.saturating_sub(16 * v)));
    for (i, acc) in acc.iter().enumerate() {
        let row = c.add(i * ldc);
        for v in 0..V {
            _mm512_mask_storeu_ps(row.add(16 * v), masks[v], acc[v]);
        }
    }
}
