//! The inference ops against candle's own ops.

use super::use_small_gemm;
use super::*;
use candle_core::{DType, Tensor};
use candle_nn::Module;

#[test]
fn fused_gelu_matches_candle() {
    let x = Tensor::arange(-3000f32, 3000f32, &candle_core::Device::Cpu)
        .unwrap()
        .affine(2e-3, 0.0)
        .unwrap();
    let a = gelu_erf_inference(&x).unwrap();
    let b = x.gelu_erf().unwrap();
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d < 1e-6, "{d}");
}

fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn fused_bias_gelu_matches_candle() {
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(3, &[5, 7, 96], &dev).unwrap();
    let bias = crate::util::seeded_normal(4, &[96], &dev).unwrap();
    let a = bias_gelu_erf_inference(&x, &bias).unwrap();
    let b = x.broadcast_add(&bias).unwrap().gelu_erf().unwrap();
    assert_eq!(a.dims(), b.dims());
    assert!(max_abs(&a, &b) < 2e-6);
}

/// Head widths of the predictor (8), DINOv2-S (64) and an odd one; batch 1 and several.
#[test]
fn fused_attention_matches_candle_composition() {
    let dev = candle_core::Device::Cpu;
    for (b, l, heads, hd) in [
        (3, 72, 16, 8),
        (1, 197, 6, 64),
        (2, 5, 3, 5),
        (2, 33, 2, 16),
        (1, 7, 4, 8),
    ] {
        let qkv = crate::util::seeded_normal(5, &[b, l, 3 * heads * hd], &dev).unwrap();
        let scale = 1.0 / (hd as f64).sqrt();
        let a = packed_attention_inference(&qkv, heads, scale).unwrap();
        let r = packed_attention_reference(&qkv, heads, scale).unwrap();
        assert_eq!(a.dims(), [b, l, heads * hd]);
        let d = max_abs(&a, &r);
        assert!(d < 2e-5, "b {b} l {l} heads {heads} hd {hd}: {d}");
    }
}

/// A key mask of [b, l] values: sample i ignores its last i + 1 keys (at least one key kept).
fn key_mask(b: usize, l: usize) -> Vec<u8> {
    (0..b * l)
        .map(|i| ((i % l) + (i / l) + 1 < l) as u8)
        .collect()
}

/// The masked kernel against candle's composition with −inf logits (the ALOE head's 18-wide
/// heads among others); ignored keys take no part even when their values are huge.
#[test]
fn masked_attention_matches_candle_composition() {
    let dev = candle_core::Device::Cpu;
    for (b, l, heads, hd) in [(3, 40, 8, 18), (2, 5, 3, 5), (1, 9, 2, 16)] {
        let mut v = crate::util::seeded_normal(6, &[b, l, 3 * heads * hd], &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let keep = key_mask(b, l);
        // the ignored keys' k and v rows: huge, so that any leak shows
        let d3 = 3 * heads * hd;
        for (i, &k) in keep.iter().enumerate() {
            if k == 0 {
                v[i * d3 + heads * hd..(i + 1) * d3]
                    .iter_mut()
                    .for_each(|x| *x = 1e4);
            }
        }
        let qkv = Tensor::from_vec(v, (b, l, d3), &dev).unwrap();
        let scale = 1.0 / (hd as f64).sqrt();
        let a = packed_attention_masked_inference(&qkv, heads, scale, &keep).unwrap();
        let r = packed_attention_masked_reference(&qkv, heads, scale, &keep).unwrap();
        assert_eq!(a.dims(), [b, l, heads * hd]);
        let d = max_abs(&a, &r);
        assert!(d < 2e-5, "b {b} l {l} heads {heads} hd {hd}: {d}");
        // all keys kept = the unmasked kernel
        let all = vec![1u8; b * l];
        let a = packed_attention_masked_inference(&qkv, heads, scale, &all).unwrap();
        let u = packed_attention_inference(&qkv, heads, scale).unwrap();
        assert!(max_abs(&a, &u) < 2e-5);
    }
    let qkv = Tensor::zeros((1, 3, 6), DType::F32, &dev).unwrap();
    let e = packed_attention_masked_inference(&qkv, 1, 1.0, &[0, 0, 0]).unwrap_err();
    assert!(e.to_string().contains("ignores every key"), "{e}");
    let e = packed_attention_masked_inference(&qkv, 1, 1.0, &[1, 1]).unwrap_err();
    assert!(e.to_string().contains("key mask of 2 values"), "{e}");
}

/// A sample's masked attention is the same alone, in a batch, and on any number of threads.
#[test]
fn masked_attention_does_not_depend_on_batch_or_threads() {
    let dev = candle_core::Device::Cpu;
    let (b, l, heads, hd) = (5, 30, 8, 18);
    let qkv = crate::util::seeded_normal(7, &[b, l, 3 * heads * hd], &dev).unwrap();
    let keep = key_mask(b, l);
    let run = |threads: usize, x: &Tensor, k: &[u8]| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| packed_attention_masked_inference(x, heads, 0.3, k).unwrap())
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let all = run(2, &qkv, &keep);
    assert_eq!(all, run(1, &qkv, &keep));
    assert_eq!(all, run(3, &qkv, &keep));
    let n = l * heads * hd;
    for i in 0..b {
        let one = run(2, &qkv.narrow(0, i, 1).unwrap(), &keep[i * l..(i + 1) * l]);
        assert_eq!(one, all[i * n..(i + 1) * n], "sample {i}");
    }
}

/// The ReLU epilogue equals the bias add followed by candle's ReLU, bit for bit.
#[test]
fn relu_epilogue_is_bias_then_relu() {
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(8, &[3, 11, 40], &dev).unwrap();
    let w = crate::util::seeded_normal(9, &[24, 40], &dev).unwrap();
    let b = crate::util::seeded_normal(10, &[24], &dev).unwrap();
    let lin = candle_nn::Linear::new(w, Some(b.clone()));
    let got = packed_linear_inference(&x, &lin, None, After::Relu).unwrap();
    let plain = packed_linear_inference(
        &x,
        &candle_nn::Linear::new(lin.weight().clone(), None),
        None,
        After::Nothing,
    )
    .unwrap();
    let want = plain.broadcast_add(&b).unwrap().relu().unwrap();
    assert_eq!(max_abs(&got, &want), 0.0);
    let min = got
        .flatten_all()
        .unwrap()
        .min(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(min, 0.0, "ReLU clips at 0");
}

#[test]
fn fused_softmax_matches_candle() {
    let dev = candle_core::Device::Cpu;
    for shape in [vec![2, 6, 197, 197], vec![3, 5], vec![4, 1]] {
        let x = (crate::util::seeded_normal(8, &shape, &dev).unwrap() * 4.0).unwrap();
        let a = softmax_last_dim_inference(&x).unwrap();
        let b = candle_nn::ops::softmax_last_dim(&x).unwrap();
        assert!(max_abs(&a, &b) < 1e-6, "{shape:?}");
    }
}

#[test]
fn fused_bias_residual_matches_candle() {
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(9, &[3, 7, 40], &dev).unwrap();
    let y = crate::util::seeded_normal(10, &[3, 7, 40], &dev).unwrap();
    let b = crate::util::seeded_normal(11, &[40], &dev).unwrap();
    let a = add_bias_residual_inference(&x, &y, &b).unwrap();
    let r = (&x + y.broadcast_add(&b).unwrap()).unwrap();
    assert_eq!(max_abs(&a, &r), 0.0);
}

#[test]
fn fused_head_split_matches_candle() {
    let dev = candle_core::Device::Cpu;
    let (m, n, h, hd) = (2, 9, 3, 4);
    let y = crate::util::seeded_normal(12, &[m, n, 3 * h * hd], &dev).unwrap();
    let b = crate::util::seeded_normal(13, &[3 * h * hd], &dev).unwrap();
    let got = split_heads_bias_inference(&y, &b, h).unwrap();
    let r = y
        .broadcast_add(&b)
        .unwrap()
        .reshape((m, n, 3, h, hd))
        .unwrap()
        .permute((2, 0, 3, 1, 4))
        .unwrap();
    for (i, g) in got.iter().enumerate() {
        assert!(g.is_contiguous());
        assert_eq!(max_abs(g, &r.get(i).unwrap().contiguous().unwrap()), 0.0);
    }
}

#[test]
fn matmul_wt_is_a_bias_free_linear() {
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(6, &[2, 3, 16], &dev).unwrap();
    let w = crate::util::seeded_normal(7, &[24, 16], &dev).unwrap();
    let a = matmul_wt(&x, &w).unwrap();
    let c = matmul_wt_inference(&x, &w).unwrap();
    let b = candle_nn::Linear::new(w, None).forward(&x).unwrap();
    // outputs of magnitude up to ~10: a few f32 ulps between two summation orders (FMA chains
    // against candle's gemm), relative to the largest output
    let scale = 1.0
        + b.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
    assert!(max_abs(&a, &b) < 1e-6 * scale);
    assert_eq!(c.dims(), b.dims());
    assert!(max_abs(&c, &b) < 1e-6 * scale);
}

#[test]
fn packed_weights_are_kept_only_for_weights_that_cannot_change() {
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(8, &[2, 9, 40], &dev).unwrap();
    let w = crate::util::seeded_normal(9, &[70, 40], &dev).unwrap();
    let w2 = crate::util::seeded_normal(10, &[70, 40], &dev).unwrap();
    let b = crate::util::seeded_normal(11, &[70], &dev).unwrap();
    let reference = |w: &Tensor| {
        candle_nn::Linear::new(w.clone(), Some(b.clone()))
            .forward(&x)
            .unwrap()
    };
    let run = |lin: &candle_nn::Linear, pack: &WeightPack| {
        packed_linear_inference(&x, lin, Some(pack), After::Nothing).unwrap()
    };
    // a plain tensor: packed on the first call, the copy used on the next
    let pack = WeightPack::default();
    let lin = candle_nn::Linear::new(w.clone(), Some(b.clone()));
    assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
    assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
    let packed = format!("{pack:?}");
    if use_small_gemm() {
        assert_eq!(packed, "WeightPack(f32, packed)");
    }
    // the same pack given another weight does not serve the old copy
    let other = candle_nn::Linear::new(w2.clone(), Some(b.clone()));
    assert!(max_abs(&run(&other, &pack), &reference(&w2)) < 1e-5);
    // a Var (a model being fine-tuned) is never cached: an update shows at once
    let var = candle_core::Var::from_tensor(&w).unwrap();
    let pack = WeightPack::default();
    let lin = candle_nn::Linear::new(var.as_tensor().clone(), Some(b.clone()));
    assert!(max_abs(&run(&lin, &pack), &reference(&w)) < 1e-5);
    var.set(&w2).unwrap();
    assert!(max_abs(&run(&lin, &pack), &reference(&w2)) < 1e-5);
    assert_eq!(format!("{pack:?}"), "WeightPack(f32, not packed)");
}

/// The fused attention half of the predictor's block against the unfused ops (the
/// in-projection, the attention op, the out-projection with the residual) and candle's own
/// ops: within f32 rounding (the out-projection sums its two head groups apart), the same on
/// 1 and 3 threads, and a sample's result the same whatever batch it is in.
#[test]
fn fused_attention_block_matches_the_unfused_ops() {
    let dev = candle_core::Device::Cpu;
    let (l, d, heads) = (72, 128, 16);
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let lin = |seed: u64, n: usize| {
        let w = (crate::util::seeded_normal(seed, &[n, d], &dev).unwrap() * 0.1).unwrap();
        let b = crate::util::seeded_normal(seed + 1, &[n], &dev).unwrap();
        candle_nn::Linear::new(w, Some(b))
    };
    let (inp, outp) = (lin(20, 3 * d), lin(22, d));
    let packs = [WeightPack::default(), WeightPack::default()];
    for b in [1, 3, 8] {
        let x = crate::util::seeded_normal(30 + b as u64, &[b, l, d], &dev).unwrap();
        let qkv = packed_linear_inference(&x, &inp, None, After::Nothing).unwrap();
        let o = packed_attention_inference(&qkv, heads, scale).unwrap();
        let unfused = packed_linear_inference(&o, &outp, None, After::Residual(&x)).unwrap();
        let o = packed_attention_reference(&inp.forward(&x).unwrap(), heads, scale).unwrap();
        let candle = (&x + outp.forward(&o).unwrap()).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let [p0, p1] = &packs;
            pool.install(|| {
                residual_attention_inference(&x, &inp, &outp, heads, scale, [p0, p1]).unwrap()
            })
        };
        let fused = run(1);
        assert!(
            max_abs(&fused, &candle) < 2e-5,
            "b {b}: {}",
            max_abs(&fused, &candle)
        );
        assert!(max_abs(&fused, &unfused) < 1e-5, "b {b}");
        assert_eq!(max_abs(&fused, &run(3)), 0.0, "b {b}: thread count");
        // a sample's result does not depend on the batch it is in
        let first = x.narrow(0, 0, 1).unwrap();
        let [p0, p1] = &packs;
        let alone =
            residual_attention_inference(&first, &inp, &outp, heads, scale, [p0, p1]).unwrap();
        assert_eq!(
            max_abs(&fused.narrow(0, 0, 1).unwrap(), &alone),
            0.0,
            "b {b}: batch"
        );
    }
}

/// The fused MLP half against candle's LayerNorm, Linear and erf GELU.
#[test]
fn fused_mlp_block_matches_candle() {
    let dev = candle_core::Device::Cpu;
    let (d, hidden) = (64, 520);
    let x = crate::util::seeded_normal(40, &[3, 50, d], &dev).unwrap();
    let (nw, nb) = (
        crate::util::seeded_normal(41, &[d], &dev).unwrap(),
        crate::util::seeded_normal(42, &[d], &dev).unwrap(),
    );
    let lin = |seed: u64, n: usize, k: usize| {
        let w = (crate::util::seeded_normal(seed, &[n, k], &dev).unwrap() * 0.1).unwrap();
        let b = crate::util::seeded_normal(seed + 1, &[n], &dev).unwrap();
        candle_nn::Linear::new(w, Some(b))
    };
    let (fc1, fc2) = (lin(43, hidden, d), lin(45, d, hidden));
    let packs = [WeightPack::default(), WeightPack::default()];
    let norm = (&nw, &nb, 1e-5);
    let fused = residual_mlp_inference(&x, norm, &fc1, &fc2, [&packs[0], &packs[1]]).unwrap();
    let h = fc1
        .forward(&candle_nn::ops::layer_norm(&x, &nw, &nb, 1e-5).unwrap())
        .unwrap()
        .gelu_erf()
        .unwrap();
    let want = (&x + fc2.forward(&h).unwrap()).unwrap();
    assert!(max_abs(&fused, &want) < 2e-5, "{}", max_abs(&fused, &want));
}

/// softmax(r(q)·r(k)ᵀ)·r(v) per head through candle's ops, heads merged to [B, L, D], from a
/// packed projection without its bias: the attention the wide-head kernels compute, with `r`
/// applied to their product inputs (identity for f32, bf16 rounding for bf16).
fn attention_reference(
    y: &Tensor,
    bias: &Tensor,
    (b, l, heads, hd): (usize, usize, usize, usize),
    r: impl Fn(&Tensor) -> Tensor,
) -> Tensor {
    let t = y
        .broadcast_add(bias)
        .unwrap()
        .reshape((b, l, 3, heads, hd))
        .unwrap()
        .permute((2, 0, 3, 1, 4))
        .unwrap()
        .contiguous()
        .unwrap();
    let (q, k, v) = (t.get(0).unwrap(), t.get(1).unwrap(), t.get(2).unwrap());
    let logits = r(&q).matmul(&r(&k).t().unwrap()).unwrap();
    let att = candle_nn::ops::softmax_last_dim(&logits).unwrap();
    r(&att)
        .matmul(&r(&v))
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .reshape((b, l, heads * hd))
        .unwrap()
}

/// The wide-head attention (DINOv2's head width 64, and 80 for a partial panel of v)
/// against candle's ops, with sequence lengths off the 64-key panels.
#[test]
fn wide_head_attention_matches_candle() {
    let dev = candle_core::Device::Cpu;
    for &(b, l, heads, hd) in &[(2, 70, 3, 64), (1, 257, 6, 64), (3, 9, 2, 80)] {
        let d = heads * hd;
        let y = crate::util::seeded_normal(50 + l as u64, &[b, l, 3 * d], &dev).unwrap();
        let bias = crate::util::seeded_normal(51, &[3 * d], &dev).unwrap();
        let got = wide_head_attention_inference(&y, &bias, heads, Precision::F32).unwrap();
        let want = attention_reference(&y, &bias, (b, l, heads, hd), |t| t.clone());
        assert!(
            max_abs(&got, &want) < 2e-5,
            "{b}×{l}×{heads}×{hd}: {}",
            max_abs(&got, &want)
        );
    }
}

/// The bf16 wide-head attention (the bf16 kernel where this CPU has one, else the rounded
/// composition) against candle's ops on the same roundings: q, k, v and the probabilities to
/// bf16, products summed in f32. Sum order differs, and a probability within f32 noise of a
/// bf16 rounding boundary can round the other way (one bf16 step, 2⁻⁸ relative), so the bound is
/// a few such steps; the f32 attention must miss the same reference by more (the rounding is real).
#[test]
fn wide_head_attention_bf16_matches_rounded_candle() {
    let dev = candle_core::Device::Cpu;
    let r = |t: &Tensor| bf16_rounded(t).unwrap();
    for &(b, l, heads, hd) in &[(2, 70, 3, 64), (1, 197, 6, 64), (3, 9, 2, 80)] {
        let d = heads * hd;
        let y = crate::util::seeded_normal(60 + l as u64, &[b, l, 3 * d], &dev).unwrap();
        let bias = crate::util::seeded_normal(61, &[3 * d], &dev).unwrap();
        let got = wide_head_attention_inference(&y, &bias, heads, Precision::Bf16).unwrap();
        let f32 = wide_head_attention_inference(&y, &bias, heads, Precision::F32).unwrap();
        let want = attention_reference(&y, &bias, (b, l, heads, hd), r);
        let (err, err_f32) = (max_abs(&got, &want), max_abs(&f32, &want));
        assert!(err < 5e-4, "{b}×{l}×{heads}×{hd}: bf16 kernel off by {err}");
        assert!(
            err_f32 > 20.0 * err,
            "{b}×{l}×{heads}×{hd}: f32 {err_f32} vs bf16 {err}"
        );
    }
}

/// The fixed-shape blocks of the GPU's route: the same product as one candle matmul (to f32
/// rounding: the `gemm` crate's blocking differs between one call and 512-row ones), the shape
/// of an empty input kept, and a row's or a sample's result bit-equal wherever it sits and
/// however many go in together — the property they exist for; gradients pass through them.
#[test]
fn fixed_shape_blocks_are_the_product_and_do_not_depend_on_the_batch() {
    use super::fixed_shape::{in_blocks, BATCH_BLOCK, ROW_BLOCK};
    let dev = candle_core::Device::Cpu;
    let x = crate::util::seeded_normal(70, &[2 * ROW_BLOCK + 37, 48], &dev).unwrap();
    let w = crate::util::seeded_normal(71, &[40, 48], &dev).unwrap();
    let all = in_blocks(&x, &w.t().unwrap()).unwrap();
    let plain = x.matmul(&w.t().unwrap()).unwrap();
    assert_eq!(all.dims(), plain.dims());
    assert!(max_abs(&all, &plain) < 1e-5, "{}", max_abs(&all, &plain));
    for (first, count) in [(0, 1), (3, 45), (ROW_BLOCK - 2, 5), (2 * ROW_BLOCK, 37)] {
        let part = in_blocks(&x.narrow(0, first, count).unwrap(), &w.t().unwrap()).unwrap();
        let within = all.narrow(0, first, count).unwrap();
        assert_eq!(max_abs(&part, &within), 0.0, "rows {first}..+{count}");
    }
    let empty = in_blocks(&x.narrow(0, 0, 0).unwrap(), &w.t().unwrap()).unwrap();
    assert_eq!(empty.dims(), &[0, 40]);
    // batched: [G, H, L, D] · [G, H, D, L], cut along G (with a transposed view, as attention's
    // q·kᵀ takes it)
    let g = BATCH_BLOCK + 3;
    let q = crate::util::seeded_normal(72, &[g, 2, 9, 16], &dev).unwrap();
    let k = crate::util::seeded_normal(73, &[g, 2, 9, 16], &dev).unwrap();
    let kt = k.t().unwrap();
    let att = in_blocks(&q, &kt).unwrap();
    assert_eq!(att.dims(), &[g, 2, 9, 9]);
    assert!(max_abs(&att, &q.matmul(&kt).unwrap()) < 1e-5);
    for (first, count) in [(0, 1), (BATCH_BLOCK - 1, 4)] {
        let narrow = |t: &Tensor| t.narrow(0, first, count).unwrap();
        let part = in_blocks(&narrow(&q), &narrow(&kt)).unwrap();
        assert_eq!(
            max_abs(&part, &narrow(&att)),
            0.0,
            "samples {first}..+{count}"
        );
    }
    // the gradient of a sum of the product: x's is the row sums of W's columns, W's x's
    let xv = candle_core::Var::from_tensor(&x.narrow(0, 0, 70).unwrap()).unwrap();
    let wv = candle_core::Var::from_tensor(&w).unwrap();
    let grads = in_blocks(xv.as_tensor(), &wv.as_tensor().t().unwrap())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let (gx, gw) = (grads.get(&xv).unwrap(), grads.get(&wv).unwrap());
    let want_gx = w.sum_keepdim(0).unwrap().broadcast_as((70, 48)).unwrap();
    let want_gw = xv
        .as_tensor()
        .sum_keepdim(0)
        .unwrap()
        .broadcast_as((40, 48))
        .unwrap();
    assert!(max_abs(gx, &want_gx) < 1e-4 && max_abs(gw, &want_gw) < 1e-4);
}

/// Every matrix product of the models, the evaluation, training and planning goes through this
/// module (`fixed_shape::matmul`, `matmul_wt`, the kernels), so that off the kernels it runs in
/// blocks of one shape: a candle `matmul` written anywhere else would run in one call there,
/// and a sample's numbers on a GPU would follow `--batch` again (docs/kernels.md §5). Comments
/// and this folder are skipped.
#[test]
fn no_matmul_outside_the_ops() {
    fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                rust_files(&path, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let ops = src.join("models").join("ops");
    let mut files = vec![];
    rust_files(&src, &mut files);
    assert!(
        files.len() > 20,
        "{} files under {}",
        files.len(),
        src.display()
    );
    let mut found = vec![];
    for file in files.iter().filter(|f| !f.starts_with(&ops)) {
        let text = std::fs::read_to_string(file).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if code.contains(".matmul(") || code.contains("broadcast_matmul(") {
                found.push(format!("{}:{}: {}", file.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "candle matmul outside models/ops:\n{}",
        found.join("\n")
    );
}
