//! The fused blocks on the GEMM's tiles, for inference: the MLP half of a pre-norm block, the
//! attention half of the predictor's block, and self-attention for wide heads. Each is one
//! parallel pass whose intermediate activations stay in L1/L2 (why, with measurements, at each).

use rayon::prelude::*;

use super::panels::{row_split, small_gemm_available, PackedWeight, SharedOut, HC, NR};
#[cfg(target_arch = "x86_64")]
use super::x86;
use crate::alloc::output_buffer;
use crate::cpu::has_avx512;
use crate::math::round_bf16_in_place;
use crate::rows::{layer_norm_rows, RowNorm};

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
    residual_mlp_rounding(x, m, norm, fc1, b1, fc2, b2, out, false)
}

/// [`residual_mlp`], with `round` the bf16 products of `--dtype bf16` on the f32 tile (the
/// bf16 kernel `F32`: fc1 and fc2 packed from bf16-rounded weights, and both GEMMs' inputs, the
/// normalised rows and the hidden activations, rounded to bf16 here): bit-equal to
/// `layer_norm_rows` then `gemm_wt_bf16` twice on that kernel, as the f32 version is to its parts.
#[allow(clippy::too_many_arguments)]
pub(crate) fn residual_mlp_rounding(
    x: &[f32],
    m: usize,
    norm: RowNorm,
    fc1: &PackedWeight,
    b1: &[f32],
    fc2: &PackedWeight,
    b2: &[f32],
    out: &mut [f32],
    round: bool,
) {
    assert!(
        small_gemm_available(),
        "small_gemm needs AVX-512F or AVX2 + FMA"
    );
    let wide = has_avx512();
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
        let mut nm = output_buffer(m * d); // written whole by layer_norm_rows
        layer_norm_rows(&x[..m * d], d, norm, &mut nm);
        if round {
            round_bf16_in_place(&mut nm);
        }
        nm
    } else {
        Vec::new()
    };
    let mut partial = if split {
        // each task writes its chunk's block whole before add_partials reads it
        output_buffer(chunks * m * d)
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
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; the task writes rows
        // r0..r0+rows of its own block.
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
                round,
            };
            if wide {
                task.run(j0, j1)
            } else {
                task.run_avx2(j0, j1)
            }
        }
    });
    if split {
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; every block of `partial` was
        // written by its task.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            if wide {
                x86::add_partials(&partial, chunks, m, d, x, b2, out)
            } else {
                x86::add_partials_avx2(&partial, chunks, m, d, x, b2, out)
            }
        }
    }
}

/// The attention half of the predictor's block for inference, in one parallel pass:
/// `out = x + (MHA(x) + bo)` for x and out [B·L, D], with `qkv` the packed in-projection
/// [3D, D] (bias `bq`), `proj` the out-projection [D, D]. Each head runs
/// `attention::one_head` (the AVX-512 small-head kernel where the head width has one).
///
/// Why fused: as separate ops a batch-1 forward pays three parallel regions per block for 14 %
/// of its FLOPs (the qkv GEMM, the heads, the out-projection), and the [L, 3D] projections go
/// through memory. Here a task takes one sample and a group of heads: its q, k, v columns into
/// an L1/L2 buffer, its heads, and its heads' share of the out-projection. Heads go in groups
/// of 64 features (8 heads of 8 in the predictor), each group's share of the out-projection
/// into a buffer of its own, added in group order: the out-projection's sum over features is
/// split in two, so results differ from the unfused ops in the last bits, but neither with the
/// thread count nor with the batch. (An earlier version split only below 8 samples, for the
/// parallelism a batch-1 forward needs, and took every head in one task above: a trajectory
/// then got other last bits in a rollout chunk of 4 than of 100, and `--batch` changed report
/// numbers.) Needs D a multiple of 64 (q, k and v each whole panels); returns false, writing
/// nothing, otherwise.
#[allow(clippy::too_many_arguments)]
pub fn residual_attention(
    x: &[f32],
    dims: (usize, usize),
    qkv: &PackedWeight,
    bq: &[f32],
    heads: usize,
    scale: f32,
    proj: &PackedWeight,
    bo: &[f32],
    out: &mut [f32],
) -> bool {
    residual_attention_rounding(x, dims, qkv, bq, heads, scale, proj, bo, out, false)
}

/// [`residual_attention`], with `round` the bf16 out-projection of `--dtype bf16` on the f32
/// tile (the bf16 kernel `F32`): `proj` packed from the bf16-rounded weight and the merged
/// heads rounded to bf16 before it; the in-projection and the heads stay f32, as on the bf16
/// kernels (docs/kernels.md §8).
#[allow(clippy::too_many_arguments)]
pub(crate) fn residual_attention_rounding(
    x: &[f32],
    (b, l): (usize, usize),
    qkv: &PackedWeight,
    bq: &[f32],
    heads: usize,
    scale: f32,
    proj: &PackedWeight,
    bo: &[f32],
    out: &mut [f32],
    round: bool,
) -> bool {
    assert!(
        small_gemm_available(),
        "small_gemm needs AVX-512F or AVX2 + FMA"
    );
    let wide = has_avx512();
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
    let groups = if NR.is_multiple_of(hd) { d / NR } else { 1 };
    let split = groups > 1;
    let mut partial = if split {
        // each task writes its group's block whole before add_partials reads it
        output_buffer(groups * b * l * d)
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
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; the task writes its sample's
        // rows of its own block.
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
                proj,
                bo,
                out: dst.ptr().add(offset),
                finish: !split,
                round,
            };
            if wide {
                task.run(g, groups)
            } else {
                task.run_avx2(g, groups)
            }
        }
    });
    if split {
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; every block of `partial` was
        // written by its task.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            if wide {
                x86::add_partials(&partial, groups, b * l, d, x, bo, out)
            } else {
                x86::add_partials_avx2(&partial, groups, b * l, d, x, bo, out)
            }
        }
    }
    true
}

/// D of a wide-head attention's operands (`y` [B, L, 3D], `bias` [3D], `out` [B, L, D]), which
/// it asserts fit together (both precisions' kernels take them alike).
pub(crate) fn wide_head_width(
    y: &[f32],
    bias: &[f32],
    (b, l): (usize, usize),
    heads: usize,
    out: &[f32],
) -> usize {
    assert!(
        heads > 0 && bias.len().is_multiple_of(3 * heads),
        "bias of 3 × heads × head_dim"
    );
    let d = bias.len() / 3;
    assert!(y.len() >= b * l * 3 * d && out.len() >= b * l * d);
    d
}

/// Self-attention for heads too wide for the small-head kernel of `attention` (DINOv2's 64),
/// both products on the GEMM's tiles: `out` [B, L, D] (heads merged) from the packed projection `y` [B, L, 3D] without
/// its bias, `bias` [3D]. The logits are not scaled here (DINOv2 folds the scale into q).
///
/// Why: through candle the products were a batched `gemm` call each (its packing, a zero-filled
/// [B, H, L, L] output) around three head-split copies and a transpose copy back. Here one task
/// per (sample, head) gathers its q, k and vᵀ with the bias added, computes its [L, L] logits
/// panel by panel into an L2 buffer, takes their softmax (`rows::softmax_rows`), and writes p·v straight into its
/// head's columns of `out`.
#[allow(clippy::too_many_arguments)]
pub fn wide_head_attention(
    y: &[f32],
    bias: &[f32],
    dims: (usize, usize),
    heads: usize,
    out: &mut [f32],
) {
    wide_head_attention_rounding(y, bias, dims, heads, out, false)
}

/// [`wide_head_attention`], with `round` the bf16 products of `--dtype bf16` on the f32 tile:
/// q, k, v (bias added) and the probabilities rounded to bf16 before their products.
pub(crate) fn wide_head_attention_rounding(
    y: &[f32],
    bias: &[f32],
    (b, l): (usize, usize),
    heads: usize,
    out: &mut [f32],
    round: bool,
) {
    assert!(
        small_gemm_available(),
        "small_gemm needs AVX-512F or AVX2 + FMA"
    );
    let wide = has_avx512();
    let d = wide_head_width(y, bias, (b, l), heads, out);
    if b == 0 || l == 0 || d == 0 {
        return;
    }
    let dst = SharedOut(out.as_mut_ptr());
    (0..b * heads).into_par_iter().for_each(|t| {
        let (sample, h) = (t / heads, t % heads);
        // SAFETY: AVX-512F (`wide`) or AVX2 + FMA checked above; the task writes its head's
        // columns of its sample.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let rows = &y[sample * l * 3 * d..(sample + 1) * l * 3 * d];
            let o = dst.ptr().add(sample * l * d);
            if wide {
                x86::wide_head(rows, bias, l, heads, h, o, round)
            } else {
                x86::wide_head_avx2(rows, bias, l, heads, h, o, round)
            }
        }
    });
}
