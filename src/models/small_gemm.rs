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
    let (row_chunks, chunk_rows) = row_split(m);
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

/// How `m` rows are split into tasks: (chunks, rows per chunk, a multiple of MR). One chunk up
/// to 2·MC rows; a function of the shape alone, so the split never depends on the thread count.
fn row_split(m: usize) -> (usize, usize) {
    let row_chunks = if m <= 2 * MC { 1 } else { m.div_ceil(MC) };
    let chunk_rows = m.div_ceil(row_chunks).div_ceil(MR) * MR;
    (m.div_ceil(chunk_rows), chunk_rows)
}

/// Hidden units per chunk of [`residual_mlp`]: fc2's K block, so the chunks' partial sums add
/// in the order `gemm_wt` adds its K blocks and the fused MLP is bit-equal to the two GEMMs.
const HC: usize = KC;

/// A LayerNorm's affine parameters [D] and eps, for [`residual_mlp`].
#[derive(Clone, Copy)]
pub struct RowNorm<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub eps: f32,
}

/// LayerNorm of each row of `x` [rows, D] into `out` (biased variance, eps inside the root, as
/// `nn.LayerNorm`), two passes over the row in f32 with 16 partial sums.
pub fn layer_norm_rows(x: &[f32], d: usize, norm: RowNorm, out: &mut [f32]) {
    assert!(norm.weight.len() == d && norm.bias.len() == d && out.len() >= x.len());
    for (y, x) in out.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        let d16 = d / 16 * 16;
        let mut s16 = [0f32; 16];
        for c in x[..d16].chunks_exact(16) {
            for i in 0..16 {
                s16[i] += c[i];
            }
        }
        let mean = (s16.iter().sum::<f32>() + x[d16..].iter().sum::<f32>()) / d as f32;
        let mut q16 = [0f32; 16];
        for c in x[..d16].chunks_exact(16) {
            for i in 0..16 {
                q16[i] += (c[i] - mean) * (c[i] - mean);
            }
        }
        let tail: f32 = x[d16..].iter().map(|v| (v - mean) * (v - mean)).sum();
        let var = (q16.iter().sum::<f32>() + tail) / d as f32;
        let inv = 1.0 / (var + norm.eps).sqrt();
        for (((y, &v), &w), &b) in y.iter_mut().zip(x).zip(norm.weight).zip(norm.bias) {
            *y = (v - mean) * inv * w + b;
        }
    }
}

/// The MLP half of a pre-norm transformer block for inference, in one parallel pass:
/// `out = x + (fc2(gelu(fc1(LN(x)) + b1)) + b2)`, x and out [M, D], fc1 [H, D], fc2 [D, H].
///
/// Why fused: as two GEMMs the [M, H] hidden activations (H = 16·D in the predictor) go to
/// memory and back, and a batch-1 forward pays two parallel regions, of which fc2's (two
/// 64-column panels) has only two tasks. Here a task takes a block of rows and a chunk of 256
/// hidden units: fc1's panels for the chunk into an L2-resident buffer, the GELU, then the
/// chunk's share of fc2. Tall inputs split by rows only, each task running every chunk into its
/// output rows; short ones (a batch-1 rollout's 72 rows) also split by chunk, each chunk's
/// share going to a buffer of its own, added in chunk order afterwards. Either way every sum
/// runs in `gemm_wt`'s order, so the result is bit-equal to `gemm_wt(fc1, BiasGelu)` then
/// `gemm_wt(fc2, BiasResidual)` on [`layer_norm_rows`], whatever the thread count.
#[allow(clippy::too_many_arguments)]
pub fn residual_mlp(
    x: &[f32],
    m: usize,
    norm: RowNorm,
    fc1: &PackedWeight,
    b1: &[f32],
    fc2: &PackedWeight,
    b2: &[f32],
    out: &mut [f32],
) {
    assert!(available(), "small_gemm needs AVX-512F");
    let (hidden, d) = fc1.dims();
    assert_eq!(fc2.dims(), (d, hidden), "fc2 does not chain with fc1");
    assert!(hidden > 0 && b1.len() == hidden && b2.len() == d);
    assert!(norm.weight.len() == d && norm.bias.len() == d);
    assert!(x.len() >= m * d && out.len() >= m * d);
    if m == 0 || d == 0 {
        return;
    }
    let (row_chunks, chunk_rows) = row_split(m);
    let chunks = hidden.div_ceil(HC);
    // a function of the shape only (see row_split)
    let split = row_chunks < 4 && chunks > 1;
    let groups = if split { chunks } else { 1 };
    // split: every chunk's task needs all rows normalised, so normalise them once, here
    let normed = if split {
        let mut nm = super::ops::output_buffer(m * d); // written whole by layer_norm_rows
        layer_norm_rows(&x[..m * d], d, norm, &mut nm);
        nm
    } else {
        Vec::new()
    };
    let mut partial = if split {
        // each task writes its chunk's block whole before add_partials reads it
        super::ops::output_buffer(chunks * m * d)
    } else {
        Vec::new()
    };
    let dst = SharedOut(if split {
        partial.as_mut_ptr()
    } else {
        out.as_mut_ptr()
    });
    let normed = split.then_some(normed.as_slice());
    (0..row_chunks * groups).into_par_iter().for_each(|t| {
        let (rc, g) = (t / groups, t % groups);
        let r0 = rc * chunk_rows;
        let rows = chunk_rows.min(m - r0);
        let (j0, j1) = if split { (g, g + 1) } else { (0, chunks) };
        // this task's rows of its own output block: a chunk's buffer or `out` itself
        let offset = if split { g * m * d } else { 0 } + r0 * d;
        // SAFETY: AVX-512F checked above; the task writes rows r0..r0+rows of its own block.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let task = x86::MlpTask {
                x,
                d,
                hidden,
                norm,
                normed: normed.map(|nm| &nm[r0 * d..(r0 + rows) * d]),
                fc1,
                b1,
                fc2,
                b2,
                out: dst.ptr().add(offset),
                r0,
                rows,
                finish: !split,
            };
            task.run(j0, j1)
        }
    });
    if split {
        // SAFETY: AVX-512F checked above; every block of `partial` was written by its task.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            x86::add_partials(&partial, chunks, m, d, x, b2, out)
        }
    }
}

/// One head's softmax attention, as `ops`' kernels take it: (qkv [L, 3·d], out [hd][L]
/// transposed, L, heads in qkv, head, scale).
pub type HeadAttention = dyn Fn(&[f32], &mut [f32], usize, usize, usize, f32) + Sync;

/// The attention half of the predictor's block for inference, in one parallel pass:
/// `out = x + (MHA(x) + bo)` for x and out [B·L, D], with `qkv` the packed in-projection
/// [3D, D] (bias `bq`), `proj` the out-projection [D, D], `attend` one head's attention.
///
/// Why fused: as separate ops a batch-1 forward pays three parallel regions per block for 14 %
/// of its FLOPs (the qkv GEMM, the heads, the out-projection), and the [L, 3D] projections go
/// through memory. Here a task takes one sample and a group of heads: its q, k, v columns into
/// an L1/L2 buffer, its heads, and its heads' share of the out-projection. From 8 samples up a
/// task takes every head of its sample, and every sum runs as in `gemm_wt` (bit-equal to the
/// unfused ops); below that, heads go in groups of 64 features (8 heads of 8 in the
/// predictor), each group's share of the out-projection into a buffer of its own, added in
/// group order: the out-projection's sum over features is split in two, so results differ
/// from the unfused ops in the last bits, but not with the thread count. Needs D a multiple of
/// 64 (q, k and v each whole panels); returns false, writing nothing, otherwise.
#[allow(clippy::too_many_arguments)]
pub fn residual_attention(
    x: &[f32],
    (b, l): (usize, usize),
    qkv: &PackedWeight,
    bq: &[f32],
    heads: usize,
    scale: f32,
    attend: &HeadAttention,
    proj: &PackedWeight,
    bo: &[f32],
    out: &mut [f32],
) -> bool {
    assert!(available(), "small_gemm needs AVX-512F");
    let (d3, d) = qkv.dims();
    assert!(
        d3 == 3 * d && proj.dims() == (d, d),
        "qkv / out-projection shapes"
    );
    assert!(bq.len() == d3 && bo.len() == d && x.len() >= b * l * d && out.len() >= b * l * d);
    if !d.is_multiple_of(NR) || heads == 0 || !d.is_multiple_of(heads) {
        return false;
    }
    if b == 0 || l == 0 {
        return true;
    }
    let hd = d / heads;
    let groups = if b < 8 && NR.is_multiple_of(hd) {
        d / NR
    } else {
        1
    };
    let split = groups > 1;
    let mut partial = if split {
        // each task writes its group's block whole before add_partials reads it
        super::ops::output_buffer(groups * b * l * d)
    } else {
        Vec::new()
    };
    let dst = SharedOut(if split {
        partial.as_mut_ptr()
    } else {
        out.as_mut_ptr()
    });
    (0..b * groups).into_par_iter().for_each(|t| {
        let (sample, g) = (t / groups, t % groups);
        let offset = if split { g * b * l * d } else { 0 } + sample * l * d;
        // SAFETY: AVX-512F checked above; the task writes its sample's rows of its own block.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let task = x86::AttentionTask {
                x: &x[sample * l * d..(sample + 1) * l * d],
                l,
                d,
                qkv,
                bq,
                heads,
                scale,
                attend,
                proj,
                bo,
                out: dst.ptr().add(offset),
                finish: !split,
            };
            task.run(g, groups)
        }
    });
    if split {
        // SAFETY: AVX-512F checked above; every block of `partial` was written by its task.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            x86::add_partials(&partial, groups, b * l, d, x, bo, out)
        }
    }
    true
}

/// Row softmax, as `ops`' kernel takes it: (out, in, row length).
pub type RowSoftmax = dyn Fn(&mut [f32], &[f32], usize) + Sync;

/// Self-attention for heads too wide for `small_attention` (DINOv2's 64), both products on this
/// file's tiles: `out` [B, L, D] (heads merged) from the packed projection `y` [B, L, 3D] without
/// its bias, `bias` [3D]. The logits are not scaled here (DINOv2 folds the scale into q).
///
/// Why: through candle the products were a batched `gemm` call each (its packing, a zero-filled
/// [B, H, L, L] output) around three head-split copies and a transpose copy back. Here one task
/// per (sample, head) gathers its q, k and vᵀ with the bias added, computes its [L, L] logits
/// panel by panel into an L2 buffer, takes their softmax, and writes p·v straight into its
/// head's columns of `out`.
#[allow(clippy::too_many_arguments)]
pub fn wide_head_attention(
    y: &[f32],
    bias: &[f32],
    (b, l): (usize, usize),
    heads: usize,
    softmax: &RowSoftmax,
    out: &mut [f32],
) {
    assert!(available(), "small_gemm needs AVX-512F");
    assert!(
        heads > 0 && bias.len().is_multiple_of(3 * heads),
        "bias of 3 × heads × head_dim"
    );
    let d = bias.len() / 3;
    assert!(y.len() >= b * l * 3 * d && out.len() >= b * l * d);
    if b == 0 || l == 0 || d == 0 {
        return;
    }
    let dst = SharedOut(out.as_mut_ptr());
    (0..b * heads).into_par_iter().for_each(|t| {
        let (sample, h) = (t / heads, t % heads);
        // SAFETY: AVX-512F checked above; the task writes its head's columns of its sample.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let rows = &y[sample * l * 3 * d..(sample + 1) * l * 3 * d];
            x86::wide_head(
                rows,
                bias,
                l,
                heads,
                h,
                softmax,
                dst.ptr().add(sample * l * d),
            )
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
            // SAFETY: every caller runs only where `available()` holds (AVX-512F)
            #[cfg(target_arch = "x86_64")]
            unsafe {
                x86::bias_gelu_row(y, &b[cols])
            }
            #[cfg(not(target_arch = "x86_64"))]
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
    use super::{
        finish_row, Epilogue, HeadAttention, PackedWeight, RowNorm, RowSoftmax, Weights, HC, KC,
        MR, NR,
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
            for p in p0..p1 {
                let c0 = p * NR;
                let cols = NR.min(n - c0);
                let bp = match w {
                    Weights::Rows(w) => {
                        let buf = aligned(&mut store, k * NR);
                        pack_panel(w, k, c0, cols, buf);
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
                panel_product(a, k, rows, bp, k, c, n, false, cols, &mut fetch);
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

    thread_local! {
        /// One thread's normalised rows and hidden activations for `MlpTask`.
        static MLP_BUFFERS: RefCell<(Vec<f32>, Vec<f32>)> = const {
            RefCell::new((Vec::new(), Vec::new()))
        };
    }

    /// One task of `residual_mlp`: rows `r0..r0 + rows` through hidden chunks `j0..j1`.
    pub(super) struct MlpTask<'a> {
        pub x: &'a [f32],
        pub d: usize,
        pub hidden: usize,
        pub norm: RowNorm<'a>,
        /// this task's rows already normalised, or None to normalise them here
        pub normed: Option<&'a [f32]>,
        pub fc1: &'a PackedWeight,
        pub b1: &'a [f32],
        pub fc2: &'a PackedWeight,
        pub b2: &'a [f32],
        /// row r0 of this task's output block, row stride d
        pub out: *mut f32,
        pub r0: usize,
        pub rows: usize,
        /// whether this task's chunks are all of them: then add b2 and the residual
        pub finish: bool,
    }

    impl MlpTask<'_> {
        #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
        pub(super) unsafe fn run(&self, j0: usize, j1: usize) {
            let (d, hidden, rows, r0) = (self.d, self.hidden, self.rows, self.r0);
            MLP_BUFFERS.with(|bufs| {
                let (ln, h) = &mut *bufs.borrow_mut();
                let a = match self.normed {
                    Some(nm) => nm,
                    None => {
                        ln.resize(rows * d, 0.0);
                        super::layer_norm_rows(&self.x[r0 * d..(r0 + rows) * d], d, self.norm, ln);
                        &ln[..]
                    }
                };
                h.resize(rows * HC, 0.0);
                let hp = h.as_mut_ptr();
                let fc2_panels = d.div_ceil(NR);
                for j in j0..j1 {
                    let hc = HC.min(hidden - j * HC);
                    let first = j * HC / NR;
                    let panels = hc.div_ceil(NR);
                    // fc1 for this chunk, then its GELU, into h [rows][HC]
                    for q in 0..panels {
                        let p = first + q;
                        let cols = NR.min(hidden - p * NR);
                        let mut fetch = if q + 1 < panels {
                            Prefetch::new(self.fc1.panel(p + 1), d * NR * 4, rows, d)
                        } else {
                            Prefetch::new(self.fc2.panel(0).add(j * HC * NR), hc * NR * 4, rows, d)
                        };
                        let c = hp.add(q * NR);
                        panel_product(
                            a.as_ptr(),
                            d,
                            rows,
                            self.fc1.panel(p),
                            d,
                            c,
                            HC,
                            false,
                            cols,
                            &mut fetch,
                        );
                        let bias = Epilogue::BiasGelu(&self.b1[j * HC..j * HC + hc]);
                        for r in 0..rows {
                            let y = std::slice::from_raw_parts_mut(c.add(r * HC), cols);
                            finish_row(y, bias, HC, r, q * NR);
                        }
                    }
                    // this chunk's share of fc2: h · fc2[:, chunk]ᵀ, added to the earlier ones
                    for p2 in 0..fc2_panels {
                        let cols = NR.min(d - p2 * NR);
                        let mut fetch = if p2 + 1 < fc2_panels {
                            Prefetch::new(
                                self.fc2.panel(p2 + 1).add(j * HC * NR),
                                hc * NR * 4,
                                rows,
                                hc,
                            )
                        } else if j + 1 < j1 {
                            Prefetch::new(self.fc1.panel(first + panels), d * NR * 4, rows, hc)
                        } else {
                            Prefetch::none()
                        };
                        let bp = self.fc2.panel(p2).add(j * HC * NR);
                        let c = self.out.add(p2 * NR);
                        panel_product(hp, HC, rows, bp, hc, c, d, j > j0, cols, &mut fetch);
                    }
                }
                if self.finish {
                    let ep = Epilogue::BiasResidual {
                        bias: self.b2,
                        residual: self.x,
                    };
                    for r in 0..rows {
                        let y = std::slice::from_raw_parts_mut(self.out.add(r * d), d);
                        finish_row(y, ep, d, r0 + r, 0);
                    }
                }
            });
        }
    }

    thread_local! {
        /// One thread's q/k/v columns [L][3·dg], merged heads [L][dg] and one head's output
        /// [hd][L] for `AttentionTask`.
        static ATTENTION_BUFFERS: RefCell<(Vec<f32>, Vec<f32>, Vec<f32>)> = const {
            RefCell::new((Vec::new(), Vec::new(), Vec::new()))
        };
    }

    /// One task of `residual_attention`: one sample's rows through head group `g` of `groups`.
    pub(super) struct AttentionTask<'a> {
        /// this sample's rows [L, D]
        pub x: &'a [f32],
        pub l: usize,
        pub d: usize,
        pub qkv: &'a PackedWeight,
        pub bq: &'a [f32],
        pub heads: usize,
        pub scale: f32,
        pub attend: &'a HeadAttention,
        pub proj: &'a PackedWeight,
        pub bo: &'a [f32],
        /// this sample's first row in this task's output block, row stride D
        pub out: *mut f32,
        /// whether the task has every head: then add bo and the residual
        pub finish: bool,
    }

    impl AttentionTask<'_> {
        #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
        pub(super) unsafe fn run(&self, g: usize, groups: usize) {
            let (l, d) = (self.l, self.d);
            let dg = d / groups;
            let (hd, hg) = (d / self.heads, self.heads / groups);
            let (panels, group_panels) = (d / NR, dg / NR);
            ATTENTION_BUFFERS.with(|bufs| {
                let (qkv, merged, ot) = &mut *bufs.borrow_mut();
                qkv.resize(l * 3 * dg, 0.0);
                merged.resize(l * dg, 0.0);
                ot.resize(hd * l, 0.0);
                // the group's q, k and v columns, side by side as a [L, 3·dg] projection
                for part in 0..3 {
                    for q in 0..group_panels {
                        let p = part * panels + g * group_panels + q;
                        let c0 = part * dg + q * NR;
                        let c = qkv.as_mut_ptr().add(c0);
                        let mut fetch = Prefetch::none();
                        panel_product(
                            self.x.as_ptr(),
                            d,
                            l,
                            self.qkv.panel(p),
                            d,
                            c,
                            3 * dg,
                            false,
                            NR,
                            &mut fetch,
                        );
                        let bias = Epilogue::Bias(&self.bq[p * NR..(p + 1) * NR]);
                        for r in 0..l {
                            finish_row(
                                &mut qkv[r * 3 * dg + c0..r * 3 * dg + c0 + NR],
                                bias,
                                3 * dg,
                                r,
                                0,
                            );
                        }
                    }
                }
                for h in 0..hg {
                    (self.attend)(qkv, ot, l, hg, h, self.scale);
                    for i in 0..l {
                        for c in 0..hd {
                            merged[i * dg + h * hd + c] = ot[c * l + i];
                        }
                    }
                }
                // the group's share of the out-projection: its features' rows of the weight
                for p2 in 0..panels {
                    let bp = self.proj.panel(p2).add(g * dg * NR);
                    let c = self.out.add(p2 * NR);
                    let mut fetch = Prefetch::none();
                    panel_product(merged.as_ptr(), dg, l, bp, dg, c, d, false, NR, &mut fetch);
                }
                if self.finish {
                    let ep = Epilogue::BiasResidual {
                        bias: self.bo,
                        residual: self.x,
                    };
                    for r in 0..l {
                        finish_row(
                            std::slice::from_raw_parts_mut(self.out.add(r * d), d),
                            ep,
                            d,
                            r,
                            0,
                        );
                    }
                }
            });
        }
    }

    /// `out = x + (Σ_g partial[g] + bias)` row by row, the blocks of `partial` ([groups][M][D])
    /// added in order from the first: the order in which a K-blocked tile adds its blocks.
    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn add_partials(
        partial: &[f32],
        groups: usize,
        m: usize,
        d: usize,
        x: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        let ep = Epilogue::BiasResidual { bias, residual: x };
        for r in 0..m {
            let y = &mut out[r * d..(r + 1) * d];
            y.copy_from_slice(&partial[r * d..(r + 1) * d]);
            for g in 1..groups {
                let p = &partial[(g * m + r) * d..(g * m + r + 1) * d];
                for (y, &p) in y.iter_mut().zip(p) {
                    *y += p;
                }
            }
            finish_row(y, ep, d, r, 0);
        }
    }

    /// `y = gelu_erf(y + b)` 16 lanes at a time: `ops::erf_f32`'s rational form with FMAs,
    /// and its division as a reciprocal estimate refined by one Newton step (the division's
    /// latency stalled the epilogue: 4 % of a batch-1 forward). Relative error 1.1e-6 against the
    /// exact GELU (unit test; the scalar kernel's is 1.2e-6), not bit-equal to `ops::gelu_f32`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn bias_gelu_row(y: &mut [f32], b: &[f32]) {
        let n = y.len().min(b.len());
        let mut i = 0;
        while i < n {
            let live = (n - i).min(16);
            let m: __mmask16 = if live == 16 {
                0xFFFF
            } else {
                ((1u32 << live) - 1) as u16
            };
            let x = _mm512_add_ps(
                _mm512_maskz_loadu_ps(m, y.as_ptr().add(i)),
                _mm512_maskz_loadu_ps(m, b.as_ptr().add(i)),
            );
            _mm512_mask_storeu_ps(y.as_mut_ptr().add(i), m, gelu16(x));
            i += 16;
        }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn gelu16(x: __m512) -> __m512 {
        let c = |v: f32| _mm512_set1_ps(v);
        let t = _mm512_mul_ps(x, c(std::f32::consts::FRAC_1_SQRT_2));
        let t = _mm512_min_ps(_mm512_max_ps(t, c(-4.0)), c(4.0));
        let t2 = _mm512_mul_ps(t, t);
        let mut p = c(-2.726_142_3e-10);
        for k in [
            2.770_681_4e-8,
            -2.101_024e-6,
            -5.692_506_4e-5,
            -7.349_906_3e-4,
            -2.954_600_1e-3,
            -1.609_603_3e-2,
        ] {
            p = _mm512_fmadd_ps(p, t2, c(k));
        }
        let mut q = c(-1.456_607_2e-5);
        for k in [
            -2.133_740_6e-4,
            -1.682_827e-3,
            -7.373_329_4e-3,
            -1.426_474e-2,
        ] {
            q = _mm512_fmadd_ps(q, t2, c(k));
        }
        // 1/q: a 14-bit estimate, then r·(2 − q·r)
        let r = _mm512_rcp14_ps(q);
        let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, c(2.0)));
        let erf = _mm512_mul_ps(_mm512_mul_ps(t, p), r);
        _mm512_mul_ps(_mm512_mul_ps(c(0.5), x), _mm512_add_ps(c(1.0), erf))
    }

    thread_local! {
        /// One thread's q [L][hd], k [L][hd], logits and probabilities [L][L], a panel
        /// buffer for k, and v as the second product's panels, for `wide_head`.
        static WIDE_HEAD_BUFFERS: RefCell<[Vec<f32>; 6]> = const {
            RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()])
        };
    }

    /// Head `h` of one sample: `rows` [L, 3D] of the projection without its bias; writes the
    /// head's [L, hd] output at `out` (row stride D), columns h·hd.. .
    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
    pub(super) unsafe fn wide_head(
        rows: &[f32],
        bias: &[f32],
        l: usize,
        heads: usize,
        h: usize,
        softmax: &RowSoftmax,
        out: *mut f32,
    ) {
        let d = bias.len() / 3;
        let hd = d / heads;
        let v_panels = hd.div_ceil(NR);
        WIDE_HEAD_BUFFERS.with(|bufs| {
            let [q, k, logits, probs, kpanel, vpanels] = &mut *bufs.borrow_mut();
            q.resize(l * hd, 0.0);
            k.resize(l * hd, 0.0);
            logits.resize(l * l, 0.0);
            probs.resize(l * l, 0.0);
            let kp = aligned(kpanel, hd * NR);
            let vp = aligned(vpanels, v_panels * l * NR);
            let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
            let add = |dst: &mut [f32], src: &[f32], b: &[f32]| {
                for ((o, &x), &b) in dst.iter_mut().zip(src).zip(b) {
                    *o = x + b;
                }
            };
            for r in 0..l {
                let row = &rows[r * 3 * d..(r + 1) * 3 * d];
                add(
                    &mut q[r * hd..(r + 1) * hd],
                    &row[qo..qo + hd],
                    &bias[qo..qo + hd],
                );
                add(
                    &mut k[r * hd..(r + 1) * hd],
                    &row[ko..ko + hd],
                    &bias[ko..ko + hd],
                );
                // p·v as x·Wᵀ takes W = vᵀ, whose packed panels are v's own rows: [L][64]
                for p in 0..v_panels {
                    let (c0, cols) = (p * NR, NR.min(hd - p * NR));
                    let dst = &mut vp[(p * l + r) * NR..(p * l + r + 1) * NR];
                    add(
                        &mut dst[..cols],
                        &row[vo + c0..vo + c0 + cols],
                        &bias[vo + c0..vo + c0 + cols],
                    );
                    dst[cols..].fill(0.0);
                }
            }
            let mut none = Prefetch::none();
            // logits [L][L] = q · kᵀ, one panel of 64 keys at a time
            for p in 0..l.div_ceil(NR) {
                let (c0, cols) = (p * NR, NR.min(l - p * NR));
                pack_panel(k, hd, c0, cols, kp);
                let c = logits.as_mut_ptr().add(c0);
                panel_product(
                    q.as_ptr(),
                    hd,
                    l,
                    kp.as_ptr(),
                    hd,
                    c,
                    l,
                    false,
                    cols,
                    &mut none,
                );
            }
            softmax(probs, logits, l);
            // out [L][hd] = probs · v
            for p in 0..v_panels {
                let (c0, cols) = (p * NR, NR.min(hd - p * NR));
                let bp = vp[p * l * NR..].as_ptr();
                let c = out.add(h * hd + c0);
                panel_product(probs.as_ptr(), l, l, bp, l, c, d, false, cols, &mut none);
            }
        });
    }

    /// `len` values of `buf` (grown as needed) starting on a 64-byte boundary: the kernel's
    /// panel loads are aligned, and an unaligned panel would split every vector load over two
    /// cache lines (malloc gives 16-byte alignment).
    fn aligned(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
        if buf.len() < len + 16 {
            buf.resize(len + 16, 0.0);
        }
        let skip = buf.as_ptr().align_offset(64);
        &mut buf[skip..skip + len]
    }

    /// Lines of a block to bring into L2 while the tiles of one panel compute: a slice before
    /// each tile, so the loads spread over the panel's work instead of queueing at its start.
    pub(super) struct Prefetch {
        base: *const i8,
        lines: usize,
        fetched: usize,
        per_tile: usize,
    }

    impl Prefetch {
        /// `bytes` from `base`, spread over the tiles of a `rows` × `k` product.
        pub(super) fn new(base: *const f32, bytes: usize, rows: usize, k: usize) -> Self {
            let lines = bytes.div_ceil(64);
            let tiles = (rows.div_ceil(MR) * k.div_ceil(KC)).max(1);
            Self {
                base: base as *const i8,
                lines,
                fetched: 0,
                per_tile: lines.div_ceil(tiles),
            }
        }

        pub(super) fn none() -> Self {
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
    /// too.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panel_product(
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
                tile(
                    tr,
                    ar,
                    lda,
                    bp.add(kb * NR),
                    kc,
                    cr,
                    ldc,
                    accumulate || kb > 0,
                    cols,
                );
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
    fn layer_norm_rows_matches_a_float64_reference() {
        let (rows, d) = (5, 37);
        let x: Vec<f32> = values(rows * d, 7).iter().map(|v| 3.0 + 2.0 * v).collect();
        let (w, b) = (values(d, 8), values(d, 9));
        let norm = RowNorm {
            weight: &w,
            bias: &b,
            eps: 1e-5,
        };
        let mut got = vec![0f32; rows * d];
        layer_norm_rows(&x, d, norm, &mut got);
        for r in 0..rows {
            let row: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
            let mean = row.iter().sum::<f64>() / d as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
            for c in 0..d {
                let want = (row[c] - mean) / (var + 1e-5).sqrt() * w[c] as f64 + b[c] as f64;
                let g = got[r * d + c] as f64;
                assert!((g - want).abs() < 1e-5, "row {r} col {c}: {g} vs {want}");
            }
        }
    }

    /// The fused MLP against its parts (LN rows, fc1 + GELU, fc2 + residual): bit-equal, in
    /// both task splits (chunks for short inputs, rows only for tall ones), with partial panels
    /// and a partial last chunk, on 1 and 3 threads.
    #[test]
    fn fused_mlp_is_bit_equal_to_its_two_gemms() {
        if !available() {
            eprintln!("skipped: no AVX-512F");
            return;
        }
        for &(m, d, hidden) in &[
            (72, 128, 2048),
            (13, 40, 300),
            (500, 96, 600),
            (800, 64, 520),
        ] {
            let x = values(m * d, 10);
            let (lw, lb) = (values(d, 11), values(d, 12));
            let norm = RowNorm {
                weight: &lw,
                bias: &lb,
                eps: 1e-6,
            };
            let (w1, b1) = (values(hidden * d, 13), values(hidden, 14));
            let (w2, b2) = (values(d * hidden, 15), values(d, 16));
            let (p1, p2) = (
                PackedWeight::new(&w1, hidden, d),
                PackedWeight::new(&w2, d, hidden),
            );
            let mut ln = vec![0f32; m * d];
            layer_norm_rows(&x, d, norm, &mut ln);
            let mut h = vec![0f32; m * hidden];
            gemm_wt(
                &ln,
                Weights::Packed(&p1),
                m,
                hidden,
                d,
                Epilogue::BiasGelu(&b1),
                &mut h,
            );
            let mut want = vec![0f32; m * d];
            let ep = Epilogue::BiasResidual {
                bias: &b2,
                residual: &x,
            };
            gemm_wt(&h, Weights::Packed(&p2), m, d, hidden, ep, &mut want);
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let mut got = vec![f32::NAN; m * d];
                pool.install(|| residual_mlp(&x, m, norm, &p1, &b1, &p2, &b2, &mut got));
                assert_eq!(got, want, "{m}×{d}×{hidden} on {threads} threads");
            }
        }
    }

    #[test]
    fn gelu_epilogue_is_as_close_to_the_exact_gelu_as_the_scalar_kernel() {
        if !available() {
            eprintln!("skipped: no AVX-512F");
            return;
        }
        extern "C" {
            fn erf(x: f64) -> f64;
        }
        // 37 values per row: two full vectors and a masked tail
        let xs: Vec<f32> = (-120_000..=120_000).map(|i| i as f32 * 5e-5).collect();
        let (mut worst, mut worst_scalar) = (0f64, 0f64);
        for row in xs.chunks(37) {
            let mut y = row.to_vec();
            let b = vec![0f32; row.len()];
            finish_row(&mut y, Epilogue::BiasGelu(&b), row.len(), 0, 0);
            for (&x, &g) in row.iter().zip(&y) {
                let x = x as f64;
                // SAFETY: libm's erf is a pure function
                let want = 0.5 * x * (1.0 + unsafe { erf(x / std::f64::consts::SQRT_2) });
                let scalar = crate::models::ops::gelu_f32(x as f32) as f64;
                worst = worst.max((g as f64 - want).abs() / (1.0 + want.abs()));
                worst_scalar = worst_scalar.max((scalar - want).abs() / (1.0 + want.abs()));
            }
        }
        // measured: 1.09e-6 here, 1.23e-6 for the scalar kernel (the erf approximation's own)
        assert!(
            worst < 1.5e-6 && worst <= worst_scalar,
            "max error {worst:e} vs {worst_scalar:e}"
        );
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
