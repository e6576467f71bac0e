//! The AMX kernel of the bf16 GEMM, in `asm!` (the tile intrinsics are not stable Rust; the
//! assembler knows the mnemonics). Callers check `cpu::has_amx_bf16()`, which also asks Linux
//! for the tile data once.
//!
//! Eight tiles of 16 rows × 64 bytes: tmm0–3 accumulate a 32 × 32 block of the output (f32),
//! tmm4–5 hold 32 rows × 32 k of the activations, tmm6–7 32 k × 32 columns of the weight. Per
//! step of 32 k: four tile loads and four `tdpbf16ps` (each 16 × 16 × 32 products), the whole K
//! in the tiles, so each output is one f32 sum in the instruction's own k order. A 16-row block
//! (tmm0–1, tmm4) takes a short tail, so 72 rows run as 32 + 32 + 16 rather than 96.
//!
//! Each step prefetches the weight's next step (2 KB, contiguous in the packed panels; past a
//! panel's last step, the next panel's first) into L1. Why: the 32-row activation block stays in
//! L1 across panels, but the weight streams from L2, and with two weight tile registers nothing
//! else hides a tile load's L2 latency from the products that wait on it. Measured on one thread
//! (`examples/amx_probe.rs` of the kernel crate, interleaved runs): the DINOv2 shapes from
//! 260–300 to 315–360 GFLOP/s. Prefetching the activations too (in a step-contiguous layout)
//! gained nothing more and slowed the predictor's K = 2048 product.

use std::arch::asm;
use std::cell::RefCell;

use super::{round_rows, PackedWeightBf16, AMX_KB, AMX_NR};
use crate::gemm::epilogue::{finish_row, Epilogue};

thread_local! {
    /// One thread's activations rounded to bf16, [rows][kp].
    static ROWS: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// The tile configuration (palette 1): tiles 0–7 each 16 rows of 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

const CONFIG: TileConfig = {
    let mut c = [0u8; 64];
    c[0] = 1;
    let mut t = 0;
    while t < 8 {
        c[16 + 2 * t] = 64; // colsb, little-endian u16
        c[48 + t] = 16; // rows
        t += 1;
    }
    TileConfig(c)
};

/// One task: `rows` rows of `x` ([rows, k], output row 0 being row `r0` of the whole output at
/// `out`) × the columns of AMX panels `p0..p1`.
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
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
    let (k, kp) = (w.k, w.kp);
    let rows_padded = padded_rows(rows);
    ROWS.with(|buf| {
        let mut buf = buf.borrow_mut();
        let a = round_rows(x, rows, rows_padded, k, kp, &mut buf);
        task_on_rows(a, rows, w, epilogue, r0, out, p0, p1);
    });
}

/// Rows as the kernel runs them: 32-row blocks, the last one 16 rows when at most 16 remain.
pub(super) fn padded_rows(rows: usize) -> usize {
    let full = rows / 32 * 32;
    match rows - full {
        0 => full,
        1..=16 => full + 16,
        _ => full + 32,
    }
}

/// As [`task`] on activations already rounded: `a` holds [`padded_rows`]`(rows)` rows of the
/// weight's padded K as bf16 (zeros past K and past `rows`), starting on a 64-byte boundary —
/// for callers that write their bf16 rows directly (attention's q and probabilities).
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn task_on_rows(
    a: &[u16],
    rows: usize,
    w: &PackedWeightBf16,
    epilogue: Epilogue,
    r0: usize,
    out: *mut f32,
    p0: usize,
    p1: usize,
) {
    let (n, kp) = (w.n, w.kp);
    let rows_padded = padded_rows(rows);
    assert!(a.len() >= rows_padded * kp && a.as_ptr().align_offset(64) == 0);
    let lda = kp * 2;
    let steps = kp / AMX_KB;
    // SAFETY: the configuration is valid for palette 1 on every AMX CPU.
    asm!("ldtilecfg [{}]", in(reg) CONFIG.0.as_ptr(), options(nostack, readonly));
    let mut scratch = [0f32; 32 * 32];
    let mut r = 0;
    while r < rows_padded {
        let tall = rows_padded - r >= 32;
        let live_rows = (rows - r).min(if tall { 32 } else { 16 });
        let ar = a.as_ptr().add(r * kp);
        for p in p0..p1 {
            let c0 = p * AMX_NR;
            let cols = AMX_NR.min(n - c0);
            let b = w.panel(p, AMX_NR);
            // straight into the output when the block is whole, else via the scratch
            let whole = cols == AMX_NR && live_rows == if tall { 32 } else { 16 };
            let (c, ldc) = if whole {
                (out.add(r * n + c0), n * 4)
            } else {
                (scratch.as_mut_ptr(), AMX_NR * 4)
            };
            if tall {
                block32(ar, lda, b, steps, c, ldc);
            } else {
                block16(ar, lda, b, steps, c, ldc);
            }
            for i in 0..live_rows {
                let y = std::slice::from_raw_parts_mut(out.add((r + i) * n + c0), cols);
                if !whole {
                    y.copy_from_slice(&scratch[i * AMX_NR..i * AMX_NR + cols]);
                }
                finish_row(y, epilogue, n, r0 + r + i, c0);
            }
        }
        r += if tall { 32 } else { 16 };
    }
    // back to the init state: nothing of the tiles to save on a context switch
    asm!("tilerelease", options(nostack, nomem));
}

/// `c[32 × 32] = a[32 × 32·steps] · b` for one panel: `a` bf16 rows `lda` bytes apart, `b` the
/// panel's tiles (2 KB per step), `c` f32 rows `ldc` bytes apart. Tiles configured by the caller.
#[inline]
unsafe fn block32(a: *const u16, lda: usize, b: *const u16, steps: usize, c: *mut f32, ldc: usize) {
    asm!(
        "tilezero tmm0",
        "tilezero tmm1",
        "tilezero tmm2",
        "tilezero tmm3",
        "3:",
        "tileloadd tmm4, [{a} + {lda}*1]",
        "tileloadd tmm6, [{b} + {ldb}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "prefetcht0 [{b} + 2048]",
        "prefetcht0 [{b} + 2112]",
        "prefetcht0 [{b} + 2176]",
        "prefetcht0 [{b} + 2240]",
        "prefetcht0 [{b} + 2304]",
        "prefetcht0 [{b} + 2368]",
        "prefetcht0 [{b} + 2432]",
        "prefetcht0 [{b} + 2496]",
        "tileloadd tmm7, [{b} + {ldb}*1 + 1024]",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "prefetcht0 [{b} + 2560]",
        "prefetcht0 [{b} + 2624]",
        "prefetcht0 [{b} + 2688]",
        "prefetcht0 [{b} + 2752]",
        "prefetcht0 [{b} + 2816]",
        "prefetcht0 [{b} + 2880]",
        "prefetcht0 [{b} + 2944]",
        "prefetcht0 [{b} + 3008]",
        "tileloadd tmm5, [{a2} + {lda}*1]",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "prefetcht0 [{b} + 3072]",
        "prefetcht0 [{b} + 3136]",
        "prefetcht0 [{b} + 3200]",
        "prefetcht0 [{b} + 3264]",
        "prefetcht0 [{b} + 3328]",
        "prefetcht0 [{b} + 3392]",
        "prefetcht0 [{b} + 3456]",
        "prefetcht0 [{b} + 3520]",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b} + 3584]",
        "prefetcht0 [{b} + 3648]",
        "prefetcht0 [{b} + 3712]",
        "prefetcht0 [{b} + 3776]",
        "prefetcht0 [{b} + 3840]",
        "prefetcht0 [{b} + 3904]",
        "prefetcht0 [{b} + 3968]",
        "prefetcht0 [{b} + 4032]",
        "add {a}, 64",
        "add {a2}, 64",
        "add {b}, 2048",
        "dec {n}",
        "jnz 3b",
        "tilestored [{c} + {ldc}*1], tmm0",
        "tilestored [{c} + {ldc}*1 + 64], tmm1",
        "tilestored [{c2} + {ldc}*1], tmm2",
        "tilestored [{c2} + {ldc}*1 + 64], tmm3",
        a = inout(reg) a => _,
        a2 = inout(reg) a.byte_add(16 * lda) => _,
        b = inout(reg) b => _,
        n = inout(reg) steps => _,
        lda = in(reg) lda,
        ldb = in(reg) 64usize,
        c = in(reg) c,
        c2 = in(reg) c.byte_add(16 * ldc),
        ldc = in(reg) ldc,
        options(nostack),
    );
}

/// As [`block32`] for 16 rows (`c` 16 × 32).
#[inline]
unsafe fn block16(a: *const u16, lda: usize, b: *const u16, steps: usize, c: *mut f32, ldc: usize) {
    asm!(
        "tilezero tmm0",
        "tilezero tmm1",
        "3:",
        "tileloadd tmm4, [{a} + {lda}*1]",
        "tileloadd tmm6, [{b} + {ldb}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tileloadd tmm7, [{b} + {ldb}*1 + 1024]",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "add {a}, 64",
        "add {b}, 2048",
        "dec {n}",
        "jnz 3b",
        "tilestored [{c} + {ldc}*1], tmm0",
        "tilestored [{c} + {ldc}*1 + 64], tmm1",
        a = inout(reg) a => _,
        b = inout(reg) b => _,
        n = inout(reg) steps => _,
        lda = in(reg) lda,
        ldb = in(reg) 64usize,
        c = in(reg) c,
        ldc = in(reg) ldc,
        options(nostack),
    );
}
