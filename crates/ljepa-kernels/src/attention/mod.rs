//! Softmax attention of one head over a packed qkv, and the parallel driver over samples and
//! heads: softmax(q·kᵀ·scale)·v per head, straight from `qkv` [B, L, 3D] (row blocks q | k | v,
//! heads contiguous hd-wide column chunks, as torch's MultiheadAttention and DINOv2 pack them)
//! to the merged heads [B, L, D] that the output projection takes.
//!
//! Why a kernel: the predictor's attention (16 heads × 8 dims over 72 tokens) is dominated by
//! op overhead and temporaries in candle's composition (three head-split copies, a [B,H,L,L]
//! logits tensor, a scalar-`expf` softmax, a transpose copy). The portable kernel is here; the
//! AVX-512 one for head widths 8 and 16 in `x86.rs`. Wider heads (DINOv2's 64) go through the
//! GEMM's tiles (`gemm::wide_head_attention`). [`packed_attention_masked`] takes a key-padding
//! mask (the ALOE head's padded text tokens, any head width, portable kernel only).

use rayon::prelude::*;

use crate::alloc::output_buffer;
use crate::cpu::simd_dispatch;
use crate::math::exp_f32;

#[cfg(target_arch = "x86_64")]
mod x86;

/// Self-attention from a packed `qkv` [B, L, 3D] (dims `(B, L, 3D)`) to merged heads [B, L, D]
/// (returned), logits scaled by `scale`. Samples run in parallel (and heads too, for small batches); softmax uses
/// `exp_f32`. Panics unless 3·heads divides the width.
pub fn packed_attention(
    qkv: &[f32],
    (b, l, d3): (usize, usize, usize),
    heads: usize,
    scale: f32,
) -> Vec<f32> {
    let d = d3 / 3;
    assert!(heads > 0 && d3 % 3 == 0 && d % heads == 0 && qkv.len() == b * l * d3);
    let src = qkv;
    let hd = d / heads;
    let mut out = output_buffer(b * l * d);
    if b >= 2 * rayon::current_num_threads() {
        // enough samples to keep every thread busy: one task per sample
        out.par_chunks_mut(l * d)
            .zip(src.par_chunks(l * d3))
            .for_each(|(o, x)| {
                let mut ot = vec![0f32; hd * l];
                for h in 0..heads {
                    one_head(x, &mut ot, l, heads, h, scale);
                    scatter_head(&ot, o, l, heads, h);
                }
            });
    } else {
        // small batches (a batch-1 rollout): one task per (sample, head)
        let per_head: Vec<Vec<f32>> = (0..b * heads)
            .into_par_iter()
            .map(|t| {
                let mut ot = vec![0f32; hd * l];
                let x = &src[(t / heads) * l * d3..(t / heads + 1) * l * d3];
                one_head(x, &mut ot, l, heads, t % heads, scale);
                ot
            })
            .collect();
        for (t, ot) in per_head.iter().enumerate() {
            let o = &mut out[(t / heads) * l * d..(t / heads + 1) * l * d];
            scatter_head(ot, o, l, heads, t % heads);
        }
    }
    out
}

/// One head (see [`attention_head_generic`]) through the AVX-512 kernel of `x86.rs` where the
/// CPU and the head width have one: writes head `h` of `qkv` [L, 3D] transposed into `ot`
/// [hd][L].
pub(crate) fn one_head(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32) {
    if !small_head(qkv, ot, l, heads, h, scale) {
        attention_head(qkv, ot, l, heads, h, scale)
    }
}

/// Writes head `h` of the packed `qkv` [L, 3·D] transposed into `ot` [hd][L] (as
/// [`attention_head_generic`]) and returns true, or returns false (and writes nothing) where this
/// CPU or this head width has no kernel here.
fn small_head(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if l == 0 || !crate::cpu::has_avx512() {
            return false;
        }
        let hd = qkv.len() / l / 3 / heads;
        assert!(ot.len() >= hd * l && h < heads);
        // SAFETY: AVX-512 (F, VL, DQ, BW) checked above; the slices cover [L, 3D] and [hd][L].
        unsafe {
            match hd {
                8 => x86::head::<8>(qkv, ot, l, heads, h, scale),
                16 => x86::head::<16>(qkv, ot, l, heads, h, scale),
                _ => return false,
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (qkv, ot, l, heads, h, scale);
        false
    }
}

/// One head of one sample, written transposed: `ot[c·l + i]` = output feature c of query i.
/// Everything is laid out with the query index i innermost (qᵀ [hd][L], logitsᵀ [L_k][L_q],
/// oᵀ [hd][L]), so every loop, the softmax's max and sum included, is an element-wise sweep over
/// queries that the compiler vectorises; row-wise reductions over keys would be serial (float
/// sums are not reassociated) and a head width of 8 is too short a vector.
#[inline(always)]
fn attention_head_generic(
    qkv: &[f32],
    ot: &mut [f32],
    l: usize,
    heads: usize,
    h: usize,
    scale: f32,
) {
    let d = qkv.len() / l / 3;
    let hd = d / heads;
    let mut qt = vec![0f32; hd * l];
    let mut st = vec![0f32; l * l];
    let mut m = vec![f32::NEG_INFINITY; l];
    let mut sum = vec![0f32; l];
    let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
    for i in 0..l {
        for c in 0..hd {
            qt[c * l + i] = qkv[i * 3 * d + qo + c] * scale;
        }
    }
    // logitsᵀ[j][i] = Σ_c k[j][c] · q[i][c]
    for j in 0..l {
        let kj = &qkv[j * 3 * d + ko..j * 3 * d + ko + hd];
        let row = &mut st[j * l..(j + 1) * l];
        for (c, &k) in kj.iter().enumerate() {
            for (s, &q) in row.iter_mut().zip(&qt[c * l..(c + 1) * l]) {
                *s += k * q;
            }
        }
    }
    for row in st.chunks_exact(l) {
        for (m, &x) in m.iter_mut().zip(row) {
            *m = if x > *m { x } else { *m };
        }
    }
    for row in st.chunks_exact_mut(l) {
        for ((x, &m), s) in row.iter_mut().zip(&m).zip(sum.iter_mut()) {
            *x = exp_f32(*x - m);
            *s += *x;
        }
    }
    // oᵀ[c][i] = Σ_j v[j][c] · p[i][j]
    ot.fill(0.0);
    for (j, row) in st.chunks_exact(l).enumerate() {
        let vj = &qkv[j * 3 * d + vo..j * 3 * d + vo + hd];
        for (c, &v) in vj.iter().enumerate() {
            for (o, &p) in ot[c * l..(c + 1) * l].iter_mut().zip(row) {
                *o += v * p;
            }
        }
    }
    for c in 0..hd {
        for (o, &s) in ot[c * l..(c + 1) * l].iter_mut().zip(&sum) {
            *o /= s;
        }
    }
}
simd_dispatch!(attention_head => attention_head_generic(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32));

/// [`packed_attention`] with a key-padding mask: `key_keep` [B, L] holds one value per key of
/// each sample, 0 = the key is ignored by every query of that sample (torch's
/// `key_padding_mask` = True, i.e. a −inf logit: probability exactly 0). The ignored keys are
/// left out of the logits, the max and the sum altogether, which gives the same numbers as
/// adding 0·v for them. One task per (sample, head) at every batch size, and each head computed
/// in one fixed order, so a sample's result depends neither on its batch nor on the thread
/// count. Panics unless 3·heads divides the width, the mask has B·L values, and every sample
/// keeps at least one key.
pub fn packed_attention_masked(
    qkv: &[f32],
    (b, l, d3): (usize, usize, usize),
    heads: usize,
    scale: f32,
    key_keep: &[u8],
) -> Vec<f32> {
    let d = d3 / 3;
    assert!(heads > 0 && d3 % 3 == 0 && d % heads == 0 && qkv.len() == b * l * d3);
    assert_eq!(
        key_keep.len(),
        b * l,
        "key mask of {} values for [{b}, {l}]",
        key_keep.len()
    );
    let keys: Vec<Vec<u32>> = key_keep
        .chunks_exact(l.max(1))
        .map(|k| (0..l as u32).filter(|&j| k[j as usize] != 0).collect())
        .collect();
    assert!(
        keys.iter().all(|k| !k.is_empty()),
        "every sample must keep at least one key"
    );
    let hd = d / heads;
    let per_head: Vec<Vec<f32>> = (0..b * heads)
        .into_par_iter()
        .map(|t| {
            let mut ot = vec![0f32; hd * l];
            let x = &qkv[(t / heads) * l * d3..(t / heads + 1) * l * d3];
            attention_head_keys(x, &mut ot, l, heads, t % heads, scale, &keys[t / heads]);
            ot
        })
        .collect();
    let mut out = output_buffer(b * l * d);
    for (t, ot) in per_head.iter().enumerate() {
        let o = &mut out[(t / heads) * l * d..(t / heads + 1) * l * d];
        scatter_head(ot, o, l, heads, t % heads);
    }
    out
}

/// [`attention_head_generic`] over the keys listed in `keys` only (ascending).
#[inline(always)]
fn attention_head_keys_generic(
    qkv: &[f32],
    ot: &mut [f32],
    l: usize,
    heads: usize,
    h: usize,
    scale: f32,
    keys: &[u32],
) {
    let d = qkv.len() / l / 3;
    let hd = d / heads;
    let nk = keys.len();
    let mut qt = vec![0f32; hd * l];
    let mut st = vec![0f32; nk * l];
    let mut m = vec![f32::NEG_INFINITY; l];
    let mut sum = vec![0f32; l];
    let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
    for i in 0..l {
        for c in 0..hd {
            qt[c * l + i] = qkv[i * 3 * d + qo + c] * scale;
        }
    }
    // logitsᵀ[r][i] = Σ_c k[keys[r]][c] · q[i][c]
    for (row, &j) in st.chunks_exact_mut(l).zip(keys) {
        let j = j as usize;
        let kj = &qkv[j * 3 * d + ko..j * 3 * d + ko + hd];
        for (c, &k) in kj.iter().enumerate() {
            for (s, &q) in row.iter_mut().zip(&qt[c * l..(c + 1) * l]) {
                *s += k * q;
            }
        }
    }
    for row in st.chunks_exact(l) {
        for (m, &x) in m.iter_mut().zip(row) {
            *m = if x > *m { x } else { *m };
        }
    }
    for row in st.chunks_exact_mut(l) {
        for ((x, &m), s) in row.iter_mut().zip(&m).zip(sum.iter_mut()) {
            *x = exp_f32(*x - m);
            *s += *x;
        }
    }
    ot.fill(0.0);
    for (row, &j) in st.chunks_exact(l).zip(keys) {
        let j = j as usize;
        let vj = &qkv[j * 3 * d + vo..j * 3 * d + vo + hd];
        for (c, &v) in vj.iter().enumerate() {
            for (o, &p) in ot[c * l..(c + 1) * l].iter_mut().zip(row) {
                *o += v * p;
            }
        }
    }
    for c in 0..hd {
        for (o, &s) in ot[c * l..(c + 1) * l].iter_mut().zip(&sum) {
            *o /= s;
        }
    }
}
simd_dispatch!(attention_head_keys => attention_head_keys_generic(qkv: &[f32], ot: &mut [f32], l: usize, heads: usize, h: usize, scale: f32, keys: &[u32]));

/// Writes one head's transposed output into the merged-heads rows of its sample.
fn scatter_head(ot: &[f32], out: &mut [f32], l: usize, heads: usize, h: usize) {
    let d = out.len() / l;
    let hd = d / heads;
    for i in 0..l {
        for c in 0..hd {
            out[i * d + h * hd + c] = ot[c * l + i];
        }
    }
}
