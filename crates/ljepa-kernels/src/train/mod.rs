//! The training kernels, **forward and backward**, of the predictor's fine-tuning: the slice
//! loops behind the main crate's training custom ops (`models::ops::train`).
//!
//! The differentiable predictor built from candle's primitive ops spends most of a training step
//! outside GEMM (`perf` on a batch-16 v6e step: element-wise binary ops 19 %, strided copies and
//! reductions 9 %, zero-filled gradient buffers 4 %, scalar `expf`/`erff` 7 %, page faults; GEMM
//! 13 %): every op of the composition is a graph node with a fresh output, a zero-initialised
//! gradient and its own backward sweep. Three groups of ops carry almost all of it, and each
//! becomes one custom op whose backward is one more fused kernel:
//!
//! * attention ([`attention_forward`], [`attention_backward`]): packed qkv [B,L,3D] → merged heads [B,L,D], softmax and attention dropout
//!   inside. The backward recomputes the probabilities (L = 72 at full size: cheaper than
//!   keeping [B,H,L,L] alive) and uses δᵢ = dOᵢ·Oᵢ for the softmax's row term (FlashAttention's
//!   identity, which holds with dropout because O is the output after it).
//! * LayerNorm ([`layer_norm_forward`], [`layer_norm_backward`]): LayerNorm over the last axis with weight and bias (candle's fused LN has no
//!   backward at all; `layer_norm_slow` is seven ops).
//! * bias + activation + dropout ([`bias_act_forward`], [`bias_act_backward`]): `act(x + bias) · keep/(1−p)` for an `nn.Linear` whose matmul ran as one 2-D GEMM:
//!   the bias add, the activation (identity, exact GELU or ReLU: [`Act`]) and the dropout that
//!   follows it in one sweep.
//!
//! The kernels are generic over f32 (what runs) and f64 (the dtype of the parity tests against
//! PyTorch, which hold these backwards to ~1e-11). Reductions over rows (the bias and LN
//! parameter gradients) run over fixed 64-row chunks whose partial sums are added in order, so
//! the result does not depend on the thread count: resumed runs stay bit-exact. Every kernel is
//! also compiled with AVX-512 / AVX2 and picked at run time (see `cpu::simd_dispatch`).

use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub};

use rayon::prelude::*;

use crate::cpu::simd_dispatch;
use crate::math::{erf_f32, exp_f32};

mod attention;
mod norm_act;

use attention::{attention_bwd_sample, attention_fwd_sample};
use norm_act::{bias_act_bwd_rows, bias_act_fwd_rows, ln_bwd_rows, ln_fwd_rows};

/// Rows per chunk of the deterministic row reductions.
pub const ROW_CHUNK: usize = 64;

/// The activation of [`bias_act_forward`]: the identity (a plain `nn.Linear`), the exact (erf)
/// GELU (the predictor's FFN) or ReLU (the ALOE head's FFN and answer MLPs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// No activation: a plain `nn.Linear`'s bias add.
    Identity,
    /// The exact (erf) GELU, as torch's default `nn.GELU`.
    Gelu,
    /// max(x, 0).
    Relu,
}

// ------------------------------------------------------------------------------------------------
// The element type

/// f32 and f64: the arithmetic the kernels need, and the kernels themselves compiled per type
/// (each through `simd_dispatch`).
pub trait Real:
    Copy
    + Send
    + Sync
    + 'static
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + MulAssign
    + DivAssign
{
    /// 0 in this type.
    const ZERO: Self;
    /// 1 in this type.
    const ONE: Self;
    /// −∞ in this type (the masked keys' logit).
    const NEG_INF: Self;
    /// `v` rounded to this type (`as`).
    fn from_f64(v: f64) -> Self;
    /// eˣ (f32: the kernels' own vectorisable exp; f64: `f64::exp`).
    fn exp_k(self) -> Self;
    /// The error function (f32: the kernels' own; f64: libm's, which candle's f64 `erf` uses too).
    fn erf_k(self) -> Self;
    /// √x.
    fn sqrt_k(self) -> Self;

    /// One sample of [`attention_forward`]: packed qkv [L, 3D] in, merged heads [L, D] into `o`.
    #[allow(clippy::too_many_arguments)]
    fn attention_fwd(
        x: &[Self],
        keep: Option<&[u8]>,
        key_keep: Option<&[u8]>,
        o: &mut [Self],
        l: usize,
        heads: usize,
        scale: Self,
        ds: Self,
    );
    /// One sample of [`attention_backward`]: the gradient [L, 3D] of its packed qkv into `dx`.
    #[allow(clippy::too_many_arguments)]
    fn attention_bwd(
        x: &[Self],
        out: &[Self],
        g: &[Self],
        keep: Option<&[u8]>,
        key_keep: Option<&[u8]>,
        dx: &mut [Self],
        l: usize,
        heads: usize,
        scale: Self,
        ds: Self,
    );
    /// One chunk of rows of [`layer_norm_forward`] into `y`.
    fn ln_fwd(x: &[Self], w: &[Self], b: &[Self], y: &mut [Self], eps: Self);
    /// One chunk of rows of [`layer_norm_backward`]: dx into `dx`, the chunk's dw and db into
    /// `dw`, `db`.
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
    /// One chunk of rows of [`bias_act_forward`] into `y`.
    fn bias_act_fwd(
        x: &[Self],
        bias: &[Self],
        keep: Option<&[u8]>,
        y: &mut [Self],
        act: Act,
        ds: Self,
    );
    /// One chunk of rows of [`bias_act_backward`]: dx into `dx`, the chunk's dbias into `db`.
    #[allow(clippy::too_many_arguments)]
    fn bias_act_bwd(
        x: &[Self],
        bias: &[Self],
        keep: Option<&[u8]>,
        g: &[Self],
        dx: &mut [Self],
        db: &mut [Self],
        act: Act,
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
            fn from_f64(v: f64) -> Self {
                v as $t
            }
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
                key_keep: Option<&[u8]>,
                o: &mut [$t],
                l: usize,
                heads: usize,
                scale: $t,
                ds: $t,
            ) {
                simd_dispatch!(k => attention_fwd_sample::<$t>(x: &[$t], keep: Option<&[u8]>, key_keep: Option<&[u8]>, o: &mut [$t], l: usize, heads: usize, scale: $t, ds: $t));
                k(x, keep, key_keep, o, l, heads, scale, ds)
            }
            fn attention_bwd(
                x: &[$t],
                out: &[$t],
                g: &[$t],
                keep: Option<&[u8]>,
                key_keep: Option<&[u8]>,
                dx: &mut [$t],
                l: usize,
                heads: usize,
                scale: $t,
                ds: $t,
            ) {
                simd_dispatch!(k => attention_bwd_sample::<$t>(x: &[$t], out: &[$t], g: &[$t], keep: Option<&[u8]>, key_keep: Option<&[u8]>, dx: &mut [$t], l: usize, heads: usize, scale: $t, ds: $t));
                k(x, out, g, keep, key_keep, dx, l, heads, scale, ds)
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
                act: Act,
                ds: $t,
            ) {
                simd_dispatch!(k => bias_act_fwd_rows::<$t>(x: &[$t], bias: &[$t], keep: Option<&[u8]>, y: &mut [$t], act: Act, ds: $t));
                k(x, bias, keep, y, act, ds)
            }
            fn bias_act_bwd(
                x: &[$t],
                bias: &[$t],
                keep: Option<&[u8]>,
                g: &[$t],
                dx: &mut [$t],
                db: &mut [$t],
                act: Act,
                ds: $t,
            ) {
                simd_dispatch!(k => bias_act_bwd_rows::<$t>(x: &[$t], bias: &[$t], keep: Option<&[u8]>, g: &[$t], dx: &mut [$t], db: &mut [$t], act: Act, ds: $t));
                k(x, bias, keep, g, dx, db, act, ds)
            }
        }
    };
}

impl_real!(f32, exp_f32, erf_f32);
impl_real!(
    f64,
    f64::exp,
    libm::erf // what candle's f64 `erf` op uses (candle_core::cpu::erf::erf_f64)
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

// ------------------------------------------------------------------------------------------------
// Drivers: the parallel split over samples or fixed row chunks

/// Attention forward over a packed `qkv` [B, L, 3D] (dims `(B, L, D)`): softmax(q·scale·kᵀ),
/// dropout with the keep masks [B, H, L, L] scaled by `drop_scale`, ·v, heads merged to
/// [B, L, D] (returned). `key_keep` [B, L] is the key-padding mask (0 = the key is ignored by
/// every query of its sample); each sample needs at least one key kept. One task per sample.
#[allow(clippy::too_many_arguments)]
pub fn attention_forward<T: Real>(
    x: &[T],
    keep: Option<&[u8]>,
    key_keep: Option<&[u8]>,
    (b, l, d): (usize, usize, usize),
    heads: usize,
    scale: f64,
    drop_scale: f64,
) -> Vec<T> {
    let hll = heads * l * l;
    let mut out = vec![T::ZERO; b * l * d];
    let (scale, ds) = (T::from_f64(scale), T::from_f64(drop_scale));
    out.par_chunks_mut(l * d)
        .zip(x.par_chunks(l * 3 * d))
        .enumerate()
        .for_each(|(bi, (o, x))| {
            let keep = keep.map(|k| &k[bi * hll..(bi + 1) * hll]);
            let key_keep = key_keep.map(|k| &k[bi * l..(bi + 1) * l]);
            T::attention_fwd(x, keep, key_keep, o, l, heads, scale, ds)
        });
    out
}

/// The gradient with respect to the packed qkv [B, L, 3D] of [`attention_forward`], from its
/// input `x`, its output `out` and the output gradient `g` (both [B, L, D]), with the same
/// dropout and key-padding masks.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward<T: Real>(
    x: &[T],
    out: &[T],
    g: &[T],
    keep: Option<&[u8]>,
    key_keep: Option<&[u8]>,
    (b, l, d): (usize, usize, usize),
    heads: usize,
    scale: f64,
    drop_scale: f64,
) -> Vec<T> {
    let hll = heads * l * l;
    let (scale, ds) = (T::from_f64(scale), T::from_f64(drop_scale));
    let mut dx = vec![T::ZERO; b * l * 3 * d];
    dx.par_chunks_mut(l * 3 * d)
        .zip(x.par_chunks(l * 3 * d))
        .zip(out.par_chunks(l * d).zip(g.par_chunks(l * d)))
        .enumerate()
        .for_each(|(bi, ((dx, x), (o, g)))| {
            let keep = keep.map(|k| &k[bi * hll..(bi + 1) * hll]);
            let key_keep = key_keep.map(|k| &k[bi * l..(bi + 1) * l]);
            T::attention_bwd(x, o, g, keep, key_keep, dx, l, heads, scale, ds)
        });
    dx
}

/// LayerNorm over rows of `w.len()` values (biased variance, eps inside the root), in tasks of
/// [`ROW_CHUNK`] rows.
pub fn layer_norm_forward<T: Real>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let d = w.len();
    let mut y = vec![T::ZERO; x.len()];
    let eps = T::from_f64(eps);
    y.par_chunks_mut(ROW_CHUNK * d)
        .zip(x.par_chunks(ROW_CHUNK * d))
        .for_each(|(y, x)| T::ln_fwd(x, w, b, y, eps));
    y
}

/// (dx, dw, db) of [`layer_norm_forward`] from the output gradient `g`; dw and db are summed
/// per chunk of [`ROW_CHUNK`] rows and the chunks added in order.
pub fn layer_norm_backward<T: Real>(
    x: &[T],
    w: &[T],
    g: &[T],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let d = w.len();
    let eps = T::from_f64(eps);
    let mut dx = vec![T::ZERO; x.len()];
    let partial: Vec<(Vec<T>, Vec<T>)> = dx
        .par_chunks_mut(ROW_CHUNK * d)
        .zip(x.par_chunks(ROW_CHUNK * d))
        .zip(g.par_chunks(ROW_CHUNK * d))
        .map(|((dx, x), g)| {
            let (mut dw, mut db) = (vec![T::ZERO; d], vec![T::ZERO; d]);
            T::ln_bwd(x, w, g, dx, &mut dw, &mut db, eps);
            (dw, db)
        })
        .collect();
    let (pw, pb): (Vec<Vec<T>>, Vec<Vec<T>>) = partial.into_iter().unzip();
    (dx, sum_in_order(pw, d), sum_in_order(pb, d))
}

/// `act(x + bias)` over rows of `bias.len()` values, then dropout with one keep value per
/// element scaled by `drop_scale`.
pub fn bias_act_forward<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    act: Act,
    drop_scale: f64,
) -> Vec<T> {
    let m = bias.len();
    let mut y = vec![T::ZERO; x.len()];
    let ds = T::from_f64(drop_scale);
    let c = ROW_CHUNK * m;
    y.par_chunks_mut(c)
        .zip(x.par_chunks(c))
        .enumerate()
        .for_each(|(ci, (y, x))| {
            let keep = keep.map(|k| &k[ci * c..ci * c + x.len()]);
            T::bias_act_fwd(x, bias, keep, y, act, ds)
        });
    y
}

/// (dx, dbias) of [`bias_act_forward`] from the output gradient `g`; dbias is summed per chunk
/// of [`ROW_CHUNK`] rows and the chunks added in order.
pub fn bias_act_backward<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    g: &[T],
    act: Act,
    drop_scale: f64,
) -> (Vec<T>, Vec<T>) {
    let m = bias.len();
    let ds = T::from_f64(drop_scale);
    let c = ROW_CHUNK * m;
    let mut dx = vec![T::ZERO; x.len()];
    let partial: Vec<Vec<T>> = dx
        .par_chunks_mut(c)
        .zip(x.par_chunks(c))
        .zip(g.par_chunks(c))
        .enumerate()
        .map(|(ci, ((dx, x), g))| {
            let keep = keep.map(|k| &k[ci * c..ci * c + x.len()]);
            let mut db = vec![T::ZERO; m];
            T::bias_act_bwd(x, bias, keep, g, dx, &mut db, act, ds);
            db
        })
        .collect();
    (dx, sum_in_order(partial, m))
}
