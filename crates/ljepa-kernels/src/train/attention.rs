//! Attention forward and backward of one sample, all heads (f32 and f64), with an optional
//! key-padding mask (`key_keep`, one value per key: 0 = the key is ignored, as torch's
//! `key_padding_mask` = True).

use super::{dot, Real};

/// The softmax probabilities of head `h` of one sample, transposed: `pt[j·l + i]` = P(query i →
/// key j), with `qt[c·l + i]` = q[i][c]·scale filled on the way. Query-innermost, as in the
/// inference kernel (`attention::attention_head_generic`), so every loop vectorises over queries.
/// A key with `key_keep[j] == 0` gets probability exactly 0 (its logits are never computed and
/// take no part in the max or the sum), which is what torch's −inf logit gives: exp(−inf) = 0.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn head_probabilities<T: Real>(
    x: &[T],
    key_keep: Option<&[u8]>,
    h: usize,
    l: usize,
    d: usize,
    hd: usize,
    scale: T,
    qt: &mut [T],
    pt: &mut [T],
    m: &mut [T],
    s: &mut [T],
) {
    let ignored = |j: usize| key_keep.is_some_and(|k| k[j] == 0);
    let (qo, ko) = (h * hd, d + h * hd);
    for i in 0..l {
        for c in 0..hd {
            qt[c * l + i] = x[i * 3 * d + qo + c] * scale;
        }
    }
    pt.fill(T::ZERO);
    for j in 0..l {
        if ignored(j) {
            continue;
        }
        let kj = &x[j * 3 * d + ko..j * 3 * d + ko + hd];
        let row = &mut pt[j * l..(j + 1) * l];
        for (c, &k) in kj.iter().enumerate() {
            for (p, &q) in row.iter_mut().zip(&qt[c * l..(c + 1) * l]) {
                *p += k * q;
            }
        }
    }
    m.fill(T::NEG_INF);
    for (j, row) in pt.chunks_exact(l).enumerate() {
        if ignored(j) {
            continue;
        }
        for (m, &x) in m.iter_mut().zip(row) {
            *m = if x > *m { x } else { *m };
        }
    }
    s.fill(T::ZERO);
    for (j, row) in pt.chunks_exact_mut(l).enumerate() {
        if ignored(j) {
            continue; // the row stays 0
        }
        for ((x, &m), s) in row.iter_mut().zip(m.iter()).zip(s.iter_mut()) {
            *x = (*x - m).exp_k();
            *s += *x;
        }
    }
    // normalise before the dropout and the product with v, in torch's order
    for row in pt.chunks_exact_mut(l) {
        for (x, &s) in row.iter_mut().zip(s.iter()) {
            *x /= s;
        }
    }
}

/// The dropout factors of head `h`, transposed like the probabilities: `mt[j·l + i]` =
/// keep[h][i][j]·ds (the mask is [H, L_q, L_k], torch's attention-probability layout).
#[inline(always)]
fn head_keep<T: Real>(keep: &[u8], h: usize, l: usize, ds: T, mt: &mut [T]) {
    let k = &keep[h * l * l..(h + 1) * l * l];
    for i in 0..l {
        for j in 0..l {
            mt[j * l + i] = if k[i * l + j] != 0 { ds } else { T::ZERO };
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn attention_fwd_sample<T: Real>(
    x: &[T],
    keep: Option<&[u8]>,
    key_keep: Option<&[u8]>,
    o: &mut [T],
    l: usize,
    heads: usize,
    scale: T,
    ds: T,
) {
    let d = o.len() / l;
    let hd = d / heads;
    let (mut qt, mut pt, mut ot) = (
        vec![T::ZERO; hd * l],
        vec![T::ZERO; l * l],
        vec![T::ZERO; hd * l],
    );
    let (mut m, mut s) = (vec![T::ZERO; l], vec![T::ZERO; l]);
    let mut mt = vec![T::ZERO; if keep.is_some() { l * l } else { 0 }];
    for h in 0..heads {
        head_probabilities(
            x, key_keep, h, l, d, hd, scale, &mut qt, &mut pt, &mut m, &mut s,
        );
        if let Some(k) = keep {
            head_keep(k, h, l, ds, &mut mt);
            for (p, &f) in pt.iter_mut().zip(&mt) {
                *p *= f;
            }
        }
        // oᵀ[c][i] = Σ_j v[j][c] · p[i][j]
        let vo = 2 * d + h * hd;
        ot.fill(T::ZERO);
        for (j, row) in pt.chunks_exact(l).enumerate() {
            let vj = &x[j * 3 * d + vo..j * 3 * d + vo + hd];
            for (c, &v) in vj.iter().enumerate() {
                for (o, &p) in ot[c * l..(c + 1) * l].iter_mut().zip(row) {
                    *o += v * p;
                }
            }
        }
        for i in 0..l {
            for c in 0..hd {
                o[i * d + h * hd + c] = ot[c * l + i];
            }
        }
    }
}

/// Gradient of one sample's attention with respect to its packed qkv, from the output gradient
/// `g` and the forward's output `out` (both [L, D]). Per head, with P the softmax, M the dropout
/// factors and P̃ = P∘M: dV = P̃ᵀ dO, dP̃ = dO Vᵀ, dS = P∘(dP̃∘M − δ) with δᵢ = dOᵢ·Oᵢ,
/// dq = scale·dS K, dk = dSᵀ (scale·q). An ignored key has P = 0 in its column, so its dk, dv
/// and its share of every dq come out exactly 0, as torch's.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn attention_bwd_sample<T: Real>(
    x: &[T],
    out: &[T],
    g: &[T],
    keep: Option<&[u8]>,
    key_keep: Option<&[u8]>,
    dx: &mut [T],
    l: usize,
    heads: usize,
    scale: T,
    ds: T,
) {
    let d = out.len() / l;
    let hd = d / heads;
    let (mut qt, mut pt) = (vec![T::ZERO; hd * l], vec![T::ZERO; l * l]);
    let (mut m, mut s) = (vec![T::ZERO; l], vec![T::ZERO; l]);
    let (mut gt, mut dqt) = (vec![T::ZERO; hd * l], vec![T::ZERO; hd * l]);
    let (mut delta, mut dp, mut pd, mut dsr) = (
        vec![T::ZERO; l],
        vec![T::ZERO; l],
        vec![T::ZERO; l],
        vec![T::ZERO; l],
    );
    let mut mt = vec![T::ZERO; if keep.is_some() { l * l } else { 0 }];
    for h in 0..heads {
        let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
        head_probabilities(
            x, key_keep, h, l, d, hd, scale, &mut qt, &mut pt, &mut m, &mut s,
        );
        if let Some(k) = keep {
            head_keep(k, h, l, ds, &mut mt);
        }
        for i in 0..l {
            for c in 0..hd {
                gt[c * l + i] = g[i * d + qo + c];
            }
        }
        delta.fill(T::ZERO);
        for c in 0..hd {
            for (i, dl) in delta.iter_mut().enumerate() {
                *dl += gt[c * l + i] * out[i * d + qo + c];
            }
        }
        dqt.fill(T::ZERO);
        for j in 0..l {
            let vj = &x[j * 3 * d + vo..j * 3 * d + vo + hd];
            let kj = &x[j * 3 * d + ko..j * 3 * d + ko + hd];
            let prow = &pt[j * l..(j + 1) * l];
            // dP̃[i][j] = Σ_c dO[i][c] v[j][c]
            dp.fill(T::ZERO);
            for (c, &v) in vj.iter().enumerate() {
                for (a, &gv) in dp.iter_mut().zip(&gt[c * l..(c + 1) * l]) {
                    *a += v * gv;
                }
            }
            match keep {
                Some(_) => {
                    let mrow = &mt[j * l..(j + 1) * l];
                    for i in 0..l {
                        pd[i] = prow[i] * mrow[i];
                        dsr[i] = prow[i] * (dp[i] * mrow[i] - delta[i]);
                    }
                }
                None => {
                    pd.copy_from_slice(prow);
                    for i in 0..l {
                        dsr[i] = prow[i] * (dp[i] - delta[i]);
                    }
                }
            }
            for c in 0..hd {
                dx[j * 3 * d + vo + c] = dot(&pd, &gt[c * l..(c + 1) * l]);
                dx[j * 3 * d + ko + c] = dot(&dsr, &qt[c * l..(c + 1) * l]);
            }
            for (c, &k) in kj.iter().enumerate() {
                for (a, &v) in dqt[c * l..(c + 1) * l].iter_mut().zip(&dsr) {
                    *a += v * k;
                }
            }
        }
        for i in 0..l {
            for c in 0..hd {
                dx[i * 3 * d + qo + c] = dqt[c * l + i] * scale;
            }
        }
    }
}
