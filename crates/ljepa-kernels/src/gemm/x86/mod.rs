//! The x86-64 part of the GEMM: AVX-512 intrinsics for the register tile and the prefetching
//! (the panel packing is `panels/x86.rs`, the GELU epilogue `epilogue/x86.rs`). The fused blocks'
//! tasks are in `fused.rs`, the AVX2 + FMA tile in `avx2.rs`. Every function
//! here requires AVX-512 F (callers check `cpu::has_avx512()`) unless it is in `avx2.rs` or its
//! name ends in `_avx2` (AVX2 and FMA, `cpu::has_avx2_fma()`), `_portable` (any CPU) or `_on`
//! (a body generic over the width, inlined into a wrapper of each).

use super::epilogue::{finish_row, Epilogue};
use super::panels::x86::{pack_panel, pack_panel_avx2};
use super::panels::{Weights, KC, MR, NR};
use crate::math::tail_mask;

pub(crate) mod avx2;
mod fused;
pub(crate) use fused::{
    add_partials, add_partials_avx2, wide_head, wide_head_avx2, AttentionTask, MlpTask,
};

/// zmm vectors per panel row
const V: usize = NR / 16;
use std::arch::x86_64::*;
use std::cell::RefCell;

thread_local! {
    /// One thread's transposed panel, [K][32].
    static PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// One task: rows `r0..r0 + rows` × the columns of panels `p0..p1`.
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn task(
    x: &[f32],
    w: Weights,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: *mut f32,
    r0: usize,
    rows: usize,
    p0: usize,
    p1: usize,
) {
    task_on::<true>(x, w, n, k, epilogue, out, r0, rows, p0, p1)
}

/// As [`task`] on AVX2 + FMA (the same bits: `avx2.rs`).
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn task_avx2(
    x: &[f32],
    w: Weights,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: *mut f32,
    r0: usize,
    rows: usize,
    p0: usize,
    p1: usize,
) {
    task_on::<false>(x, w, n, k, epilogue, out, r0, rows, p0, p1)
}

/// The body of [`task`] (`WIDE`: AVX-512) and [`task_avx2`], compiled into each.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn task_on<const WIDE: bool>(
    x: &[f32],
    w: Weights,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: *mut f32,
    r0: usize,
    rows: usize,
    p0: usize,
    p1: usize,
) {
    PANEL.with(|store| {
        let mut store = store.borrow_mut();
        for p in p0..p1 {
            let c0 = p * NR;
            let cols = NR.min(n - c0);
            let bp = match w {
                Weights::Rows(w) => {
                    let buf = aligned(&mut store, k * NR);
                    if WIDE {
                        pack_panel(w, k, c0, cols, buf);
                    } else {
                        pack_panel_avx2(w, k, c0, cols, buf);
                    }
                    buf.as_ptr()
                }
                Weights::Packed(pw) => pw.panel(p),
            };
            // Fetch the next panel into L2, a slice per tile, while this one computes.
            // Unpacked, its weight rows are one contiguous block that packing reads as 16
            // short strided streams, which the hardware prefetcher does not pick up (the
            // loads missed on every line).
            let mut fetch = if p + 1 < p1 {
                match w {
                    Weights::Rows(w) => {
                        let c1 = c0 + NR;
                        let bytes = NR.min(n - c1) * k * 4;
                        Prefetch::new(w.as_ptr().add(c1 * k), bytes, rows, k)
                    }
                    Weights::Packed(pw) => Prefetch::new(pw.panel(p + 1), k * NR * 4, rows, k),
                }
            } else {
                Prefetch::none()
            };
            let a = x.as_ptr().add(r0 * k);
            let c = out.add(r0 * n + c0);
            panel_product_on::<WIDE>(a, k, rows, bp, k, c, n, false, cols, &mut fetch);
            // the tiles are done for every k: apply the epilogue while they are warm
            for r in r0..r0 + rows {
                let y = std::slice::from_raw_parts_mut(out.add(r * n + c0), cols);
                finish_row(y, epilogue, n, r, c0);
            }
        }
    });
}

/// `len` values of `buf` (grown as needed) starting on a 64-byte boundary: the kernel's
/// panel loads are aligned, and an unaligned panel would split every vector load over two
/// cache lines (malloc gives 16-byte alignment).
pub(crate) fn aligned(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len + 16 {
        buf.resize(len + 16, 0.0);
    }
    let skip = buf.as_ptr().align_offset(64);
    &mut buf[skip..skip + len]
}

/// Lines of a block to bring into L2 while the tiles of one panel compute: a slice before
/// each tile, so the loads spread over the panel's work instead of queueing at its start.
pub(crate) struct Prefetch {
    base: *const i8,
    lines: usize,
    fetched: usize,
    per_tile: usize,
}

impl Prefetch {
    /// `bytes` from `base`, spread over the tiles of a `rows` × `k` product.
    pub(crate) fn new(base: *const f32, bytes: usize, rows: usize, k: usize) -> Self {
        let lines = bytes.div_ceil(64);
        let tiles = (rows.div_ceil(MR) * k.div_ceil(KC)).max(1);
        Self {
            base: base as *const i8,
            lines,
            fetched: 0,
            per_tile: lines.div_ceil(tiles),
        }
    }

    pub(crate) fn none() -> Self {
        Self {
            base: std::ptr::null(),
            lines: 0,
            fetched: 0,
            per_tile: 0,
        }
    }

    #[inline(always)]
    unsafe fn step(&mut self) {
        let upto = (self.fetched + self.per_tile).min(self.lines);
        for line in self.fetched..upto {
            _mm_prefetch::<_MM_HINT_T1>(self.base.add(line * 64));
        }
        self.fetched = upto;
    }
}

/// `c[rows × cols] (+)= a[rows × k] · bp[k × 64]` for one packed panel `bp`, tile by tile,
/// K in blocks of KC (each block's sum added to the last: the order every caller shares).
/// `a` and `c` have row strides `lda` and `ldc`; `accumulate` adds the first block to `c`
/// too. On the AVX-512 tile (`WIDE`) or the AVX2 one, inlined into its caller's target features
/// (the callers are `target_feature` functions of one or the other).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn panel_product_on<const WIDE: bool>(
    a: *const f32,
    lda: usize,
    rows: usize,
    bp: *const f32,
    k: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
    fetch: &mut Prefetch,
) {
    let mut kb = 0;
    while kb < k {
        let kc = KC.min(k - kb);
        let mut r = 0;
        while r < rows {
            fetch.step();
            let tr = MR.min(rows - r);
            let (ar, cr) = (a.add(r * lda + kb), c.add(r * ldc));
            let (bk, acc) = (bp.add(kb * NR), accumulate || kb > 0);
            if WIDE {
                tile(tr, ar, lda, bk, kc, cr, ldc, acc, cols);
            } else {
                tile_avx2(tr, ar, lda, bk, kc, cr, ldc, acc, cols);
            }
            r += tr;
        }
        kb += kc;
    }
}

/// One register tile of `rows` ≤ MR rows, dispatched to a kernel with the row count fixed at
/// compile time (so its accumulators live in registers).
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    rows: usize,
    a: *const f32,
    lda: usize,
    bp: *const f32,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
) {
    macro_rules! go {
        ($($r:literal)*) => {
            match rows {
                $($r => kernel::<$r>(a, lda, bp, kc, c, ldc, accumulate, cols),)*
                _ => unreachable!("tile of {rows} rows"),
            }
        };
    }
    go!(1 2 3 4 5 6)
}

/// As [`tile`] on the AVX2 + FMA kernel.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_avx2(
    rows: usize,
    a: *const f32,
    lda: usize,
    bp: *const f32,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
) {
    macro_rules! go {
        ($($r:literal)*) => {
            match rows {
                $($r => avx2::kernel::<$r>(a, lda, bp, kc, c, ldc, accumulate, cols),)*
                _ => unreachable!("tile of {rows} rows"),
            }
        };
    }
    go!(1 2 3 4 5 6)
}

#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel<const R: usize>(
    a: *const f32,
    lda: usize,
    bp: *const f32,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); V]; R];
    // one pointer per row, so each broadcast is a plain [row + 4·kk] load
    let rows: [*const f32; R] = std::array::from_fn(|i| a.add(i * lda));
    let step = |acc: &mut [[__m512; V]; R], kk: usize| {
        let b: [__m512; V] = std::array::from_fn(|v| _mm512_load_ps(bp.add(kk * NR + 16 * v)));
        for (acc, row) in acc.iter_mut().zip(&rows) {
            let av = _mm512_set1_ps(*row.add(kk));
            for v in 0..V {
                acc[v] = _mm512_fmadd_ps(av, b[v], acc[v]);
            }
        }
    };
    // unrolled by 4: the loop's own increments and branch are shared by 96 FMAs
    let mut kk = 0;
    while kk + 4 <= kc {
        step(&mut acc, kk);
        step(&mut acc, kk + 1);
        step(&mut acc, kk + 2);
        step(&mut acc, kk + 3);
        kk += 4;
    }
    while kk < kc {
        step(&mut acc, kk);
        kk += 1;
    }
    // columns beyond `cols` are padding: mask them out of loads and stores
    let masks: [__mmask16; V] = std::array::from_fn(|v| tail_mask(cols.saturating_sub(16 * v)));
    for (i, acc) in acc.iter().enumerate() {
        let row = c.add(i * ldc);
        for v in 0..V {
            let mut y = acc[v];
            if accumulate {
                y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(masks[v], row.add(16 * v)));
            }
            _mm512_mask_storeu_ps(row.add(16 * v), masks[v], y);
        }
    }
}
