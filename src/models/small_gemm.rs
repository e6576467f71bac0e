//! f32 `x·Wᵀ` (+ an epilogue) for the inference paths on CPUs with AVX-512, written for the
//! short activations of a batch-1 rollout (72 rows of 128 features).
//!
//! Why not `gemm`: it packs the right-hand side on every call, and an `nn.Linear` weight
//! [out, in] is that side *transposed*, so its packing is a strided scalar gather: 26 % of a
//! batch-1 predictor forward in `perf`, beside 33 % in the microkernel. Keeping transposed
//! copies of the weights (so `gemm` reads them unpacked) moved the cost into its microkernel
//! instead (benches/README.md). Here a panel of 64 weight rows is transposed with 16×16
//! register transposes into a 64-byte aligned [K][64] buffer that stays in L1/L2 while every
//! row block of x runs over it, so the weights are read once per call in their own layout and
//! nothing needs caching (a fine-tuned model's weights change between calls). The next panel is
//! prefetched while one computes: packing reads a panel as 16 short strided streams, which the
//! hardware prefetcher does not follow, and at batch 1 the 13.5 MB of predictor weights come
//! from L3 on every forward.
//!
//! Register tile: 6 rows × 64 columns = 24 zmm accumulators, 4 for the panel, 1 broadcast (of
//! 32); the k loop is unrolled by 4. (12 × 32 measured slower: 12 broadcasts per 24 FMAs and
//! more address arithmetic.) K is blocked by 256. The epilogue (bias, bias + erf-GELU, bias +
//! residual) runs on each finished panel's rows while they are in cache, instead of a second
//! pass over the output. Work is split over rayon's pool by column panels (and by row chunks
//! when there are many rows); every output element is computed by one task in one fixed order,
//! so results do not depend on the thread count.

use rayon::prelude::*;

/// Columns of W per panel: four 16-lane vectors.
const NR: usize = 64;
/// Rows of x per register tile.
const MR: usize = 6;
/// K per block: 256 × 64 × 4 B = 64 KB of panel (128 measured the same).
const KC: usize = 256;
/// Rows per task when x is tall (a batch-32 or batch-300 forward): 32 tiles.
const MC: usize = 32 * MR;

/// What is applied to each output row `y` (the N values of x_r·Wᵀ) before it is stored.
#[derive(Clone, Copy)]
pub enum Epilogue<'a> {
    /// `y`
    None,
    /// `y + bias`
    Bias(&'a [f32]),
    /// `gelu_erf(y + bias)`
    BiasGelu(&'a [f32]),
    /// `residual + (y + bias)`, with `residual` [M, N] row-major
    BiasResidual {
        bias: &'a [f32],
        residual: &'a [f32],
    },
}

/// Whether this CPU runs the kernel (AVX-512 F, VL, DQ, BW; the epilogue is compiled for the
/// same set as ops.rs' dispatched kernels); callers fall back to `gemm` otherwise.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A raw pointer that tasks writing disjoint parts of one buffer may share.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

// SAFETY: the packed weight is read-only once built.
unsafe impl Sync for PackedWeight {}
// SAFETY: every task writes a disjoint set of output elements (its rows × its panels).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// Through a method, so closures capture the whole (Sync) wrapper, not its raw field.
    fn ptr(&self) -> *mut f32 {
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
    /// Packs `w` [N, K] (row-major). Panics without AVX-512 (check [`available`]).
    pub fn new(w: &[f32], n: usize, k: usize) -> Self {
        assert!(available(), "small_gemm needs AVX-512F");
        assert!(w.len() >= n * k);
        let panels = n.div_ceil(NR);
        let mut store = vec![0f32; panels * k * NR + 16];
        let skip = store.as_ptr().align_offset(64);
        if k > 0 {
            // Sequential on purpose: this runs inside a OnceLock's init, and a rayon join here
            // would let this thread steal other work meanwhile, which could be a forward
            // asking for the same OnceLock (a re-entrant init). It runs once per weight.
            store[skip..skip + panels * k * NR]
                .chunks_mut(k * NR)
                .enumerate()
                .for_each(|(p, bp)| {
                    let c0 = p * NR;
                    // SAFETY: AVX-512F checked above; w covers [N, K], bp one panel.
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        x86::pack_panel(w, k, c0, NR.min(n - c0), bp)
                    }
                });
        }
        Self { n, k, store, skip }
    }

    /// [N, K] of the weight this packs.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    fn panel(&self, p: usize) -> *const f32 {
        self.store[self.skip + p * self.k * NR..].as_ptr()
    }
}

/// The weight operand of [`gemm_wt`].
#[derive(Clone, Copy)]
pub enum Weights<'a> {
    /// [N, K] row-major, as an `nn.Linear` stores it: packed panel by panel during the call
    Rows(&'a [f32]),
    Packed(&'a PackedWeight),
}

/// `out[M, N] = epilogue(x[M, K] · w[N, K]ᵀ)`, all row-major and contiguous. Panics if the CPU
/// lacks AVX-512 (check [`available`]) or a slice is shorter than its shape.
pub fn gemm_wt(
    x: &[f32],
    w: Weights,
    m: usize,
    n: usize,
    k: usize,
    epilogue: Epilogue,
    out: &mut [f32],
) {
    assert!(available(), "small_gemm needs AVX-512F");
    assert!(x.len() >= m * k && out.len() >= m * n);
    match w {
        Weights::Rows(w) => assert!(w.len() >= n * k),
        Weights::Packed(p) => assert_eq!(p.dims(), (n, k), "packed weight of another shape"),
    }
    match epilogue {
        Epilogue::None => {}
        Epilogue::Bias(b) | Epilogue::BiasGelu(b) => assert_eq!(b.len(), n),
        Epilogue::BiasResidual { bias, residual } => {
            assert_eq!(bias.len(), n);
            assert!(residual.len() >= m * n);
        }
    }
    if m == 0 || n == 0 {
        return;
    }
    let panels = n.div_ceil(NR);
    let row_chunks = if m <= 2 * MC { 1 } else { m.div_ceil(MC) };
    let chunk_rows = m.div_ceil(row_chunks).div_ceil(MR) * MR;
    let row_chunks = m.div_ceil(chunk_rows);
    // Enough tasks for rayon to balance two or more threads, few enough that each packs a
    // panel for many rows.
    let want_tasks = 2 * rayon::current_num_threads();
    let panel_groups = want_tasks.div_ceil(row_chunks).clamp(1, panels);
    let group = panels.div_ceil(panel_groups);
    let panel_groups = panels.div_ceil(group);
    let dst = SharedOut(out.as_mut_ptr());
    (0..row_chunks * panel_groups)
        .into_par_iter()
        .for_each(|task| {
            let (rc, pg) = (task / panel_groups, task % panel_groups);
            let r0 = rc * chunk_rows;
            let rows = chunk_rows.min(m - r0);
            let p0 = pg * group;
            let p1 = (p0 + group).min(panels);
            // SAFETY: AVX-512F checked above; the task's rows r0..r0+rows and columns of panels
            // p0..p1 are its own; the slices cover the shapes (asserted above).
            unsafe {
                #[cfg(target_arch = "x86_64")]
                x86::task(x, w, n, k, epilogue, dst.ptr(), r0, rows, p0, p1);
            }
        });
}

/// The epilogue of row `r` of the output, columns `c0..c0 + y.len()`, applied in place.
#[inline(always)]
fn finish_row(y: &mut [f32], epilogue: Epilogue, n: usize, r: usize, c0: usize) {
    let cols = c0..c0 + y.len();
    match epilogue {
        Epilogue::None => {}
        Epilogue::Bias(b) => {
            for (y, &b) in y.iter_mut().zip(&b[cols]) {
                *y += b;
            }
        }
        Epilogue::BiasGelu(b) => {
            for (y, &b) in y.iter_mut().zip(&b[cols]) {
                *y = super::ops::gelu_f32(*y + b);
            }
        }
        Epilogue::BiasResidual { bias, residual } => {
            let res = &residual[r * n + c0..r * n + c0 + y.len()];
            for ((y, &b), &x) in y.iter_mut().zip(&bias[cols]).zip(res) {
                *y = x + (*y + b);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{finish_row, Epilogue, Weights, KC, MR, NR};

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
    pub(super) unsafe fn task(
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
            // 64-byte aligned: an unaligned panel splits every one of its vector loads over two
            // cache lines (malloc gives 16-byte alignment)
            let need = if matches!(w, Weights::Rows(_)) {
                k * NR + 16
            } else {
                0
            };
            if store.len() < need {
                store.resize(need, 0.0);
            }
            let skip = store.as_ptr().align_offset(64);
            for p in p0..p1 {
                let c0 = p * NR;
                let cols = NR.min(n - c0);
                let bp = match w {
                    Weights::Rows(w) => {
                        let buf = &mut store[skip..skip + k * NR];
                        pack_panel(w, k, c0, cols, buf);
                        buf.as_ptr()
                    }
                    Weights::Packed(pw) => pw.panel(p),
                };
                // Fetch the next panel into L2, a slice per tile, while this one computes.
                // Unpacked, its weight rows are one contiguous block that packing reads as 16
                // short strided streams, which the hardware prefetcher does not pick up (the
                // loads missed on every line).
                let next = if p + 1 < p1 {
                    match w {
                        Weights::Rows(w) => {
                            let c1 = c0 + NR;
                            let bytes = NR.min(n - c1) * k * 4;
                            (w.as_ptr().add(c1 * k) as *const i8, bytes.div_ceil(64))
                        }
                        Weights::Packed(pw) => (pw.panel(p + 1) as *const i8, k * NR * 4 / 64),
                    }
                } else {
                    (std::ptr::null(), 0)
                };
                let tiles = rows.div_ceil(MR) * k.div_ceil(KC);
                let per_tile = next.1.div_ceil(tiles);
                let mut fetched = 0;
                let mut kb = 0;
                while kb < k {
                    let kc = KC.min(k - kb);
                    let mut r = 0;
                    while r < rows {
                        let upto = (fetched + per_tile).min(next.1);
                        for line in fetched..upto {
                            _mm_prefetch::<_MM_HINT_T1>(next.0.add(line * 64));
                        }
                        fetched = upto;
                        let tr = MR.min(rows - r);
                        let a = x.as_ptr().add((r0 + r) * k + kb);
                        let c = out.add((r0 + r) * n + c0);
                        tile(tr, a, k, bp.add(kb * NR), kc, c, n, kb > 0, cols);
                        r += tr;
                    }
                    kb += kc;
                }
                // the tiles are done for every k: apply the epilogue while they are warm
                for r in r0..r0 + rows {
                    let y = std::slice::from_raw_parts_mut(out.add(r * n + c0), cols);
                    finish_row(y, epilogue, n, r, c0);
                }
            }
        });
    }

    /// `bp[kk·64 + j] = w[(c0 + j)·k + kk]` for j < cols, 0 for cols ≤ j < 64.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_panel(w: &[f32], k: usize, c0: usize, cols: usize, bp: &mut [f32]) {
        let full = k / 16 * 16;
        if cols == NR {
            for jb in (0..NR).step_by(16) {
                let src = w.as_ptr().add((c0 + jb) * k);
                for kb in (0..full).step_by(16) {
                    // the 16 rows are 16 short streams the hardware does not prefetch: ask for
                    // each row's line four blocks ahead
                    if kb + 64 < k {
                        for r in 0..16 {
                            _mm_prefetch::<_MM_HINT_T0>(src.add(r * k + kb + 64) as *const i8);
                        }
                    }
                    transpose16(src.add(kb), k, bp.as_mut_ptr().add(kb * NR + jb), NR);
                }
            }
        } else {
            for kk in 0..full {
                for j in 0..NR {
                    bp[kk * NR + j] = if j < cols { w[(c0 + j) * k + kk] } else { 0.0 };
                }
            }
        }
        for kk in full..k {
            for j in 0..NR {
                bp[kk * NR + j] = if j < cols { w[(c0 + j) * k + kk] } else { 0.0 };
            }
        }
    }

    /// Writes the transpose of the 16×16 block at `src` (row stride `lds`) to `dst` (row stride
    /// `ldd`): dst[c][r] = src[r][c]. Three shuffle stages: pairs of rows within 128-bit lanes,
    /// groups of four rows within lanes, then lanes across registers.
    #[target_feature(enable = "avx512f")]
    unsafe fn transpose16(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
        let r: [__m512; 16] = std::array::from_fn(|i| _mm512_loadu_ps(src.add(i * lds)));
        let mut t = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        // u[4g + p], p = 0..3: rows 4g..4g+3 at the lane-local column p
        let mut u = [_mm512_setzero_ps(); 16];
        for g in 0..4 {
            let (a, b, c, d) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
            u[4 * g] = _mm512_shuffle_ps::<0x44>(a, c);
            u[4 * g + 1] = _mm512_shuffle_ps::<0xEE>(a, c);
            u[4 * g + 2] = _mm512_shuffle_ps::<0x44>(b, d);
            u[4 * g + 3] = _mm512_shuffle_ps::<0xEE>(b, d);
        }
        for p in 0..4 {
            let (a, b, c, d) = (u[p], u[4 + p], u[8 + p], u[12 + p]);
            let v0 = _mm512_shuffle_f32x4::<0x88>(a, b);
            let v1 = _mm512_shuffle_f32x4::<0xDD>(a, b);
            let v2 = _mm512_shuffle_f32x4::<0x88>(c, d);
            let v3 = _mm512_shuffle_f32x4::<0xDD>(c, d);
            // output column 4·lane + p
            _mm512_storeu_ps(dst.add(p * ldd), _mm512_shuffle_f32x4::<0x88>(v0, v2));
            _mm512_storeu_ps(dst.add((4 + p) * ldd), _mm512_shuffle_f32x4::<0x88>(v1, v3));
            _mm512_storeu_ps(dst.add((8 + p) * ldd), _mm512_shuffle_f32x4::<0xDD>(v0, v2));
            _mm512_storeu_ps(
                dst.add((12 + p) * ldd),
                _mm512_shuffle_f32x4::<0xDD>(v1, v3),
            );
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
        let masks: [__mmask16; V] = std::array::from_fn(|v| {
            let live = cols.saturating_sub(16 * v).min(16);
            if live == 16 {
                0xFFFF
            } else {
                ((1u32 << live) - 1) as u16
            }
        });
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

    #[cfg(test)]
    pub(super) fn transpose16_for_test(src: &[f32], lds: usize, dst: &mut [f32], ldd: usize) {
        assert!(src.len() >= 15 * lds + 16 && dst.len() >= 15 * ldd + 16);
        // SAFETY: the test runs only where AVX-512F is available; the slices cover the blocks.
        unsafe { transpose16(src.as_ptr(), lds, dst.as_mut_ptr(), ldd) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize, ep: Epilogue) -> Vec<f32> {
        let mut out = vec![0f32; m * n];
        for r in 0..m {
            for c in 0..n {
                let mut s = 0f64;
                for kk in 0..k {
                    s += x[r * k + kk] as f64 * w[c * k + kk] as f64;
                }
                out[r * n + c] = s as f32;
            }
            finish_row(&mut out[r * n..(r + 1) * n], ep, n, r, 0);
        }
        out
    }

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn transpose16_transposes() {
        if !available() {
            eprintln!("skipped: no AVX-512F");
            return;
        }
        let src: Vec<f32> = (0..16 * 20).map(|i| i as f32).collect();
        let mut dst = vec![-1f32; 16 * 40];
        x86::transpose16_for_test(&src[3..], 20, &mut dst, 40);
        for r in 0..16 {
            for c in 0..16 {
                assert_eq!(dst[c * 40 + r], src[3 + r * 20 + c], "row {r} col {c}");
            }
        }
    }

    #[test]
    fn matches_a_float64_reference_for_odd_shapes_and_every_epilogue() {
        if !available() {
            eprintln!("skipped: no AVX-512F");
            return;
        }
        // rows below and above one tile and one task chunk, K with a remainder of 16 and above
        // one block, N with a partial panel
        for &(m, n, k) in &[
            (1, 32, 16),
            (5, 7, 3),
            (13, 45, 37),
            (72, 384, 128),
            (72, 128, 2048),
            (401, 70, 300),
        ] {
            let x = values(m * k, 1);
            let w = values(n * k, 2);
            let b = values(n, 3);
            let res = values(m * n, 4);
            for ep in [
                Epilogue::None,
                Epilogue::Bias(&b),
                Epilogue::BiasGelu(&b),
                Epilogue::BiasResidual {
                    bias: &b,
                    residual: &res,
                },
            ] {
                let want = reference(&x, &w, m, n, k, ep);
                let packed = PackedWeight::new(&w, n, k);
                let mut rows = vec![f32::NAN; m * n];
                gemm_wt(&x, Weights::Rows(&w), m, n, k, ep, &mut rows);
                let tol = 2e-6 * (k as f32).sqrt() + 1e-6;
                for (i, (g, r)) in rows.iter().zip(&want).enumerate() {
                    assert!(
                        (g - r).abs() <= tol * (1.0 + r.abs()),
                        "{m}×{n}×{k} at {i}: {g} vs {r}"
                    );
                }
                // packed ahead or during the call: the same panels, the same sums
                let mut pre = vec![f32::NAN; m * n];
                gemm_wt(&x, Weights::Packed(&packed), m, n, k, ep, &mut pre);
                assert_eq!(rows, pre, "{m}×{n}×{k}: packed ahead differs");
            }
        }
    }

    #[test]
    fn result_does_not_depend_on_the_thread_count() {
        if !available() {
            eprintln!("skipped: no AVX-512F");
            return;
        }
        let (m, n, k) = (500, 96, 600);
        let x = values(m * k, 5);
        let w = values(n * k, 6);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut out = vec![0f32; m * n];
            pool.install(|| gemm_wt(&x, Weights::Rows(&w), m, n, k, Epilogue::None, &mut out));
            out
        };
        assert_eq!(run(1), run(3));
    }
}
