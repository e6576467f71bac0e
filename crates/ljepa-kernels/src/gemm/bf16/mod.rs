//! `x·Wᵀ` with bf16 inputs and f32 accumulation and output (+ the f32 GEMM's epilogues), for
//! `--dtype bf16`: on the AMX tiles (`tdpbf16ps`), else with AVX512-BF16 (`vdpbf16ps`), else on
//! the f32 small GEMM (AVX-512 or AVX2 + FMA) over the bf16-rounded values. All three compute
//! the same thing — every input rounded to bf16 (round to nearest even, subnormals to zero),
//! products exact in f32, sums in f32 — and differ only in the order of the f32 sums, so they
//! agree to f32 rounding (not bit for bit; docs/kernels.md §8).
//!
//! The weight is rounded and packed once, into the chosen kernel's layout ([`PackedWeightBf16`]);
//! the activations are rounded per call, by each task for its own rows (M·K conversions beside
//! M·N·K products). Which kernel runs is fixed per packed weight, from the CPU alone (never
//! from the shape), and every output element is summed by one task in one fixed order over
//! K, so no result depends on the row count, the chunking of the rows or the thread count.
//!
//! Files: this one (rounding, the packed weight, the task split), `amx.rs` (the tile kernel,
//! in `asm!`: the AMX intrinsics are not stable Rust), `dpbf16.rs` (the AVX512-BF16 kernel).

use rayon::prelude::*;

use std::cell::RefCell;

use super::epilogue::{finish_row, Epilogue};
use super::panels::{for_each_task, PackedWeight, SharedOut, Weights};
use super::tile::gemm_wt;
use crate::cpu::{has_amx_bf16, has_avx512, has_avx512_bf16};
#[cfg(target_arch = "x86_64")]
use crate::math::exp16;
pub use crate::math::{bf16_bits, round_bf16};
use crate::math::{round_bf16_in_place, tail_mask};
use crate::rows::{layer_norm_rows, softmax_rows, RowNorm};

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod dpbf16;
#[cfg(test)]
mod tests;

/// Which kernel computes the bf16 products. Chosen per packed weight; see [`Bf16Kernel::best`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// AMX tiles, `tdpbf16ps`: 16×16 outputs × 32 k per instruction
    Amx,
    /// AVX512-BF16, `vdpbf16ps`: 16 outputs × 2 k per instruction
    Avx512Bf16,
    /// the f32 small GEMM over bf16-rounded values (a CPU with AVX-512 but without BF16, or with
    /// AVX2 + FMA alone): the weight rounded once, the same products, no bf16 instructions
    F32,
}

impl Bf16Kernel {
    /// The fastest kernel this CPU runs, or None where not even the f32 small GEMM runs
    /// (neither AVX-512 nor AVX2 + FMA; the callers then round the inputs themselves and use
    /// their f32 fallback).
    pub fn best() -> Option<Self> {
        [Self::Amx, Self::Avx512Bf16, Self::F32]
            .into_iter()
            .find(|k| k.available())
    }

    /// Whether this CPU has the instructions the kernel needs (checked at run time).
    pub fn available(self) -> bool {
        match self {
            Self::Amx => has_amx_bf16(),
            Self::Avx512Bf16 => has_avx512_bf16(),
            Self::F32 => super::panels::small_gemm_available(),
        }
    }

    /// As recorded in outputs' metadata and printed by the benches.
    pub fn name(self) -> &'static str {
        match self {
            Self::Amx => "amx-bf16",
            Self::Avx512Bf16 => "avx512-bf16",
            Self::F32 => "f32-on-bf16-values",
        }
    }
}

/// AMX: columns per panel (two 16-column tiles).
const AMX_NR: usize = 32;
/// AMX: k per tile step (a tile row is 64 bytes: 32 bf16 of A, or 16 columns × a pair of k of B).
const AMX_KB: usize = 32;
/// AVX512-BF16: columns per panel, four 16-lane vectors (as the f32 GEMM).
const DP_NR: usize = 64;

/// A weight [N, K] rounded to bf16 and laid out for one kernel, 64-byte aligned:
///
/// * AMX: K padded to a multiple of 32 and N to 32; per panel of 32 columns, per step of 32 k,
///   two 1 KB B tiles (columns 0–15, 16–31) in the tile instruction's pair layout,
///   `tile[p][2j + e] = W[c + j][k + 2p + e]`;
/// * AVX512-BF16: K padded to even and N to 64; per panel of 64 columns, per pair of k, the 64
///   columns' pairs (`vdpbf16ps` multiplies lane pairs);
/// * F32: the f32 small GEMM's own [`PackedWeight`] of the rounded values.
///
/// Padding is zeros, whose products add nothing. Costs half an f32 copy of the weight.
pub struct PackedWeightBf16 {
    kernel: Bf16Kernel,
    n: usize,
    k: usize,
    /// K as packed (padded)
    kp: usize,
    store: Vec<u16>,
    skip: usize,
    f32_pack: Option<PackedWeight>,
}

// SAFETY: read-only once built.
unsafe impl Sync for PackedWeightBf16 {}

impl PackedWeightBf16 {
    /// Rounds and packs `w` [N, K] (row-major) for [`Bf16Kernel::best`]. Panics where there is
    /// none (check that `best()` is Some).
    pub fn new(w: &[f32], n: usize, k: usize) -> Self {
        Self::for_kernel(
            Bf16Kernel::best().expect("bf16 GEMM needs AVX-512 or AVX2 + FMA"),
            w,
            n,
            k,
        )
    }

    /// Packs for a given kernel (tests and benches compare them). Panics if this CPU lacks it.
    pub fn for_kernel(kernel: Bf16Kernel, w: &[f32], n: usize, k: usize) -> Self {
        assert!(w.len() >= n * k);
        Self::pack(kernel, w, n, k, false)
    }

    /// Rounds and packs the transpose of `wt` [K, N] (row-major), i.e. the weight W = wtᵀ
    /// [N, K], for [`Bf16Kernel::best`] — the backward's products (dx = g·W packs Wᵀ, dW =
    /// gᵀ·x packs xᵀ) read their operand this way instead of copying it transposed first.
    pub fn new_transposed(wt: &[f32], n: usize, k: usize) -> Self {
        assert!(wt.len() >= n * k);
        let kernel = Bf16Kernel::best().expect("bf16 GEMM needs AVX-512 or AVX2 + FMA");
        Self::pack(kernel, wt, n, k, true)
    }

    /// The packing itself: W [N, K] is `src` row-major, or its transpose when `transposed`.
    /// The values are rounded once, 16 at a time ([`convert`]), and then only moved; panels are
    /// filled in parallel (the training backward packs on every call).
    fn pack(kernel: Bf16Kernel, src: &[f32], n: usize, k: usize, transposed: bool) -> Self {
        assert!(
            kernel.available(),
            "{} is not available here",
            kernel.name()
        );
        let (kp, len) = match kernel {
            Bf16Kernel::Amx => {
                let kp = k.div_ceil(AMX_KB) * AMX_KB;
                (kp, n.div_ceil(AMX_NR) * AMX_NR * kp)
            }
            Bf16Kernel::Avx512Bf16 => {
                let kp = k.div_ceil(2) * 2;
                (kp, n.div_ceil(DP_NR) * DP_NR * kp)
            }
            Bf16Kernel::F32 => {
                // the f32 pack of W (read from its transpose as it lies: the training backward
                // packs Wᵀ and xᵀ on every call), rounded in place
                let mut packed = if transposed {
                    PackedWeight::from_transposed(&src[..n * k], n, k)
                } else {
                    PackedWeight::new(&src[..n * k], n, k)
                };
                packed.round_bf16();
                return Self {
                    kernel,
                    n,
                    k,
                    kp: k,
                    store: Vec::new(),
                    skip: 0,
                    f32_pack: Some(packed),
                };
            }
        };
        let mut bits = vec![0u16; n * k];
        convert(&src[..n * k], &mut bits);
        let mut store = vec![0u16; len + 32];
        let skip = store.as_ptr().align_offset(64);
        let packed = &mut store[skip..skip + len];
        let nr = if kernel == Bf16Kernel::Amx {
            AMX_NR
        } else {
            DP_NR
        };
        // `put(block, c0, cols, k0, ks, stride)`: W[c0 + j][k0 + q] for j < cols, q < ks into
        // block[(q / 2)·stride + 2j + q % 2] — both kernels' layouts are blocks of k pairs of
        // columns; the padding stays zero. Reads run along the source's rows either way.
        let put =
            |block: &mut [u16], c0: usize, cols: usize, k0: usize, ks: usize, stride: usize| {
                let at = |q: usize, j: usize| (q >> 1) * stride + 2 * j + (q & 1);
                if cols == 0 || ks == 0 {
                    return; // all padding
                }
                if transposed {
                    for q in 0..ks {
                        let row = &bits[(k0 + q) * n + c0..][..cols];
                        for (j, &v) in row.iter().enumerate() {
                            block[at(q, j)] = v;
                        }
                    }
                } else {
                    for j in 0..cols {
                        let row = &bits[(c0 + j) * k + k0..][..ks];
                        for (q, &v) in row.iter().enumerate() {
                            block[at(q, j)] = v;
                        }
                    }
                }
            };
        // one panel a task
        packed
            .par_chunks_mut((nr * kp).max(1)) // K = 0: nothing to fill
            .enumerate()
            .for_each(|(panel, out)| {
                let c0 = panel * nr;
                if kernel == Bf16Kernel::Amx {
                    // per step of 32 k, two tiles of 16 columns, each 16 rows of k pairs:
                    // tile[pair][2j + e] = W[c + j][k + 2·pair + e]
                    for (step, blocks) in out.chunks_exact_mut(AMX_NR * AMX_KB).enumerate() {
                        let k0 = step * AMX_KB;
                        let ks = AMX_KB.min(k.saturating_sub(k0));
                        for (tile, block) in blocks.chunks_exact_mut(512).enumerate() {
                            let ct = c0 + tile * 16;
                            let cols = 16.min(n.saturating_sub(ct));
                            put(block, ct, cols, k0, ks, 32);
                        }
                    }
                } else {
                    // per pair of k, the panel's 64 columns' pairs
                    put(out, c0, nr.min(n.saturating_sub(c0)), 0, k, 2 * DP_NR);
                }
            });
        Self {
            kernel,
            n,
            k,
            kp,
            store,
            skip,
            f32_pack: None,
        }
    }

    /// [N, K] of the weight this packs.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// The kernel chosen for this weight when it was packed.
    pub fn kernel(&self) -> Bf16Kernel {
        self.kernel
    }

    /// The first value of panel `p` (of the kernel's panel width).
    #[cfg(target_arch = "x86_64")]
    fn panel(&self, p: usize, nr: usize) -> *const u16 {
        self.store[self.skip + p * nr * self.kp..].as_ptr()
    }

    /// An empty AMX pack, to be [`Self::refill_amx`]ed (one per thread, reused per head).
    fn empty_amx() -> Self {
        Self {
            kernel: Bf16Kernel::Amx,
            n: 0,
            k: 0,
            kp: 0,
            store: Vec::new(),
            skip: 0,
            f32_pack: None,
        }
    }

    /// Re-packs this AMX weight in place (its storage reused) as W [n, k] from `bits`, bf16
    /// values already rounded: W row-major, or its transpose [k, n] when `transposed`. The same
    /// layout as [`Self::pack`] builds, written with whole moves instead of element scatters:
    /// a tile row of W row-major is 16 columns' k pairs, each pair one u32 of the source row;
    /// of the transpose, two source rows interleaved. Attention packs k and vᵀ per head this way
    /// (the general packer's allocations and per-element writes cost as much as the products).
    fn refill_amx(&mut self, bits: &[u16], n: usize, k: usize, transposed: bool) {
        debug_assert_eq!(self.kernel, Bf16Kernel::Amx);
        assert!(bits.len() >= n * k);
        let kp = k.div_ceil(AMX_KB) * AMX_KB;
        let len = n.div_ceil(AMX_NR) * AMX_NR * kp;
        self.store.clear();
        self.store.resize(len + 32, 0);
        self.skip = self.store.as_ptr().align_offset(64);
        (self.n, self.k, self.kp) = (n, k, kp);
        let packed = &mut self.store[self.skip..self.skip + len];
        let row_of = |c: usize, pair: usize| amx_tile_row(kp, c, pair);
        #[cfg(target_arch = "x86_64")]
        if has_avx512() && (transposed || k.is_multiple_of(2)) {
            // SAFETY: AVX-512 (F, BW) checked; the layout and bounds as the loops below
            unsafe { refill_amx_avx512(packed, bits, n, k, kp, transposed) };
            return;
        }
        if !transposed {
            for c in 0..n {
                let row = &bits[c * k..(c + 1) * k];
                let j = c % 16;
                for (pair, two) in row.chunks(2).enumerate() {
                    let at = row_of(c, pair) + 2 * j;
                    packed[at] = two[0];
                    packed[at + 1] = two.get(1).copied().unwrap_or(0);
                }
            }
        } else {
            for kk in (0..k).step_by(2) {
                let r0 = &bits[kk * n..(kk + 1) * n];
                let r1 = (kk + 1 < k).then(|| &bits[(kk + 1) * n..(kk + 2) * n]);
                for c0 in (0..n).step_by(16) {
                    let at = row_of(c0, kk / 2);
                    let dst = &mut packed[at..at + 32];
                    for j in 0..16.min(n - c0) {
                        dst[2 * j] = r0[c0 + j];
                        dst[2 * j + 1] = r1.map_or(0, |r1| r1[c0 + j]);
                    }
                }
            }
        }
    }
}

/// Where an AMX pack holds the tile row of (column c, k pair `pair`), in u16 from the pack's
/// start: the column's panel of 32, the pair's step of 32 k (2 tiles of 512), the column's tile
/// of 16, the pair's row in it. [`PackedWeightBf16::pack`]'s layout.
fn amx_tile_row(kp: usize, c: usize, pair: usize) -> usize {
    let (p, t) = (c / AMX_NR, (c % AMX_NR) / 16);
    let (step, r) = (pair / 16, pair % 16);
    p * AMX_NR * kp + step * AMX_NR * AMX_KB + t * 512 + r * 32
}

/// [`PackedWeightBf16::refill_amx`]'s moves in AVX-512: a tile row of W row-major (16 columns'
/// values of one k pair) is one 32-bit gather across 16 source rows (K even, so a pair is one
/// aligned u32 of its row); of the transpose, two source rows' 16 values zero-extended and
/// interleaved as the pairs' low and high halves. Columns past N and k past K stay the zeros
/// the caller filled.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn refill_amx_avx512(
    packed: &mut [u16],
    bits: &[u16],
    n: usize,
    k: usize,
    kp: usize,
    transposed: bool,
) {
    use std::arch::x86_64::*;
    let tile_row = |c0: usize, pair: usize| amx_tile_row(kp, c0, pair);
    if !transposed {
        let pairs = k / 2;
        // u32 index of (column j, pair 0) relative to column c0's row
        let idx = _mm512_mullo_epi32(
            _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
            _mm512_set1_epi32(pairs as i32),
        );
        for c0 in (0..n).step_by(16) {
            let m = tail_mask(n - c0);
            let base = bits.as_ptr().add(c0 * k) as *const i32;
            for pair in 0..pairs {
                let v = _mm512_mask_i32gather_epi32::<4>(
                    _mm512_setzero_si512(),
                    m,
                    idx,
                    base.add(pair),
                );
                let at = tile_row(c0, pair);
                _mm512_storeu_si512(packed.as_mut_ptr().add(at) as *mut __m512i, v);
            }
        }
    } else {
        for kk in (0..k).step_by(2) {
            for c0 in (0..n).step_by(16) {
                let m = tail_mask(n - c0);
                let lo = _mm256_maskz_loadu_epi16(m, bits.as_ptr().add(kk * n + c0) as *const i16);
                let hi = if kk + 1 < k {
                    _mm256_maskz_loadu_epi16(m, bits.as_ptr().add((kk + 1) * n + c0) as *const i16)
                } else {
                    _mm256_setzero_si256()
                };
                let v = _mm512_or_si512(
                    _mm512_cvtepu16_epi32(lo),
                    _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(hi)),
                );
                let at = tile_row(c0, kk / 2);
                _mm512_storeu_si512(packed.as_mut_ptr().add(at) as *mut __m512i, v);
            }
        }
    }
}

/// Activations per task when the f32 kernel rounds them (16 K values, 64 KB: a task's worth
/// beside the GEMM without a task per row).
const ROUND_CHUNK: usize = 1 << 14;

/// Rows of x per task when x is tall: 8 blocks of 32 (the AMX kernel's row block) and 42 tiles
/// of 6 (the AVX512-BF16 kernel's), about 200 KB of bf16 activations at K = 384.
const CHUNK_ROWS: usize = 256;

/// `out[M, N] = epilogue(bf16(x)[M, K] · bf16(W)[N, K]ᵀ)` in f32, all row-major and
/// contiguous. Panics if a slice is shorter than its shape or the epilogue's operands do not
/// fit (as [`gemm_wt`]).
pub fn gemm_wt_bf16(
    x: &[f32],
    w: &PackedWeightBf16,
    m: usize,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: &mut [f32],
) {
    assert_eq!(w.dims(), (n, k), "packed weight of another shape");
    assert!(x.len() >= m * k && out.len() >= m * n);
    epilogue.assert_fits(m, n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // an empty sum (the tile kernel's step loop needs a step; the f32 GEMM writes nothing)
        for (r, y) in out[..m * n].chunks_exact_mut(n).enumerate() {
            y.fill(0.0);
            finish_row(y, epilogue, n, r, 0);
        }
        return;
    }
    if let Some(p) = &w.f32_pack {
        // no BF16 instructions: the f32 GEMM on rounded activations (exact products); the
        // rounding is element-wise, so how its chunks fall changes nothing (every chunk is
        // written whole: no zero fill first)
        let mut xr = crate::alloc::output_buffer(m * k);
        xr.par_chunks_mut(ROUND_CHUNK)
            .zip(x[..m * k].par_chunks(ROUND_CHUNK))
            .for_each(|(dst, src)| {
                dst.copy_from_slice(src);
                round_bf16_in_place(dst);
            });
        gemm_wt(&xr, Weights::Packed(p), m, n, k, epilogue, out);
        return;
    }
    let nr = match w.kernel {
        Bf16Kernel::Amx => AMX_NR,
        _ => DP_NR,
    };
    let panels = n.div_ceil(nr);
    // a function of the shape alone: chunking never depends on the thread count
    let row_chunks = if m <= 2 * CHUNK_ROWS {
        1
    } else {
        m.div_ceil(CHUNK_ROWS)
    };
    // whole 32-row blocks per chunk (the AMX kernel pads a chunk's last block: 1,576 rows as
    // 7 × 226 ran 7 × 240, as 6 × 256 + 40 they run 1,584)
    let chunk_rows = m.div_ceil(row_chunks).div_ceil(32) * 32;
    let row_chunks = m.div_ceil(chunk_rows);
    let dst = SharedOut(out.as_mut_ptr());
    for_each_task(m, (row_chunks, chunk_rows), panels, |r0, rows, p0, p1| {
        let xs = &x[r0 * k..(r0 + rows) * k];
        // SAFETY: the kernel is available (checked when packing); the task's rows r0..r0+rows
        // and the columns of panels p0..p1 are its own, and the slices cover the shapes
        // (asserted above).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let o = dst.ptr().add(r0 * n);
            match w.kernel {
                Bf16Kernel::Amx => amx::task(xs, rows, w, epilogue, r0, o, p0, p1),
                _ => dpbf16::task(xs, rows, w, epilogue, r0, o, p0, p1),
            }
        }
    });
}

/// The predictor's attention half (`gemm::residual_attention`) with the out-projection's
/// products in bf16 and the in-projection and heads in f32, as `--dtype bf16` runs it, fused
/// where `proj` is packed for the `F32` kernel (no bf16 instructions: the merged heads are
/// rounded before the f32 tile). Returns false, writing nothing, on the bf16-instruction kernels
/// (their callers run the three parts) or where the f32 version would (D not a multiple of 64).
#[allow(clippy::too_many_arguments)]
pub fn residual_attention_bf16(
    x: &[f32],
    dims: (usize, usize),
    qkv: &PackedWeight,
    bq: &[f32],
    heads: usize,
    scale: f32,
    proj: &PackedWeightBf16,
    bo: &[f32],
    out: &mut [f32],
) -> bool {
    match &proj.f32_pack {
        Some(p) => super::fused::residual_attention_rounding(
            x, dims, qkv, bq, heads, scale, p, bo, out, true,
        ),
        None => false,
    }
}

thread_local! {
    /// One thread's q, k, v [L][hd] (bias added), logits and probabilities [L][L] and head
    /// output [L][hd], for [`wide_head_attention_bf16`] off the AMX kernel.
    static HEAD_BUFS: RefCell<[Vec<f32>; 6]> = const {
        RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()])
    };
}

/// Self-attention for wide heads (DINOv2's 64) with bf16 products, as the f32
/// [`super::wide_head_attention`] takes it: `out` [B, L, D] (heads merged) from the packed
/// projection `y` [B, L, 3D] without its bias, `bias` [3D], logits not scaled (DINOv2 folds the
/// scale into q). Both products, q·kᵀ and p·v, take bf16 inputs (q, k, v and the probabilities
/// rounded) and sum in f32, as torch's bf16 autocast runs its attention; the softmax is f32.
/// One task per (sample, head): k packed as the first product's weight and vᵀ as the second's
/// (on AMX: `amx_head`, on the task's own thread; elsewhere the general packer and
/// [`gemm_wt_bf16`]). A head's numbers depend only on its own rows.
pub fn wide_head_attention_bf16(
    y: &[f32],
    bias: &[f32],
    (b, l): (usize, usize),
    heads: usize,
    out: &mut [f32],
) {
    let kernel = Bf16Kernel::best().expect("bf16 GEMM needs AVX-512 or AVX2 + FMA");
    if kernel == Bf16Kernel::F32 {
        // no bf16 instructions: the f32 kernel's heads, rounding both products' inputs
        return super::fused::wide_head_attention_rounding(y, bias, (b, l), heads, out, true);
    }
    let d = super::fused::wide_head_width(y, bias, (b, l), heads, out);
    let hd = d / heads;
    if b == 0 || l == 0 || d == 0 {
        return;
    }
    let dst = SharedOut(out.as_mut_ptr());
    (0..b * heads).into_par_iter().for_each(|t| {
        let (sample, h) = (t / heads, t % heads);
        let rows = &y[sample * l * 3 * d..(sample + 1) * l * 3 * d];
        // SAFETY: this task alone writes head h's columns of sample `sample`: rows
        // sample·L.. of `out`, columns h·hd.., row stride D
        let head_out = unsafe { dst.ptr().add(sample * l * d + h * hd) };
        #[cfg(target_arch = "x86_64")]
        if kernel == Bf16Kernel::Amx {
            // SAFETY: AMX available (the kernel chosen); `head_out` as above
            return unsafe { amx_head(rows, bias, l, heads, h, head_out) };
        }
        HEAD_BUFS.with(|bufs| {
            let [q, k, v, logits, probs, o] = &mut *bufs.borrow_mut();
            for buf in [&mut *q, &mut *k, &mut *v, &mut *o] {
                buf.resize(l * hd, 0.0);
            }
            logits.resize(l * l, 0.0);
            probs.resize(l * l, 0.0);
            for (r, row) in rows.chunks_exact(3 * d).enumerate() {
                for (part, buf) in [&mut *q, &mut *k, &mut *v].into_iter().enumerate() {
                    let c0 = part * d + h * hd;
                    let dst = &mut buf[r * hd..(r + 1) * hd];
                    for ((o, &x), &b) in dst.iter_mut().zip(&row[c0..c0 + hd]).zip(&bias[c0..]) {
                        *o = x + b;
                    }
                }
            }
            // logits = q·kᵀ: k [L keys, hd] is the weight; p·v = p·(vᵀ)ᵀ: vᵀ [hd, L] is the
            // weight, packed from v [L, hd] read transposed
            let kw = PackedWeightBf16::pack(kernel, k, l, hd, false);
            let vw = PackedWeightBf16::pack(kernel, v, hd, l, true);
            gemm_wt_bf16(q, &kw, l, l, hd, Epilogue::None, logits);
            softmax_rows(probs, logits, l);
            gemm_wt_bf16(probs, &vw, l, hd, l, Epilogue::None, o);
            for (r, src) in o.chunks_exact(hd).enumerate() {
                // SAFETY: see `head_out`
                unsafe { std::slice::from_raw_parts_mut(head_out.add(r * d), hd) }
                    .copy_from_slice(src);
            }
        });
    });
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// One thread's buffers for [`amx_head`]: the AMX packs of a head's k and vᵀ, a row before
    /// rounding, q / k / v rounded, a block's logits [32, L], one row's exponentials, a block's probabilities
    /// rounded, and the head's output [L, hd].
    static AMX_HEAD: RefCell<AmxHeadBuffers> = RefCell::new(AmxHeadBuffers::default());
}

#[cfg(target_arch = "x86_64")]
struct AmxHeadBuffers {
    kw: PackedWeightBf16,
    vw: PackedWeightBf16,
    /// one row's q, k or v with the bias, before rounding
    row: Vec<f32>,
    q: Vec<u16>,
    k: Vec<u16>,
    v: Vec<u16>,
    logits: Vec<f32>,
    exps: Vec<f32>,
    probs: Vec<u16>,
    out: Vec<f32>,
}

#[cfg(target_arch = "x86_64")]
impl Default for AmxHeadBuffers {
    fn default() -> Self {
        Self {
            kw: PackedWeightBf16::empty_amx(),
            vw: PackedWeightBf16::empty_amx(),
            row: Vec::new(),
            q: Vec::new(),
            k: Vec::new(),
            v: Vec::new(),
            logits: Vec::new(),
            exps: Vec::new(),
            probs: Vec::new(),
            out: Vec::new(),
        }
    }
}

/// One head of [`wide_head_attention_bf16`] on the AMX tiles. q, k and v are gathered from the
/// projection's rows with the bias added and rounded to bf16 in the same pass (q straight into
/// the kernel's padded row layout), row by row with the rows ahead prefetched (the projection of
/// a thread's frames has left L2 by the time its heads read it, and strided 256-byte reads defeat
/// the hardware prefetcher). k and vᵀ are packed in place ([`PackedWeightBf16::refill_amx`]).
/// Then 32 queries at a time: their logits [32, L], each row's softmax rounded straight into
/// p·v's bf16 rows ([`softmax_to_bf16`]), their p·v — logits and probabilities stay in L1. A
/// row's sums do not depend on its block, so the blocks change no number.
///
/// Safety: AMX must be available; `out` must be valid for L rows of hd values, D apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl,fma")]
unsafe fn amx_head(rows: &[f32], bias: &[f32], l: usize, heads: usize, h: usize, out: *mut f32) {
    use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    let d = bias.len() / 3;
    let hd = d / heads;
    AMX_HEAD.with(|bufs| {
        let bufs = &mut *bufs.borrow_mut();
        let kq = hd.div_ceil(AMX_KB) * AMX_KB;
        let kv = l.div_ceil(AMX_KB) * AMX_KB;
        let rows_padded = amx::padded_rows(l);
        // q as the kernel's rows ([rows_padded][kq], zero padding, 64-byte aligned)
        bufs.q.clear();
        bufs.q.resize(rows_padded * kq + 32, 0);
        let skip = bufs.q.as_ptr().align_offset(64);
        let qa = &mut bufs.q[skip..skip + rows_padded * kq];
        bufs.k.resize(l * hd, 0);
        bufs.v.resize(l * hd, 0);
        bufs.row.resize(hd, 0.0);
        const AHEAD: usize = 6;
        for r in 0..l {
            if r + AHEAD < l {
                for part in 0..3 {
                    let at = (r + AHEAD) * 3 * d + part * d + h * hd;
                    for line in (0..hd).step_by(16) {
                        _mm_prefetch::<_MM_HINT_T0>(rows.as_ptr().add(at + line) as *const i8);
                    }
                }
            }
            let row = &rows[r * 3 * d..(r + 1) * 3 * d];
            let dsts = [
                &mut qa[r * kq..r * kq + hd],
                &mut bufs.k[r * hd..(r + 1) * hd],
                &mut bufs.v[r * hd..(r + 1) * hd],
            ];
            for (part, dst) in dsts.into_iter().enumerate() {
                let c0 = part * d + h * hd;
                let sum = &mut bufs.row;
                for ((o, &x), &b) in sum.iter_mut().zip(&row[c0..c0 + hd]).zip(&bias[c0..]) {
                    *o = x + b;
                }
                convert(sum, dst);
            }
        }
        bufs.kw.refill_amx(&bufs.k, l, hd, false);
        bufs.vw.refill_amx(&bufs.v, hd, l, true);
        bufs.logits.resize(32 * l, 0.0);
        bufs.exps.resize(l, 0.0);
        bufs.probs.clear();
        bufs.probs.resize(32 * kv + 32, 0);
        let skip = bufs.probs.as_ptr().align_offset(64);
        let pa = &mut bufs.probs[skip..skip + 32 * kv];
        bufs.out.resize(l * hd, 0.0);
        let (pk, pv) = (l.div_ceil(AMX_NR), hd.div_ceil(AMX_NR));
        let mut r0 = 0;
        while r0 < rows_padded {
            let bh = if rows_padded - r0 >= 32 { 32 } else { 16 };
            let live = bh.min(l - r0);
            // the block's padded rows of each weight's padded K, 64-byte aligned (r0 and the
            // padded K are multiples of 16 and 32); outputs [live, L] and rows r0.. of [L, hd]
            let qs = &qa[r0 * kq..(r0 + bh) * kq];
            let lp = bufs.logits.as_mut_ptr();
            amx::task_on_rows(qs, live, &bufs.kw, Epilogue::None, 0, lp, 0, pk);
            for (i, dst) in pa[..bh * kv].chunks_exact_mut(kv).enumerate() {
                if i < live {
                    let logits_row = &bufs.logits[i * l..(i + 1) * l];
                    softmax_to_bf16(logits_row, &mut bufs.exps, &mut dst[..l]);
                    dst[l..].fill(0);
                } else {
                    dst.fill(0);
                }
            }
            let op = bufs.out.as_mut_ptr().add(r0 * hd);
            amx::task_on_rows(&pa[..bh * kv], live, &bufs.vw, Epilogue::None, 0, op, 0, pv);
            r0 += bh;
        }
        for (r, src) in bufs.out.chunks_exact(hd).enumerate() {
            std::slice::from_raw_parts_mut(out.add(r * d), hd).copy_from_slice(src);
        }
    });
}

thread_local! {
    /// One thread's LayerNorm rows and hidden activations of [`residual_mlp_bf16`].
    static MLP_BUFS: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// `x + fc2(GELU(fc1(LN(x))))` over x [M, D], the MLP half of a pre-norm block, with bf16
/// products: each task takes a block of rows through LayerNorm (f32), fc1 with bias + GELU into
/// a buffer of its own (at 64 rows × 2048 hidden, 512 KB that stays in L2) and fc2 with bias +
/// residual straight into the output, so the [M, hidden] activations never reach memory (the
/// composition of three ops was slower in bf16 than the fused f32 MLP at batch 300). Bit-equal to
/// `layer_norm_rows` → [`gemm_wt_bf16`] (BiasGelu) → [`gemm_wt_bf16`] (BiasResidual): a row's
/// products are summed in the same order whatever block it is in, so the block size (chosen
/// from M and the thread count, for balance) changes no result.
#[allow(clippy::too_many_arguments)]
pub fn residual_mlp_bf16(
    x: &[f32],
    m: usize,
    norm: RowNorm,
    w1: &PackedWeightBf16,
    b1: &[f32],
    w2: &PackedWeightBf16,
    b2: &[f32],
    out: &mut [f32],
) {
    let (hidden, d) = w1.dims();
    assert_eq!(w2.dims(), (d, hidden), "fc2 does not chain with fc1");
    assert!(x.len() >= m * d && out.len() >= m * d);
    assert!(b1.len() == hidden && b2.len() == d && norm.weight.len() == d);
    if m == 0 || d == 0 {
        return;
    }
    if let (Some(p1), Some(p2)) = (&w1.f32_pack, &w2.f32_pack) {
        // no bf16 instructions: the fused f32 MLP, rounding both products' inputs
        return super::fused::residual_mlp_rounding(x, m, norm, p1, b1, p2, b2, out, true);
    }
    // (both on the f32 tile returned above)
    let serial = w1.kernel == w2.kernel && hidden > 0;
    if !serial {
        // no tile kernel to call per block: the composition it is defined as
        let mut ln = vec![0f32; m * d];
        layer_norm_rows(&x[..m * d], d, norm, &mut ln);
        let mut h = vec![0f32; m * hidden];
        gemm_wt_bf16(&ln, w1, m, hidden, d, Epilogue::BiasGelu(b1), &mut h);
        let ep = Epilogue::BiasResidual {
            bias: b2,
            residual: x,
        };
        gemm_wt_bf16(&h, w2, m, d, hidden, ep, out);
        return;
    }
    // blocks of 16 to 64 rows, at least two per thread when M allows
    let threads = rayon::current_num_threads();
    let block = m.div_ceil(2 * threads).div_ceil(16).clamp(1, 4) * 16;
    let (p1, p2) = match w1.kernel {
        Bf16Kernel::Amx => (hidden.div_ceil(AMX_NR), d.div_ceil(AMX_NR)),
        _ => (hidden.div_ceil(DP_NR), d.div_ceil(DP_NR)),
    };
    out[..m * d]
        .par_chunks_mut(block * d)
        .enumerate()
        .for_each(|(c, o)| {
            let r0 = c * block;
            let rows = o.len() / d;
            let xs = &x[r0 * d..(r0 + rows) * d];
            MLP_BUFS.with(|bufs| {
                let mut bufs = bufs.borrow_mut();
                let (ln, h) = &mut *bufs;
                ln.resize(rows * d, 0.0);
                h.resize(rows * hidden, 0.0);
                layer_norm_rows(xs, d, norm, ln);
                let ep2 = Epilogue::BiasResidual {
                    bias: b2,
                    residual: xs,
                };
                // SAFETY: the kernel is available (checked when packing); each call covers this
                // block's rows and every panel of its weight, in buffers of those shapes (the
                // residual's row index is the block's own, 0-based, as `xs` is).
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    let h_ptr = h.as_mut_ptr();
                    match w1.kernel {
                        Bf16Kernel::Amx => {
                            amx::task(ln, rows, w1, Epilogue::BiasGelu(b1), 0, h_ptr, 0, p1);
                            amx::task(h, rows, w2, ep2, 0, o.as_mut_ptr(), 0, p2);
                        }
                        _ => {
                            dpbf16::task(ln, rows, w1, Epilogue::BiasGelu(b1), 0, h_ptr, 0, p1);
                            dpbf16::task(h, rows, w2, ep2, 0, o.as_mut_ptr(), 0, p2);
                        }
                    }
                }
            });
        });
}

/// The rows of `x` ([rows, k]) as bf16 in `buf`, [rows_padded, kp] with zero padding, starting
/// on a 64-byte boundary.
#[cfg(target_arch = "x86_64")]
fn round_rows<'a>(
    x: &[f32],
    rows: usize,
    rows_padded: usize,
    k: usize,
    kp: usize,
    buf: &'a mut Vec<u16>,
) -> &'a mut [u16] {
    let len = rows_padded * kp;
    if buf.len() < len + 32 {
        buf.resize(len + 32, 0);
    }
    let skip = buf.as_ptr().align_offset(64);
    let a = &mut buf[skip..skip + len];
    for (r, dst) in a.chunks_exact_mut(kp).enumerate() {
        if r < rows {
            convert(&x[r * k..(r + 1) * k], &mut dst[..k]);
            dst[k..].fill(0);
        } else {
            dst.fill(0);
        }
    }
    a
}

/// `dst[i] = bf16_bits(src[i])`, 16 at a time with `vcvtneps2bf16` (the scalar loop was as slow
/// as a small product: 72 × 2048 activations beside a 72 × 128 × 2048 GEMM on the tiles).
fn convert(src: &[f32], dst: &mut [u16]) {
    debug_assert_eq!(src.len(), dst.len());
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        done = src.len() / 16 * 16;
        // SAFETY: AVX512-BF16 checked; 16 values read and written per step, within the slices.
        unsafe { convert16(&src[..done], &mut dst[..done]) }
    }
    for (d, &v) in dst[done..].iter_mut().zip(&src[done..]) {
        *d = bf16_bits(v);
    }
}

/// One row's softmax rounded to bf16 (`dst`, as [`bf16_bits`] rounds), `tmp` (≥ the row) for
/// its exponentials: the probabilities of the AMX attention. The same scheme as
/// `rows::softmax_rows` (max, `math::exp_f32`'s exponential, sum, one reciprocal) in 16-lane
/// passes with the tail masked, on `math::exp16` (the predictor attention's AVX-512 exponential):
/// the autovectorised f32 softmax (separate multiplies and adds, a dependent chain per value) was
/// 7 % of a bf16 encode. Not bit-equal to it (the polynomial's FMAs round once where mul + add
/// rounds twice; the exponentials agree to about 1e-7 relative), which the bf16 rounding that
/// follows does not see but at its ties.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl,avx512dq,avx512bw,avx2,fma")]
unsafe fn softmax_to_bf16(x: &[f32], tmp: &mut [f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = x.len();
    assert!(tmp.len() >= n && dst.len() >= n);
    let mask = |i: usize| tail_mask(n - i);
    let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
    for i in (0..n).step_by(16) {
        let v = _mm512_mask_loadu_ps(mx, mask(i), x.as_ptr().add(i));
        mx = _mm512_max_ps(mx, v);
    }
    let m = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
    let mut sum = _mm512_setzero_ps();
    for i in (0..n).step_by(16) {
        let k = mask(i);
        let v = _mm512_sub_ps(_mm512_maskz_loadu_ps(k, x.as_ptr().add(i)), m);
        let e = _mm512_maskz_mov_ps(k, exp16(v));
        sum = _mm512_add_ps(sum, e);
        _mm512_mask_storeu_ps(tmp.as_mut_ptr().add(i), k, e);
    }
    let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
    for i in (0..n).step_by(16) {
        let k = mask(i);
        let pr = _mm512_mul_ps(_mm512_maskz_loadu_ps(k, tmp.as_ptr().add(i)), inv);
        let b = std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(pr));
        _mm256_mask_storeu_epi16(dst.as_mut_ptr().add(i) as *mut i16, k, b);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl")]
unsafe fn convert16(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    for (s, d) in src.chunks_exact(16).zip(dst.chunks_exact_mut(16)) {
        let v = _mm512_cvtneps_pbh(_mm512_loadu_ps(s.as_ptr()));
        _mm256_storeu_si256(
            d.as_mut_ptr() as *mut __m256i,
            std::mem::transmute::<__m256bh, __m256i>(v),
        );
    }
}
