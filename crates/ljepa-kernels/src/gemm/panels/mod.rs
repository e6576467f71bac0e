//! The GEMM's operands: the panel layout of a packed weight ([K][64] per 64 of its rows, 64-byte
//! aligned), the tile's sizes, the split of a product into tasks over rayon's pool, and the
//! transposes the training backward needs. What the kernels of `x86/`, `fused.rs` and `bf16/`
//! read and how their work is divided; the packing intrinsics are in `x86.rs`.

use rayon::prelude::*;

use crate::cpu::{has_avx2_fma, has_avx512};

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Columns of W per panel: four 16-lane vectors.
pub(crate) const NR: usize = 64;
/// Rows of x per register tile.
pub(crate) const MR: usize = 6;
/// K per block: 256 × 64 × 4 B = 64 KB of panel (128 measured the same).
pub(crate) const KC: usize = 256;
/// Rows per task when x is tall (a batch-32 or batch-300 forward): 32 tiles.
pub(crate) const MC: usize = 32 * MR;

/// Hidden units per chunk of the fused MLP (`fused.rs`): fc2's K block, so the chunks' partial
/// sums add in the order `gemm_wt` adds its K blocks and the fused MLP is bit-equal to the two
/// GEMMs.
pub(crate) const HC: usize = KC;

/// Whether [`gemm_wt`](super::gemm_wt), [`PackedWeight`] and the fused blocks built on them (`residual_mlp`,
/// `residual_attention`, `wide_head_attention`) run on this CPU: AVX-512 F/VL/DQ/BW, or AVX2
/// with FMA (the same tile order on 8 lanes, the same bits: `x86/avx2.rs`).
pub fn small_gemm_available() -> bool {
    has_avx512() || has_avx2_fma()
}

/// A raw pointer that tasks writing disjoint parts of one buffer may share.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub(crate) *mut f32);

// SAFETY: the packed weight is read-only once built.
unsafe impl Sync for PackedWeight {}
// SAFETY: every task writes a disjoint set of output elements (its rows × its panels).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// Through a method, so closures capture the whole (Sync) wrapper, not its raw field.
    pub(crate) fn ptr(&self) -> *mut f32 {
        self.0
    }
}

/// A weight [N, K] already in the kernel's layout: every panel of 64 rows transposed to
/// [K][64] (zero-padded past N), 64-byte aligned, panels one after another. Packing on every
/// call was 15 % of a batch-1 forward, mostly waiting for the weights to arrive from L3 in
/// short strided streams; a packed panel is one sequential block. Costs a copy of the weight.
pub struct PackedWeight {
    n: usize,
    k: usize,
    store: Vec<f32>,
    skip: usize,
}

impl PackedWeight {
    /// Packs `w` [N, K] (row-major). Panics where the small GEMM does not run (check
    /// [`small_gemm_available`]).
    pub fn new(w: &[f32], n: usize, k: usize) -> Self {
        assert!(w.len() >= n * k);
        let wide = has_avx512();
        Self::with_panels(n, k, |c0, cols, bp| {
            // SAFETY: AVX-512F checked when `wide`, else AVX2 + FMA (asserted in with_panels);
            // w covers [N, K], bp one panel.
            #[cfg(target_arch = "x86_64")]
            if wide {
                unsafe { x86::pack_panel(w, k, c0, cols, bp) }
            } else {
                unsafe { x86::pack_panel_avx2(w, k, c0, cols, bp) }
            }
        })
    }

    /// Packs W = wtᵀ [N, K] from its transpose `wt` [K, N] (row-major): the right operands of
    /// the training backward (Wᵀ for dx = g·W, xᵀ for dW = gᵀ·x), read as they lie. A panel's row
    /// kk is `wt`'s row kk over the panel's 64 columns, so this is a copy of contiguous runs,
    /// where packing W itself transposes (and copying wt transposed first, then packing that,
    /// transposed twice). The same store as `new(W)`, value for value (unit test).
    pub fn from_transposed(wt: &[f32], n: usize, k: usize) -> Self {
        assert!(wt.len() >= n * k);
        Self::with_panels(n, k, |c0, cols, bp| {
            for (kk, dst) in bp.chunks_exact_mut(NR).enumerate() {
                dst[..cols].copy_from_slice(&wt[kk * n + c0..kk * n + c0 + cols]);
            }
        })
    }

    /// The zeroed, 64-byte aligned store of [N, K]'s panels, each [K][64] filled by
    /// `fill(c0, cols, panel)` for the weight's rows c0..c0 + cols. Panics where the small GEMM
    /// does not run.
    fn with_panels(n: usize, k: usize, mut fill: impl FnMut(usize, usize, &mut [f32])) -> Self {
        assert!(
            small_gemm_available(),
            "small_gemm needs AVX-512F or AVX2 + FMA"
        );
        let panels = n.div_ceil(NR);
        let mut store = vec![0f32; panels * k * NR + 16];
        let skip = store.as_ptr().align_offset(64);
        if k > 0 {
            // Sequential on purpose: this runs inside a OnceLock's init, and a rayon join here
            // would let this thread steal other work meanwhile, which could be a forward
            // asking for the same OnceLock (a re-entrant init). It runs once per weight.
            for (p, bp) in store[skip..skip + panels * k * NR]
                .chunks_mut(k * NR)
                .enumerate()
            {
                let c0 = p * NR;
                fill(c0, NR.min(n - c0), bp);
            }
        }
        Self { n, k, store, skip }
    }

    /// Every packed value rounded to bf16 (ties to even; the zero padding stays zero): the f32
    /// tile's operand for bf16 products, rounded after packing rather than copied to round.
    pub(crate) fn round_bf16(&mut self) {
        crate::math::round_bf16_in_place(&mut self.store);
    }

    /// [N, K] of the weight this packs.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    pub(crate) fn panel(&self, p: usize) -> *const f32 {
        self.store[self.skip + p * self.k * NR..].as_ptr()
    }

    /// Every panel, one after another (what the tests compare).
    #[cfg(test)]
    pub(crate) fn panels(&self) -> &[f32] {
        &self.store[self.skip..self.skip + self.n.div_ceil(NR) * self.k * NR]
    }
}

/// The weight operand of [`gemm_wt`](super::gemm_wt).
#[derive(Clone, Copy)]
pub enum Weights<'a> {
    /// [N, K] row-major, as an `nn.Linear` stores it: packed panel by panel during the call
    Rows(&'a [f32]),
    /// Already in the kernel's panel layout ([`PackedWeight`]), packed once and reused.
    Packed(&'a PackedWeight),
}

/// Runs `task(r0, rows, p0, p1)` on rayon's pool for every (row chunk, group of panels): the
/// chunks as given, the panels grouped so that there are enough tasks for rayon to balance two
/// or more threads, few enough that each packs (or reads) a panel for many rows.
pub(crate) fn for_each_task(
    m: usize,
    (row_chunks, chunk_rows): (usize, usize),
    panels: usize,
    task: impl Fn(usize, usize, usize, usize) + Sync,
) {
    let want_tasks = 2 * rayon::current_num_threads();
    let panel_groups = want_tasks.div_ceil(row_chunks).clamp(1, panels);
    let group = panels.div_ceil(panel_groups);
    let panel_groups = panels.div_ceil(group);
    (0..row_chunks * panel_groups)
        .into_par_iter()
        .for_each(|t| {
            let (rc, pg) = (t / panel_groups, t % panel_groups);
            let r0 = rc * chunk_rows;
            let p0 = pg * group;
            task(r0, chunk_rows.min(m - r0), p0, (p0 + group).min(panels));
        });
}

/// How `m` rows are split into tasks: (chunks, rows per chunk, a multiple of MR). One chunk up
/// to 2·MC rows; a function of the shape alone, so the split never depends on the thread count.
pub(crate) fn row_split(m: usize) -> (usize, usize) {
    let row_chunks = if m <= 2 * MC { 1 } else { m.div_ceil(MC) };
    let chunk_rows = m.div_ceil(row_chunks).div_ceil(MR) * MR;
    (m.div_ceil(chunk_rows), chunk_rows)
}

/// `src` [rows, cols] (row-major) transposed into a fresh [cols, rows] (the training
/// backward's `gᵀ`): with AVX2, 8 × 8 register transposes (`x86::transpose_avx2`: 12 % of a
/// bf16 fine-tuning step on the f32 tile went to the scalar loop); else in 16 × 16 blocks, whose
/// reads and writes stay in a few cache lines. Only moves: both give the same values.
pub fn transpose(src: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert!(src.len() >= rows * cols);
    let mut out = crate::alloc::output_buffer(rows * cols);
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2_fma() {
        // SAFETY: AVX2 + FMA checked; the sizes are asserted inside
        unsafe { x86::transpose_avx2(src, rows, cols, &mut out) };
        return out;
    }
    transpose_portable(src, rows, cols, &mut out);
    out
}

/// [`transpose`] without SIMD, into `out` (written whole).
pub(crate) fn transpose_portable(src: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    const B: usize = 16;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    out[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}
