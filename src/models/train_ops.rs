//! Fused kernels **with their own backward** for the predictor's training forward (fine-tuning).
//!
//! The differentiable predictor built from candle's primitive ops spends most of a training step
//! outside GEMM (`perf` on a batch-16 v6e step: element-wise binary ops 19 %, strided copies and
//! reductions 9 %, zero-filled gradient buffers 4 %, scalar `expf`/`erff` 7 %, page faults; GEMM
//! 13 %): every op of the composition is a graph node with a fresh output, a zero-initialised
//! gradient and its own backward sweep. Three groups of ops carry almost all of it, and each
//! becomes one candle custom op whose backward is one more fused kernel:
//!
//! * `attention`: packed qkv [B,L,3D] → merged heads [B,L,D], softmax and attention dropout
//!   inside. The backward recomputes the probabilities (L = 72 at full size: cheaper than
//!   keeping [B,H,L,L] alive) and uses δᵢ = dOᵢ·Oᵢ for the softmax's row term (FlashAttention's
//!   identity, which holds with dropout because O is the output after it).
//! * `layer_norm`: LayerNorm over the last axis with weight and bias (candle's fused LN has no
//!   backward at all; `layer_norm_slow` is seven ops).
//! * `bias_act`: `act(x + bias) · keep/(1−p)` for an `nn.Linear` whose matmul ran as one 2-D GEMM:
//!   the bias add, the exact GELU (or identity) and the dropout that follows it in one sweep.
//!
//! The kernels are generic over f32 (what runs) and f64 (the dtype of the parity tests against
//! PyTorch, which hold these backwards to ~1e-11). Reductions over rows (the bias and LN
//! parameter gradients) run over fixed 64-row chunks whose partial sums are added in order, so
//! the result does not depend on the thread count: resumed runs stay bit-exact. Every kernel is
//! also compiled with AVX-512 / AVX2 and picked at run time (see `ops::simd_dispatch`).
//!
//! CPU only; `supported` says whether a tensor can take this path, and the predictor keeps its
//! composition of candle ops for every other device (the CUDA build).

use std::sync::Arc;

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape,
    Storage, Tensor, WithDType,
};
use rayon::prelude::*;

use super::ops::{erf_f32, exp_f32, simd_dispatch};

/// Rows per chunk of the deterministic row reductions.
const ROW_CHUNK: usize = 64;

/// Whether `t` can use the fused training kernels (CPU, f32 or f64).
pub fn supported(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
}

// ------------------------------------------------------------------------------------------------
// The element type

/// f32 and f64: the arithmetic the kernels need, and the kernels themselves compiled per type
/// (each through `simd_dispatch`).
pub trait Real: WithDType + std::ops::Neg<Output = Self> {
    const ZERO: Self;
    const ONE: Self;
    const NEG_INF: Self;
    fn exp_k(self) -> Self;
    fn erf_k(self) -> Self;
    fn sqrt_k(self) -> Self;

    #[allow(clippy::too_many_arguments)]
    fn attention_fwd(
        x: &[Self],
        keep: Option<&[u8]>,
        o: &mut [Self],
        l: usize,
        heads: usize,
        scale: Self,
        ds: Self,
    );
    #[allow(clippy::too_many_arguments)]
    fn attention_bwd(
        x: &[Self],
        out: &[Self],
        g: &[Self],
        keep: Option<&[u8]>,
        dx: &mut [Self],
        l: usize,
        heads: usize,
        scale: Self,
        ds: Self,
    );
    fn ln_fwd(x: &[Self], w: &[Self], b: &[Self], y: &mut [Self], eps: Self);
    #[allow(clippy::too_many_arguments)]
    fn ln_bwd(
        x: &[Self],
        w: &[Self],
        g: &[Self],
        dx: &mut [Self],
        dw: &mut [Self],
        db: &mut [Self],
        eps: Self,
    );
    fn bias_act_fwd(
        x: &[Self],
        bias: &[Self],
        keep: Option<&[u8]>,
        y: &mut [Self],
        gelu: bool,
        ds: Self,
    );
    #[allow(clippy::too_many_arguments)]
    fn bias_act_bwd(
        x: &[Self],
        bias: &[Self],
        keep: Option<&[u8]>,
        g: &[Self],
        dx: &mut [Self],
        db: &mut [Self],
        gelu: bool,
        ds: Self,
    );
}

macro_rules! impl_real {
    ($t:ty, $exp:expr, $erf:expr) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const NEG_INF: Self = <$t>::NEG_INFINITY;
            #[inline(always)]
            fn exp_k(self) -> Self {
                $exp(self)
            }
            #[inline(always)]
            fn erf_k(self) -> Self {
                $erf(self)
            }
            #[inline(always)]
            fn sqrt_k(self) -> Self {
                self.sqrt()
            }
            fn attention_fwd(
                x: &[$t],
                keep: Option<&[u8]>,
                o: &mut [$t],
                l: usize,
                heads: usize,
                scale: $t,
                ds: $t,
            ) {
                simd_dispatch!(k => attention_fwd_sample::<$t>(x: &[$t], keep: Option<&[u8]>, o: &mut [$t], l: usize, heads: usize, scale: $t, ds: $t));
                k(x, keep, o, l, heads, scale, ds)
            }
            fn attention_bwd(
                x: &[$t],
                out: &[$t],
                g: &[$t],
                keep: Option<&[u8]>,
                dx: &mut [$t],
                l: usize,
                heads: usize,
                scale: $t,
                ds: $t,
            ) {
                simd_dispatch!(k => attention_bwd_sample::<$t>(x: &[$t], out: &[$t], g: &[$t], keep: Option<&[u8]>, dx: &mut [$t], l: usize, heads: usize, scale: $t, ds: $t));
                k(x, out, g, keep, dx, l, heads, scale, ds)
            }
            fn ln_fwd(x: &[$t], w: &[$t], b: &[$t], y: &mut [$t], eps: $t) {
                simd_dispatch!(k => ln_fwd_rows::<$t>(x: &[$t], w: &[$t], b: &[$t], y: &mut [$t], eps: $t));
                k(x, w, b, y, eps)
            }
            fn ln_bwd(
                x: &[$t],
                w: &[$t],
                g: &[$t],
                dx: &mut [$t],
                dw: &mut [$t],
                db: &mut [$t],
                eps: $t,
            ) {
                simd_dispatch!(k => ln_bwd_rows::<$t>(x: &[$t], w: &[$t], g: &[$t], dx: &mut [$t], dw: &mut [$t], db: &mut [$t], eps: $t));
                k(x, w, g, dx, dw, db, eps)
            }
            fn bias_act_fwd(
                x: &[$t],
                bias: &[$t],
                keep: Option<&[u8]>,
                y: &mut [$t],
                gelu: bool,
                ds: $t,
            ) {
                simd_dispatch!(k => bias_act_fwd_rows::<$t>(x: &[$t], bias: &[$t], keep: Option<&[u8]>, y: &mut [$t], gelu: bool, ds: $t));
                k(x, bias, keep, y, gelu, ds)
            }
            fn bias_act_bwd(
                x: &[$t],
                bias: &[$t],
                keep: Option<&[u8]>,
                g: &[$t],
                dx: &mut [$t],
                db: &mut [$t],
                gelu: bool,
                ds: $t,
            ) {
                simd_dispatch!(k => bias_act_bwd_rows::<$t>(x: &[$t], bias: &[$t], keep: Option<&[u8]>, g: &[$t], dx: &mut [$t], db: &mut [$t], gelu: bool, ds: $t));
                k(x, bias, keep, g, dx, db, gelu, ds)
            }
        }
    };
}

impl_real!(f32, exp_f32, erf_f32);
impl_real!(
    f64,
    f64::exp,
    candle_core::cpu::erf::erf_f64 // libm's, what candle's f64 `erf` op uses
);

/// Σ aᵢbᵢ with eight independent accumulators, so the compiler vectorises it (a single running
/// sum is a serial dependency chain: float addition is not reassociated).
#[inline(always)]
fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    let n8 = a.len() / 8 * 8;
    let mut acc = [T::ZERO; 8];
    for (ca, cb) in a[..n8].chunks_exact(8).zip(b[..n8].chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += ca[k] * cb[k];
        }
    }
    let mut s = T::ZERO;
    for v in acc {
        s += v;
    }
    for (&x, &y) in a[n8..].iter().zip(&b[n8..]) {
        s += x * y;
    }
    s
}

#[inline(always)]
fn sum<T: Real>(a: &[T]) -> T {
    let n8 = a.len() / 8 * 8;
    let mut acc = [T::ZERO; 8];
    for c in a[..n8].chunks_exact(8) {
        for k in 0..8 {
            acc[k] += c[k];
        }
    }
    let mut s = T::ZERO;
    for v in acc {
        s += v;
    }
    for &x in &a[n8..] {
        s += x;
    }
    s
}

// ------------------------------------------------------------------------------------------------
// Attention

/// The softmax probabilities of head `h` of one sample, transposed: `pt[j·l + i]` = P(query i →
/// key j), with `qt[c·l + i]` = q[i][c]·scale filled on the way. Query-innermost, as in the
/// inference kernel (`ops::attention_head_generic`), so every loop vectorises over queries.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn head_probabilities<T: Real>(
    x: &[T],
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
    let (qo, ko) = (h * hd, d + h * hd);
    for i in 0..l {
        for c in 0..hd {
            qt[c * l + i] = x[i * 3 * d + qo + c] * scale;
        }
    }
    pt.fill(T::ZERO);
    for j in 0..l {
        let kj = &x[j * 3 * d + ko..j * 3 * d + ko + hd];
        let row = &mut pt[j * l..(j + 1) * l];
        for (c, &k) in kj.iter().enumerate() {
            for (p, &q) in row.iter_mut().zip(&qt[c * l..(c + 1) * l]) {
                *p += k * q;
            }
        }
    }
    m.fill(T::NEG_INF);
    for row in pt.chunks_exact(l) {
        for (m, &x) in m.iter_mut().zip(row) {
            *m = if x > *m { x } else { *m };
        }
    }
    s.fill(T::ZERO);
    for row in pt.chunks_exact_mut(l) {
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
fn attention_fwd_sample<T: Real>(
    x: &[T],
    keep: Option<&[u8]>,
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
        head_probabilities(x, h, l, d, hd, scale, &mut qt, &mut pt, &mut m, &mut s);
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
/// dq = scale·dS K, dk = dSᵀ (scale·q).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn attention_bwd_sample<T: Real>(
    x: &[T],
    out: &[T],
    g: &[T],
    keep: Option<&[u8]>,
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
        head_probabilities(x, h, l, d, hd, scale, &mut qt, &mut pt, &mut m, &mut s);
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

struct Attention {
    heads: usize,
    scale: f64,
    /// Dropout keep masks [B, H, L, L] (1 = keep), or None.
    keep: Option<Arc<Vec<u8>>>,
    /// 1/(1−p), applied to kept entries.
    drop_scale: f64,
}

impl Attention {
    fn dims(&self, shape: &Shape) -> Result<(usize, usize, usize)> {
        let (b, l, d3) = shape.dims3()?;
        let d = d3 / 3;
        if d3 % 3 != 0 || d % self.heads != 0 {
            bail!(
                "train-attention: width {d3} is not 3 × {} heads × head_dim",
                self.heads
            );
        }
        if let Some(k) = &self.keep {
            if k.len() != b * self.heads * l * l {
                bail!(
                    "train-attention: dropout mask of {} values, expected [{b},{},{l},{l}]",
                    k.len(),
                    self.heads
                );
            }
        }
        Ok((b, l, d))
    }

    fn fwd<T: Real>(&self, x: &[T], b: usize, l: usize, d: usize) -> Vec<T> {
        let hll = self.heads * l * l;
        let mut out = vec![T::ZERO; b * l * d];
        let (scale, ds) = (T::from_f64(self.scale), T::from_f64(self.drop_scale));
        out.par_chunks_mut(l * d)
            .zip(x.par_chunks(l * 3 * d))
            .enumerate()
            .for_each(|(bi, (o, x))| {
                let keep = self.keep.as_ref().map(|k| &k[bi * hll..(bi + 1) * hll]);
                T::attention_fwd(x, keep, o, l, self.heads, scale, ds)
            });
        out
    }

    fn bwd_typed<T: Real>(&self, x: &Tensor, out: &Tensor, g: &Tensor) -> Result<Tensor> {
        let (b, l, d) = self.dims(x.shape())?;
        let hll = self.heads * l * l;
        let (scale, ds) = (T::from_f64(self.scale), T::from_f64(self.drop_scale));
        let mut dx = vec![T::ZERO; b * l * 3 * d];
        with_cpu::<T, _>(x, |xs| {
            with_cpu::<T, _>(out, |os| {
                with_cpu::<T, _>(g, |gs| {
                    dx.par_chunks_mut(l * 3 * d)
                        .zip(xs.par_chunks(l * 3 * d))
                        .zip(os.par_chunks(l * d).zip(gs.par_chunks(l * d)))
                        .enumerate()
                        .for_each(|(bi, ((dx, x), (o, g)))| {
                            let keep = self.keep.as_ref().map(|k| &k[bi * hll..(bi + 1) * hll]);
                            T::attention_bwd(x, o, g, keep, dx, l, self.heads, scale, ds)
                        });
                    Ok(())
                })
            })
        })?;
        Tensor::from_vec(dx, (b, l, 3 * d), &Device::Cpu)
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "train-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, lay: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, l, d) = self.dims(lay.shape())?;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(self.fwd(contiguous(v, lay)?, b, l, d)),
            CpuStorage::F64(v) => CpuStorage::F64(self.fwd(contiguous(v, lay)?, b, l, d)),
            _ => bail!("train-attention: f32 or f64 only"),
        };
        Ok((out, Shape::from((b, l, d))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(match arg.dtype() {
            DType::F32 => self.bwd_typed::<f32>(arg, res, grad)?,
            DType::F64 => self.bwd_typed::<f64>(arg, res, grad)?,
            dt => bail!("train-attention: no backward for {dt:?}"),
        }))
    }
}

/// Multi-head self-attention over a packed `qkv` [B,L,3D] (q | k | v row blocks, heads
/// contiguous column chunks, as torch's MultiheadAttention packs them): softmax(q·scale·kᵀ),
/// then dropout with the given keep masks [B,H,L,L] scaled by `drop_scale`, then ·v, heads
/// merged to [B,L,D]. Differentiable with respect to `qkv`.
pub fn attention(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    keep: Option<Vec<u8>>,
    drop_scale: f64,
) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(Attention {
        heads,
        scale,
        keep: keep.map(Arc::new),
        drop_scale,
    })
}

// ------------------------------------------------------------------------------------------------
// LayerNorm

#[inline(always)]
fn row_stats<T: Real>(x: &[T], eps: T) -> (T, T) {
    let n = T::from_f64(x.len() as f64);
    let mean = sum(x) / n;
    let mut acc = [T::ZERO; 8];
    let n8 = x.len() / 8 * 8;
    for c in x[..n8].chunks_exact(8) {
        for k in 0..8 {
            let v = c[k] - mean;
            acc[k] += v * v;
        }
    }
    let mut var = T::ZERO;
    for v in acc {
        var += v;
    }
    for &v in &x[n8..] {
        var += (v - mean) * (v - mean);
    }
    (mean, T::ONE / (var / n + eps).sqrt_k())
}

#[inline(always)]
fn ln_fwd_rows<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], eps: T) {
    let d = w.len();
    for (x, y) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let (mean, rstd) = row_stats(x, eps);
        for (((y, &x), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
            *y = (x - mean) * rstd * w + b;
        }
    }
}

/// dx = rstd·(ĝ − mean(ĝ) − x̂·mean(ĝ∘x̂)) with ĝ = g∘w; dw += Σ g∘x̂, db += Σ g over the rows.
#[inline(always)]
fn ln_bwd_rows<T: Real>(
    x: &[T],
    w: &[T],
    g: &[T],
    dx: &mut [T],
    dw: &mut [T],
    db: &mut [T],
    eps: T,
) {
    let d = w.len();
    let n = T::from_f64(d as f64);
    let mut xh = vec![T::ZERO; d];
    let mut gw = vec![T::ZERO; d];
    for ((x, g), dx) in x
        .chunks_exact(d)
        .zip(g.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
    {
        let (mean, rstd) = row_stats(x, eps);
        for ((xh, gw), ((&x, &g), &w)) in
            xh.iter_mut().zip(gw.iter_mut()).zip(x.iter().zip(g).zip(w))
        {
            *xh = (x - mean) * rstd;
            *gw = g * w;
        }
        let a = sum(&gw) / n;
        let bm = dot(&gw, &xh) / n;
        for ((dx, &gw), &xh) in dx.iter_mut().zip(&gw).zip(&xh) {
            *dx = rstd * (gw - a - xh * bm);
        }
        for (((dw, db), &g), &xh) in dw.iter_mut().zip(db.iter_mut()).zip(g).zip(&xh) {
            *dw += g * xh;
            *db += g;
        }
    }
}

struct LayerNormOp {
    eps: f64,
}

impl LayerNormOp {
    fn fwd<T: Real>(&self, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
        let d = w.len();
        let mut y = vec![T::ZERO; x.len()];
        let eps = T::from_f64(self.eps);
        y.par_chunks_mut(ROW_CHUNK * d)
            .zip(x.par_chunks(ROW_CHUNK * d))
            .for_each(|(y, x)| T::ln_fwd(x, w, b, y, eps));
        y
    }

    fn bwd_typed<T: Real>(
        &self,
        x: &Tensor,
        w: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let d = w.elem_count();
        let eps = T::from_f64(self.eps);
        let mut dx = vec![T::ZERO; x.elem_count()];
        let partial: Vec<(Vec<T>, Vec<T>)> = with_cpu::<T, _>(x, |xs| {
            with_cpu::<T, _>(w, |ws| {
                with_cpu::<T, _>(g, |gs| {
                    Ok(dx
                        .par_chunks_mut(ROW_CHUNK * d)
                        .zip(xs.par_chunks(ROW_CHUNK * d))
                        .zip(gs.par_chunks(ROW_CHUNK * d))
                        .map(|((dx, x), g)| {
                            let (mut dw, mut db) = (vec![T::ZERO; d], vec![T::ZERO; d]);
                            T::ln_bwd(x, ws, g, dx, &mut dw, &mut db, eps);
                            (dw, db)
                        })
                        .collect())
                })
            })
        })?;
        let (pw, pb): (Vec<Vec<T>>, Vec<Vec<T>>) = partial.into_iter().unzip();
        let (dw, db) = (sum_in_order(pw, d), sum_in_order(pb, d));
        Ok((
            Tensor::from_vec(dx, x.shape(), &Device::Cpu)?,
            Tensor::from_vec(dw, d, &Device::Cpu)?,
            Tensor::from_vec(db, d, &Device::Cpu)?,
        ))
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "train-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = l2.shape().elem_count();
        if l1.shape().dims().last() != Some(&d) || l3.shape().elem_count() != d {
            bail!(
                "train-layer-norm: input {:?}, weight {:?}, bias {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => CpuStorage::F32(
                self.fwd(contiguous(x, l1)?, contiguous(w, l2)?, contiguous(b, l3)?),
            ),
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => CpuStorage::F64(
                self.fwd(contiguous(x, l1)?, contiguous(w, l2)?, contiguous(b, l3)?),
            ),
            _ => bail!("train-layer-norm: f32 or f64 only, all three the same dtype"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, w, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, w, grad)?,
            dt => bail!("train-layer-norm: no backward for {dt:?}"),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `nn.LayerNorm` over the last axis (biased variance, eps inside the root), differentiable in
/// the input, the weight and the bias.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

// ------------------------------------------------------------------------------------------------
// Bias + activation + dropout

const SQRT_2PI_INV: f64 = 0.398_942_280_401_432_7; // 1/√(2π), to f64 precision

#[inline(always)]
fn gelu_k<T: Real>(z: T) -> T {
    let half = T::from_f64(0.5);
    z * half * (T::ONE + (z * T::from_f64(std::f64::consts::FRAC_1_SQRT_2)).erf_k())
}

/// d/dz of z·Φ(z): Φ(z) + z·φ(z), as torch's GeluBackward (erf) computes it.
#[inline(always)]
fn gelu_grad_k<T: Real>(z: T) -> T {
    let half = T::from_f64(0.5);
    let cdf = half * (T::ONE + (z * T::from_f64(std::f64::consts::FRAC_1_SQRT_2)).erf_k());
    let pdf = (-half * z * z).exp_k() * T::from_f64(SQRT_2PI_INV);
    cdf + z * pdf
}

#[inline(always)]
fn bias_act_fwd_rows<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    y: &mut [T],
    gelu: bool,
    ds: T,
) {
    let m = bias.len();
    for (r, (x, y)) in x.chunks_exact(m).zip(y.chunks_exact_mut(m)).enumerate() {
        if gelu {
            for ((y, &x), &b) in y.iter_mut().zip(x).zip(bias) {
                *y = gelu_k(x + b);
            }
        } else {
            for ((y, &x), &b) in y.iter_mut().zip(x).zip(bias) {
                *y = x + b;
            }
        }
        if let Some(k) = keep {
            for (y, &k) in y.iter_mut().zip(&k[r * m..(r + 1) * m]) {
                *y *= if k != 0 { ds } else { T::ZERO };
            }
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bias_act_bwd_rows<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    g: &[T],
    dx: &mut [T],
    db: &mut [T],
    gelu: bool,
    ds: T,
) {
    let m = bias.len();
    for (r, ((x, g), dx)) in x
        .chunks_exact(m)
        .zip(g.chunks_exact(m))
        .zip(dx.chunks_exact_mut(m))
        .enumerate()
    {
        dx.copy_from_slice(g);
        if let Some(k) = keep {
            for (d, &k) in dx.iter_mut().zip(&k[r * m..(r + 1) * m]) {
                *d *= if k != 0 { ds } else { T::ZERO };
            }
        }
        if gelu {
            for ((d, &x), &b) in dx.iter_mut().zip(x).zip(bias) {
                *d *= gelu_grad_k(x + b);
            }
        }
        for (db, &d) in db.iter_mut().zip(dx.iter()) {
            *db += d;
        }
    }
}

struct BiasAct {
    gelu: bool,
    /// Dropout keep masks, one per element of the input (1 = keep), or None.
    keep: Option<Arc<Vec<u8>>>,
    drop_scale: f64,
}

impl BiasAct {
    fn check(&self, x: &Shape, bias: &Shape) -> Result<usize> {
        let m = bias.elem_count();
        if x.dims().last() != Some(&m) {
            bail!("train-bias-act: input {x:?} does not end in the bias width {m}");
        }
        if let Some(k) = &self.keep {
            if k.len() != x.elem_count() {
                bail!(
                    "train-bias-act: dropout mask of {} values for an input {x:?}",
                    k.len()
                );
            }
        }
        Ok(m)
    }

    fn fwd<T: Real>(&self, x: &[T], bias: &[T]) -> Vec<T> {
        let m = bias.len();
        let mut y = vec![T::ZERO; x.len()];
        let ds = T::from_f64(self.drop_scale);
        let c = ROW_CHUNK * m;
        y.par_chunks_mut(c)
            .zip(x.par_chunks(c))
            .enumerate()
            .for_each(|(ci, (y, x))| {
                let keep = self.keep.as_ref().map(|k| &k[ci * c..ci * c + x.len()]);
                T::bias_act_fwd(x, bias, keep, y, self.gelu, ds)
            });
        y
    }

    fn bwd_typed<T: Real>(
        &self,
        x: &Tensor,
        bias: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let m = self.check(x.shape(), bias.shape())?;
        let ds = T::from_f64(self.drop_scale);
        let c = ROW_CHUNK * m;
        let mut dx = vec![T::ZERO; x.elem_count()];
        let partial: Vec<Vec<T>> = with_cpu::<T, _>(x, |xs| {
            with_cpu::<T, _>(bias, |bs| {
                with_cpu::<T, _>(g, |gs| {
                    Ok(dx
                        .par_chunks_mut(c)
                        .zip(xs.par_chunks(c))
                        .zip(gs.par_chunks(c))
                        .enumerate()
                        .map(|(ci, ((dx, x), g))| {
                            let keep = self.keep.as_ref().map(|k| &k[ci * c..ci * c + x.len()]);
                            let mut db = vec![T::ZERO; m];
                            T::bias_act_bwd(x, bs, keep, g, dx, &mut db, self.gelu, ds);
                            db
                        })
                        .collect())
                })
            })
        })?;
        let db = sum_in_order(partial, m);
        Ok((
            Tensor::from_vec(dx, x.shape(), &Device::Cpu)?,
            Tensor::from_vec(db, m, &Device::Cpu)?,
        ))
    }
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "train-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.check(l1.shape(), l2.shape())?;
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(b)) => {
                CpuStorage::F32(self.fwd(contiguous(x, l1)?, contiguous(b, l2)?))
            }
            (CpuStorage::F64(x), CpuStorage::F64(b)) => {
                CpuStorage::F64(self.fwd(contiguous(x, l1)?, contiguous(b, l2)?))
            }
            _ => bail!("train-bias-act: f32 or f64 only, both the same dtype"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, db) = match x.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, bias, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, bias, grad)?,
            dt => bail!("train-bias-act: no backward for {dt:?}"),
        };
        Ok((Some(dx), Some(db)))
    }
}

/// `act(x + bias)`, then dropout with one keep value per element (`keep`, scaled by
/// `drop_scale`), over the last axis of `x` [.., M] with `bias` [M]; `gelu` picks the exact
/// (erf) GELU, otherwise the identity. Differentiable in `x` and `bias`.
pub fn bias_act(
    x: &Tensor,
    bias: &Tensor,
    gelu: bool,
    keep: Option<Vec<u8>>,
    drop_scale: f64,
) -> Result<Tensor> {
    x.contiguous()?.apply_op2(
        &bias.contiguous()?,
        BiasAct {
            gelu,
            keep: keep.map(Arc::new),
            drop_scale,
        },
    )
}

// ------------------------------------------------------------------------------------------------
// Storage access

fn contiguous<'a, T>(v: &'a [T], lay: &Layout) -> Result<&'a [T]> {
    match lay.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("train ops: contiguous inputs only"),
    }
}

/// Runs `f` on the values of a CPU tensor (made contiguous first).
fn with_cpu<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (st, lay) = t.storage_and_layout();
    let Storage::Cpu(cs) = &*st else {
        bail!("train ops: CPU tensors only")
    };
    f(contiguous(T::cpu_storage_as_slice(cs)?, lay)?)
}

/// The element-wise sum of per-chunk partial sums (each of length `d`), added in chunk order so
/// that the result does not depend on the thread count.
fn sum_in_order<T: Real>(partial: Vec<Vec<T>>, d: usize) -> Vec<T> {
    let mut out = vec![T::ZERO; d];
    for p in partial {
        for (a, b) in out.iter_mut().zip(p) {
            *a += b;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn randn(seed: u64, shape: &[usize], dtype: DType) -> Tensor {
        crate::util::seeded_normal(seed, shape, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    fn keep_mask(seed: u64, n: usize) -> Vec<u8> {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| (r.random::<f64>() >= 0.3) as u8).collect()
    }

    fn rel(a: &Tensor, b: &Tensor) -> f64 {
        let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
        let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
        let n = (&a - &b).unwrap().sqr().unwrap().sum_all().unwrap();
        let d = b.sqr().unwrap().sum_all().unwrap();
        (n.to_scalar::<f64>().unwrap() / d.to_scalar::<f64>().unwrap().max(1e-300)).sqrt()
    }

    /// The composition of candle ops that each fused op replaces (the predictor's reference path).
    fn attention_reference(
        qkv: &Tensor,
        heads: usize,
        scale: f64,
        keep: Option<&[u8]>,
        ds: f64,
    ) -> Tensor {
        let (b, l, d3) = qkv.dims3().unwrap();
        let d = d3 / 3;
        let hd = d / heads;
        let split = |i: usize| {
            qkv.narrow(2, i * d, d)
                .unwrap()
                .reshape((b, l, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let q = (split(0) * scale).unwrap();
        let mut att =
            candle_nn::ops::softmax(&q.matmul(&split(1).t().unwrap()).unwrap(), 3).unwrap();
        if let Some(k) = keep {
            let m = Tensor::from_vec(k.to_vec(), (b, heads, l, l), &Device::Cpu)
                .unwrap()
                .to_dtype(qkv.dtype())
                .unwrap()
                .affine(ds, 0.0)
                .unwrap();
            att = (att * m).unwrap();
        }
        att.matmul(&split(2))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, l, d))
            .unwrap()
    }

    /// Forward values and the gradients of a random linear functional Σ r∘y, fused vs reference.
    fn compare(
        inputs: &[Tensor],
        fused: impl Fn(&[Tensor]) -> Tensor,
        reference: impl Fn(&[Tensor]) -> Tensor,
        tol: f64,
        what: &str,
    ) {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let yf = fused(&ts);
        let yr = reference(&ts);
        assert_eq!(yf.dims(), yr.dims(), "{what}");
        let e = rel(&yf, &yr);
        assert!(e <= tol, "{what}: forward relative error {e:e}");
        let r = randn(99, yf.dims(), yf.dtype());
        let gf = (&yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (&yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let (a, b) = (gf.get(v).unwrap(), gr.get(v).unwrap());
            let e = rel(a, b);
            assert!(
                e <= tol,
                "{what}: gradient of input {i}: relative error {e:e}"
            );
        }
    }

    #[test]
    fn fused_attention_forward_and_backward_match_the_composition() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-5)] {
            for (b, l, heads, hd, drop) in [
                (2, 72, 16, 8, true),
                (3, 9, 2, 5, false),
                (1, 13, 3, 4, true),
            ] {
                let qkv = randn(1, &[b, l, 3 * heads * hd], dtype);
                let scale = 1.0 / (hd as f64).sqrt();
                let keep = drop.then(|| keep_mask(2, b * heads * l * l));
                let k2 = keep.clone();
                compare(
                    &[qkv],
                    |t| attention(&t[0], heads, scale, k2.clone(), 1.0 / 0.7).unwrap(),
                    |t| attention_reference(&t[0], heads, scale, keep.as_deref(), 1.0 / 0.7),
                    tol,
                    &format!("attention {dtype:?} b{b} l{l} h{heads}x{hd} dropout {drop}"),
                );
            }
        }
    }

    #[test]
    fn fused_layer_norm_matches_layer_norm_slow() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            for shape in [vec![4, 70, 128], vec![3, 5], vec![130, 17]] {
                let d = *shape.last().unwrap();
                let x = (randn(3, &shape, dtype) * 2.0)
                    .unwrap()
                    .affine(1.0, 0.5)
                    .unwrap();
                let w = randn(4, &[d], dtype);
                let b = randn(5, &[d], dtype);
                compare(
                    &[x, w, b],
                    |t| layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap(),
                    |t| candle_nn::ops::layer_norm_slow(&t[0], &t[1], &t[2], 1e-5).unwrap(),
                    tol,
                    &format!("layer norm {dtype:?} {shape:?}"),
                );
            }
        }
    }

    #[test]
    fn fused_bias_gelu_dropout_matches_the_composition() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-6)] {
            for (shape, gelu, drop) in [
                (vec![2, 70, 96], true, true),
                (vec![2, 70, 96], false, true),
                (vec![130, 7], true, false),
                (vec![5, 3], false, false),
            ] {
                let m = *shape.last().unwrap();
                let n: usize = shape.iter().product();
                let x = (randn(6, &shape, dtype) * 2.0).unwrap();
                let bias = randn(7, &[m], dtype);
                let keep = drop.then(|| keep_mask(8, n));
                let k2 = keep.clone();
                let shape2 = shape.clone();
                compare(
                    &[x, bias],
                    |t| bias_act(&t[0], &t[1], gelu, k2.clone(), 1.0 / 0.7).unwrap(),
                    |t| {
                        let z = t[0].broadcast_add(&t[1]).unwrap();
                        let y = if gelu {
                            crate::models::cjepa::gelu(&z).unwrap()
                        } else {
                            z
                        };
                        match &keep {
                            Some(k) => {
                                let m =
                                    Tensor::from_vec(k.clone(), shape2.as_slice(), &Device::Cpu)
                                        .unwrap()
                                        .to_dtype(dtype)
                                        .unwrap()
                                        .affine(1.0 / 0.7, 0.0)
                                        .unwrap();
                                (y * m).unwrap()
                            }
                            None => y,
                        }
                    },
                    tol,
                    &format!("bias act {dtype:?} {shape:?} gelu {gelu} dropout {drop}"),
                );
            }
        }
    }

    #[test]
    fn row_reductions_do_not_depend_on_the_thread_count() {
        let x = randn(9, &[300, 128], DType::F32);
        let w = randn(10, &[128], DType::F32);
        let b = randn(11, &[128], DType::F32);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (xv, wv, bv) = (
                    Var::from_tensor(&x).unwrap(),
                    Var::from_tensor(&w).unwrap(),
                    Var::from_tensor(&b).unwrap(),
                );
                let y = layer_norm(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-5).unwrap();
                let y = bias_act(&y, bv.as_tensor(), true, None, 1.0).unwrap();
                let g = y.sum_all().unwrap().backward().unwrap();
                [&wv, &bv]
                    .iter()
                    .map(|v| g.get(v).unwrap().to_vec1::<f32>().unwrap())
                    .collect::<Vec<_>>()
            })
        };
        assert_eq!(run(1), run(3));
    }
}
