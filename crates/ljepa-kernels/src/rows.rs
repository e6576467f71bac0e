//! Row kernels of the inference paths, f32: GELU, bias + GELU, softmax, bias + residual,
//! LayerNorm and the bias-adding head split, each with a parallel driver over rayon's pool
//! (chunks of ~16 K values, so a task is long enough to pay for itself). Every element is
//! computed by one task in one fixed order: the thread count does not change a bit.

use rayon::prelude::*;

use crate::alloc::output_buffer;
use crate::cpu::simd_dispatch;
use crate::math::{exp_f32, gelu_f32};

/// `out = gelu(x)` element-wise (the exact-form GELU of [`gelu_f32`]).
pub fn gelu(x: &[f32], out: &mut [f32]) {
    assert_eq!(x.len(), out.len());
    out.par_chunks_mut(1 << 14)
        .zip(x.par_chunks(1 << 14))
        .for_each(|(o, i)| gelu_slice(o, i));
}

/// `out = gelu(x + bias)` over rows of `bias.len()` values, in one pass over x (the FFN's fc1
/// output, the largest activation of the predictor: [B·L, 2048]); saves the bias-add temporary
/// and one sweep over memory. Panics unless the bias width divides x.
pub fn bias_gelu(x: &[f32], bias: &[f32], out: &mut [f32]) {
    let m = bias.len();
    assert!(m > 0 && x.len().is_multiple_of(m) && out.len() == x.len());
    let rows = (1usize << 14).div_ceil(m).max(1) * m;
    out.par_chunks_mut(rows)
        .zip(x.par_chunks(rows))
        .for_each(|(o, i)| bias_gelu_rows(o, i, bias));
}

/// Softmax over rows of `n` values (candle's `softmax_last_dim` calls scalar `expf`: 8 % of the
/// encoder's time).
pub fn softmax(x: &[f32], n: usize, out: &mut [f32]) {
    assert_eq!(x.len(), out.len());
    let rows = (1 << 14) / n.max(1) + 1;
    out.par_chunks_mut(rows * n)
        .zip(x.par_chunks(rows * n))
        .for_each(|(o, i)| softmax_rows(o, i, n));
}

/// `out = x + (y + bias)` over rows of `bias.len()` values (a residual around an `nn.Linear`
/// whose matmul gave `y`), one pass instead of two broadcast adds.
pub fn add_bias_residual(x: &[f32], y: &[f32], bias: &[f32], out: &mut [f32]) {
    let n = bias.len();
    assert!(n > 0 && x.len() == y.len() && x.len().is_multiple_of(n) && out.len() == x.len());
    let chunk = ((1 << 14) / n + 1) * n;
    out.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk).zip(y.par_chunks(chunk)))
        .for_each(|(o, (x, y))| add_bias_residual_rows(o, x, y, bias));
}

/// q, k, v [3][M][H][N][hd] from a packed projection `y` [M, N, 3D] *without* its bias and the
/// bias [3D]: the bias add and the three head-split copies in one pass.
pub fn split_heads_bias(y: &[f32], b: &[f32], (m, n): (usize, usize), heads: usize) -> Vec<f32> {
    let d3 = b.len();
    let h = heads;
    assert!(h > 0 && d3.is_multiple_of(3 * h) && y.len() == m * n * d3);
    let hd = d3 / 3 / h;
    // out[s][i][head][t][c] = y[i][t][s·D + head·hd + c] + b[s·D + head·hd + c]
    let mut out = output_buffer(y.len());
    out.par_chunks_mut(n * hd).enumerate().for_each(|(blk, o)| {
        let head = blk % h;
        let i = (blk / h) % m;
        let s = blk / (h * m);
        let col = s * h * hd + head * hd;
        let bias = &b[col..col + hd];
        for (t, o) in o.chunks_exact_mut(hd).enumerate() {
            let src = &y[(i * n + t) * d3 + col..(i * n + t) * d3 + col + hd];
            for ((o, &v), &bb) in o.iter_mut().zip(src).zip(bias) {
                *o = v + bb;
            }
        }
    });
    out
}

#[inline(always)]
fn gelu_slice_generic(o: &mut [f32], i: &[f32]) {
    for (o, &x) in o.iter_mut().zip(i) {
        *o = gelu_f32(x);
    }
}
simd_dispatch!(gelu_slice => gelu_slice_generic(o: &mut [f32], i: &[f32]));

/// One row block of `gelu(x + bias)`: `i` holds whole rows of `bias.len()` values.
#[inline(always)]
fn bias_gelu_rows_generic(o: &mut [f32], i: &[f32], bias: &[f32]) {
    for (o, i) in o
        .chunks_exact_mut(bias.len())
        .zip(i.chunks_exact(bias.len()))
    {
        for ((o, &x), &b) in o.iter_mut().zip(i).zip(bias) {
            *o = gelu_f32(x + b);
        }
    }
}
simd_dispatch!(bias_gelu_rows => bias_gelu_rows_generic(o: &mut [f32], i: &[f32], bias: &[f32]));

/// Row softmax: max and sum with sixteen accumulators (one AVX-512 register: with eight the
/// compiler kept the exponential at half width, and the backbone's softmax took 8 % of a bf16
/// encode), `exp_f32`. A row's last n mod 16 values go through the same 16-lane code, padded
/// (with −∞ for the max, their exponentials masked out of the sum), not a scalar loop: DINOv2's
/// rows are 197 long, and the 5-value tail cost a third of the row.
#[inline(always)]
fn softmax_rows_generic(o: &mut [f32], i: &[f32], n: usize) {
    const W: usize = 16;
    for (o, x) in o.chunks_exact_mut(n).zip(i.chunks_exact(n)) {
        let nw = n / W * W;
        let tail = n - nw;
        let mut xt = [f32::NEG_INFINITY; W];
        xt[..tail].copy_from_slice(&x[nw..]);
        let mut mw = xt;
        for c in x[..nw].chunks_exact(W) {
            for k in 0..W {
                mw[k] = if c[k] > mw[k] { c[k] } else { mw[k] };
            }
        }
        let m = mw.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sw = [0f32; W];
        for (oc, xc) in o[..nw].chunks_exact_mut(W).zip(x[..nw].chunks_exact(W)) {
            for k in 0..W {
                oc[k] = exp_f32(xc[k] - m);
                sw[k] += oc[k];
            }
        }
        let mut et = [0f32; W];
        for k in 0..W {
            let e = exp_f32(xt[k] - m);
            et[k] = if k < tail { e } else { 0.0 };
            sw[k] += et[k];
        }
        o[nw..].copy_from_slice(&et[..tail]);
        let sum: f32 = sw.iter().sum();
        let inv = 1.0 / sum;
        for o in o.iter_mut() {
            *o *= inv;
        }
    }
}
simd_dispatch!(pub(crate) softmax_rows => softmax_rows_generic(o: &mut [f32], i: &[f32], n: usize));

#[inline(always)]
fn add_bias_residual_rows_generic(o: &mut [f32], x: &[f32], y: &[f32], b: &[f32]) {
    let n = b.len();
    for ((o, x), y) in o
        .chunks_exact_mut(n)
        .zip(x.chunks_exact(n))
        .zip(y.chunks_exact(n))
    {
        for (((o, &x), &y), &b) in o.iter_mut().zip(x).zip(y).zip(b) {
            *o = x + (y + b);
        }
    }
}
simd_dispatch!(add_bias_residual_rows => add_bias_residual_rows_generic(o: &mut [f32], x: &[f32], y: &[f32], b: &[f32]));

/// A LayerNorm's affine parameters [D] and eps, for [`layer_norm_rows`] and the fused MLP (`gemm::residual_mlp`).
#[derive(Clone, Copy)]
pub struct RowNorm<'a> {
    /// Scale γ [D].
    pub weight: &'a [f32],
    /// Shift β [D].
    pub bias: &'a [f32],
    /// ε added to the (biased) variance inside the square root.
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

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::test_values as values;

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
}
