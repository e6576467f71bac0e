//! Each training op, forward and backward, against the composition of candle ops it replaces.

use super::*;
use candle_core::Var;

fn randn(seed: u64, shape: &[usize], dtype: DType) -> Tensor {
    crate::util::seeded_normal(seed, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// `bias_act_with` with the exact GELU (`gelu`) or the identity.
fn bias_act(
    x: &Tensor,
    bias: &Tensor,
    gelu: bool,
    keep: Option<Vec<u8>>,
    scale: f64,
) -> Result<Tensor> {
    let act = if gelu { Act::Gelu } else { Act::Identity };
    bias_act_with(x, bias, act, keep, scale)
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
    let mut att = candle_nn::ops::softmax(&q.matmul(&split(1).t().unwrap()).unwrap(), 3).unwrap();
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

/// With a key-padding mask: the fused op against the composition with −inf logits, forward and
/// backward (the ignored keys' rows of qkv get exactly zero gradient), with and without dropout.
#[test]
fn fused_masked_attention_matches_the_composition() {
    for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-5)] {
        for (b, l, heads, hd, drop) in [(2, 30, 8, 18, true), (3, 9, 2, 5, false)] {
            let qkv = randn(12, &[b, l, 3 * heads * hd], dtype);
            let scale = 1.0 / (hd as f64).sqrt();
            let keep = drop.then(|| keep_mask(13, b * heads * l * l));
            // sample i ignores its last 2i + 1 keys
            let kk: Vec<u8> = (0..b * l)
                .map(|i| ((i % l) + 2 * (i / l) + 1 < l) as u8)
                .collect();
            let (k2, kk2) = (keep.clone(), kk.clone());
            compare(
                std::slice::from_ref(&qkv),
                |t| {
                    attention_masked(
                        &t[0],
                        heads,
                        scale,
                        k2.clone(),
                        1.0 / 0.7,
                        Some(kk2.clone()),
                    )
                    .unwrap()
                },
                |t| {
                    masked_attention_reference(&t[0], heads, scale, keep.as_deref(), 1.0 / 0.7, &kk)
                },
                tol,
                &format!("masked attention {dtype:?} b{b} l{l} h{heads}x{hd} dropout {drop}"),
            );
            let v = Var::from_tensor(&qkv).unwrap();
            let y = attention_masked(
                v.as_tensor(),
                heads,
                scale,
                keep.clone(),
                1.0 / 0.7,
                Some(kk.clone()),
            )
            .unwrap();
            let g = (&y * randn(14, y.dims(), dtype))
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g = g.get(&v).unwrap().to_dtype(DType::F64).unwrap();
            let d = heads * hd;
            for (i, &k) in kk.iter().enumerate() {
                let row = g.get(i / l).unwrap().get(i % l).unwrap();
                let kv = row
                    .narrow(0, d, 2 * d)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max(0)
                    .unwrap();
                let kv = kv.to_scalar::<f64>().unwrap();
                if k == 0 {
                    assert_eq!(kv, 0.0, "ignored key {i} got a gradient");
                }
            }
        }
    }
    let x = Tensor::zeros((1, 2, 6), DType::F32, &Device::Cpu).unwrap();
    let e = attention_masked(&x, 1, 1.0, None, 1.0, Some(vec![0, 0])).unwrap_err();
    assert!(e.to_string().contains("ignores every key"), "{e}");
}

fn masked_attention_reference(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    keep: Option<&[u8]>,
    ds: f64,
    key_keep: &[u8],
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
    let bias =
        crate::models::ops::key_padding_bias(key_keep, (b, l), qkv.dtype(), &Device::Cpu).unwrap();
    let logits = q
        .matmul(&split(1).t().unwrap())
        .unwrap()
        .broadcast_add(&bias)
        .unwrap();
    let mut att = candle_nn::ops::softmax(&logits, 3).unwrap();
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

#[test]
fn fused_bias_relu_dropout_matches_the_composition() {
    for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-6)] {
        for (shape, drop) in [(vec![2, 70, 96], true), (vec![130, 7], false)] {
            let m = *shape.last().unwrap();
            let n: usize = shape.iter().product();
            let x = (randn(15, &shape, dtype) * 2.0).unwrap();
            let bias = randn(16, &[m], dtype);
            let keep = drop.then(|| keep_mask(17, n));
            let k2 = keep.clone();
            let shape2 = shape.clone();
            compare(
                &[x, bias],
                |t| bias_act_with(&t[0], &t[1], Act::Relu, k2.clone(), 1.0 / 0.7).unwrap(),
                |t| {
                    let y = t[0].broadcast_add(&t[1]).unwrap().relu().unwrap();
                    match &keep {
                        Some(k) => {
                            let m = Tensor::from_vec(k.clone(), shape2.as_slice(), &Device::Cpu)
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
                &format!("bias relu {dtype:?} {shape:?} dropout {drop}"),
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
                            let m = Tensor::from_vec(k.clone(), shape2.as_slice(), &Device::Cpu)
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

/// bf16 rounding of every element (candle's conversion; ties to even like the kernels' for
/// normal values), in f64 so that the reference products below are exact.
fn round_bf16_f64(t: &Tensor) -> Tensor {
    t.to_dtype(DType::BF16)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
}

/// With our kernels: the forward and both gradients are the exact products of bf16-rounded
/// operands summed in f32. Off them (`LJEPA_KERNELS=candle`, a GPU's route): candle's bf16
/// matmul, whose outputs (and so the gradients it passes back) are rounded to bf16 — every value
/// a bf16 value, within bf16's rounding of those exact sums.
#[test]
fn mixed_precision_matmul_and_its_backward_multiply_bf16_operands() {
    let on_kernels = kernels_run_on(&Device::Cpu);
    // shapes past the kernels' tiles and tails: 70 rows (2 AMX row blocks + a tail), K 45, N 37
    let (m, k, n) = (70, 45, 37);
    let x = Var::from_tensor(&randn(1, &[2, m / 2, k], DType::F32)).unwrap();
    let w = Var::from_tensor(&randn(2, &[n, k], DType::F32)).unwrap();
    let g = randn(3, &[2, m / 2, n], DType::F32);
    let y = matmul_wt_bf16(x.as_tensor(), w.as_tensor()).unwrap();
    assert_eq!(y.dims(), &[2, m / 2, n]);
    let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
    let (dx, dw) = (grads.get(&x).unwrap(), grads.get(&w).unwrap());
    // references: the rounded operands multiplied exactly (f64), and the same unrounded
    let (xr, wr, gr) = (
        round_bf16_f64(&x.flatten_to(1).unwrap()),
        round_bf16_f64(w.as_tensor()),
        round_bf16_f64(&g.flatten_to(1).unwrap()),
    );
    let y_ref = xr.matmul(&wr.t().unwrap()).unwrap();
    let dx_ref = gr.matmul(&wr).unwrap();
    let dw_ref = gr.t().unwrap().matmul(&xr).unwrap();
    let f64_of = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
    for (got, want, what) in [
        (y.flatten_to(1).unwrap(), y_ref, "forward"),
        (dx.flatten_to(1).unwrap(), dx_ref, "dx"),
        (dw.clone(), dw_ref, "dW"),
    ] {
        let e = rel(&f64_of(&got), &want);
        if on_kernels {
            // f32 sums of exact products: relative error at the f32 level, far below bf16's 2^-9
            assert!(
                e < 1e-6,
                "{what}: relative error {e:e} to the exact sum of rounded products"
            );
        } else {
            let rounded = crate::models::ops::bf16_rounded(&got).unwrap();
            let off = (&got - &rounded).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(
                off.to_scalar::<f32>().unwrap(),
                0.0,
                "{what}: not bf16 values"
            );
            assert!(
                e < 4e-3,
                "{what}: relative error {e:e} to the exact sum of rounded products"
            );
        }
    }
    // and the rounding is real: the unrounded f32 product is bf16's distance away
    let exact = f64_of(&x.flatten_to(1).unwrap())
        .matmul(&f64_of(w.as_tensor()).t().unwrap())
        .unwrap();
    let e = rel(&f64_of(&y.flatten_to(1).unwrap()), &exact);
    assert!(
        e > 1e-4 && e < 1e-2,
        "rounded inputs should differ from f32's by ~2^-9: {e:e}"
    );
}
