//! LayerNorm rows and bias + activation + dropout rows, forward and backward (f32 and f64).

use super::{dot, sum, Act, Real};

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
pub(super) fn ln_fwd_rows<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], eps: T) {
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
pub(super) fn ln_bwd_rows<T: Real>(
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
pub(super) fn bias_act_fwd_rows<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    y: &mut [T],
    act: Act,
    ds: T,
) {
    let m = bias.len();
    for (r, (x, y)) in x.chunks_exact(m).zip(y.chunks_exact_mut(m)).enumerate() {
        match act {
            Act::Gelu => {
                for ((y, &x), &b) in y.iter_mut().zip(x).zip(bias) {
                    *y = gelu_k(x + b);
                }
            }
            Act::Relu => {
                for ((y, &x), &b) in y.iter_mut().zip(x).zip(bias) {
                    let z = x + b;
                    *y = if z > T::ZERO { z } else { T::ZERO };
                }
            }
            Act::Identity => {
                for ((y, &x), &b) in y.iter_mut().zip(x).zip(bias) {
                    *y = x + b;
                }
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
pub(super) fn bias_act_bwd_rows<T: Real>(
    x: &[T],
    bias: &[T],
    keep: Option<&[u8]>,
    g: &[T],
    dx: &mut [T],
    db: &mut [T],
    act: Act,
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
        match act {
            Act::Gelu => {
                for ((d, &x), &b) in dx.iter_mut().zip(x).zip(bias) {
                    *d *= gelu_grad_k(x + b);
                }
            }
            // torch's threshold_backward: the gradient passes where the output is > 0
            Act::Relu => {
                for ((d, &x), &b) in dx.iter_mut().zip(x).zip(bias) {
                    if x + b <= T::ZERO {
                        *d = T::ZERO;
                    }
                }
            }
            Act::Identity => {}
        }
        for (db, &d) in db.iter_mut().zip(dx.iter()) {
            *db += d;
        }
    }
}
