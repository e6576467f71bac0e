//! The kernel crate's ISA-dispatched kernels, and the models, fine-tuning and batching on the
//! parity fixtures (`models.rs`), as numbered cases behind a C ABI, for
//! `scripts/isa_emulation.py` (docs/kernels.md §9). Why: the AVX-512 and AVX512-BF16 variants
//! compile on every x86 host but only run where the CPU has them, and the hosts this project is
//! built on often do not.
//! The script runs every case twice on the same inputs: natively (whatever this CPU takes,
//! usually AVX2 + FMA) and inside Bochs's emulated Sapphire Rapids CPU (AVX-512 F/VL/DQ/BW,
//! AVX512-BF16), then compares the outputs with each case's contract: bit for bit where the
//! kernel crate promises that every variant gives the same bits, within a stated tolerance
//! where the variants sum in another order, and against a float64 reference where a case has
//! one (computed natively only: it is plain scalar code). Bochs has no AMX: with `--amx` the
//! script executes the tile instructions itself, and the cases marked `bf16` run again, on the
//! AMX kernel.
//!
//! Nothing here is part of the product: no crate of the product depends on this one.
//!
//! The ABI (all functions `extern "C"`, no panics cross it):
//! * `ljepa_isa_features()`: which kernels this CPU runs (bits, see [`features`]);
//! * `ljepa_isa_case_count()`, `ljepa_isa_case_name(i, buf, cap)`, `ljepa_isa_case_tolerance(i)`,
//!   `ljepa_isa_case_reference_tolerance(i)`, `ljepa_isa_case_slow(i)`, `ljepa_isa_case_bf16(i)`,
//!   `ljepa_isa_case_dispatched(i)`;
//! * `ljepa_isa_case_run(i, reference, out, cap)`: the case's output (or its float64 reference)
//!   into `out`, returning its length (more than `cap`: nothing written), −1 on a panic, −2 for
//!   an unknown case or a case without a reference, −3 for a reference of zeros (as many as the
//!   output);
//! * `ljepa_isa_park_worker(fs_out)` / `ljepa_isa_release_worker(handle)`: a one-thread rayon
//!   pool whose worker waits inside a job, and its FS base, so that emulated code can run as that
//!   worker ([`ParkedWorker`]).

use std::panic::catch_unwind;

mod models;

use libero_jepa::models::ops::Precision;
use ljepa_kernels::attention::{packed_attention, packed_attention_masked};
use ljepa_kernels::cpu::{
    flush_subnormals_on_this_thread, has_amx_bf16, has_avx2_fma, has_avx512, has_avx512_bf16,
};
use ljepa_kernels::gemm::{
    gemm_wt, gemm_wt_bf16, residual_attention, residual_mlp, residual_mlp_bf16, round_bf16,
    transpose, wide_head_attention, wide_head_attention_bf16, Bf16Kernel, Epilogue, PackedWeight,
    PackedWeightBf16, Weights,
};
use ljepa_kernels::rng::SplitMix64;
use ljepa_kernels::rows::{
    add_bias_residual, bias_gelu, gelu, layer_norm_rows, softmax, split_heads_bias, RowNorm,
};
use ljepa_kernels::train::{
    attention_backward, attention_forward, bias_act_backward, bias_act_forward,
    layer_norm_backward, layer_norm_forward, Act,
};

/// How a case's emulated output must match its native one.
#[derive(Clone, Copy)]
enum Expect {
    /// bit for bit: the kernel crate's contract for its dispatched variants
    Bits,
    /// `max |emulated − native| ≤ tol · (1 + max |native|)`: variants that sum in another order
    Close(f64),
}

/// A case's computation: its output, concatenated into one vector.
type Output = fn() -> Vec<f32>;

/// What a case's output is held to besides the native output, with its tolerance (the measure
/// of [`Expect::Close`]).
#[derive(Clone, Copy)]
enum Reference {
    /// a float64 computation of the same thing, run natively only
    Computed(Output, f64),
    /// zeros, as many as the output has: the case's numbers are differences or errors
    Zeros(f64),
}

struct Case {
    name: &'static str,
    expect: Expect,
    reference: Option<Reference>,
    run: Output,
    /// runs the best bf16 kernel (so it runs again with the AMX tiles emulated, `--amx`)
    bf16: bool,
    /// minutes in the emulator rather than seconds: run on request (`--all`)
    slow: bool,
    /// reaches the kernels only through their run-time dispatch (the models, fine-tuning,
    /// batching, the kernels without variants), so it runs on any x86-64 CPU: the `--baseline`
    /// pass runs it on one with neither AVX-512 nor AVX2 + FMA; the other cases call one
    /// variant directly
    dispatched: bool,
}

/// `len` values in [-1, 1): SplitMix64's stream at `seed`, top 24 bits.
fn values(len: usize, seed: u64) -> Vec<f32> {
    (0..len as u64)
        .map(|i| (SplitMix64::at(seed, i) >> 40) as f32 / (1u64 << 23) as f32 - 1.0)
        .collect()
}

/// The f32 GEMM shapes: below and above one register tile and one task chunk, K with remainders
/// and above one K block, N with a partial panel.
const SHAPES: [(usize, usize, usize); 5] = [
    (1, 32, 16),
    (5, 7, 3),
    (13, 45, 37),
    (72, 384, 128),
    (50, 130, 300),
];

fn reference_product(x: &[f32], w: &[f32], (m, n, k): (usize, usize, usize)) -> Vec<f32> {
    let mut out = Vec::with_capacity(m * n);
    for r in 0..m {
        for c in 0..n {
            let s: f64 = (0..k)
                .map(|kk| x[r * k + kk] as f64 * w[c * k + kk] as f64)
                .sum();
            out.push(s as f32);
        }
    }
    out
}

/// The operands of one GEMM shape: x [m, k], w [n, k], a bias [n] and a residual [m, n].
struct Operands {
    m: usize,
    n: usize,
    k: usize,
    x: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    res: Vec<f32>,
}

/// The operands of every shape of [`SHAPES`], seeded by the shape's place in it.
fn operands() -> impl Iterator<Item = Operands> {
    SHAPES.iter().enumerate().map(|(s, &(m, n, k))| {
        let s = s as u64 * 10;
        Operands {
            m,
            n,
            k,
            x: values(m * k, s + 1),
            w: values(n * k, s + 2),
            b: values(n, s + 3),
            res: values(m * n, s + 4),
        }
    })
}

/// Every shape × weights given as rows and packed × the epilogues that are exact in every
/// variant (none, bias, bias + ReLU, bias + residual), or × the bias + GELU alone (`gelu`:
/// its vector forms use a reciprocal estimate, AVX-512's `rcp14` and AVX2's `rcp`, refined by one
/// Newton step, so their last bits differ by design; gemm/epilogue/x86.rs).
fn gemm_f32_epilogues(gelu: bool) -> Vec<f32> {
    let mut all = Vec::new();
    for o in operands() {
        let (m, n, k) = (o.m, o.n, o.k);
        let packed = PackedWeight::new(&o.w, n, k);
        let epilogues = if gelu {
            vec![Epilogue::BiasGelu(&o.b)]
        } else {
            vec![
                Epilogue::None,
                Epilogue::Bias(&o.b),
                Epilogue::BiasRelu(&o.b),
                Epilogue::BiasResidual {
                    bias: &o.b,
                    residual: &o.res,
                },
            ]
        };
        for ep in epilogues {
            for weights in [Weights::Rows(&o.w), Weights::Packed(&packed)] {
                let mut out = vec![f32::NAN; m * n];
                gemm_wt(&o.x, weights, m, n, k, ep, &mut out);
                all.extend(out);
            }
        }
    }
    all
}

/// The plain products of [`SHAPES`], alone (the reference's counterpart).
fn gemm_f32_plain() -> Vec<f32> {
    let mut all = Vec::new();
    for o in operands() {
        let mut out = vec![f32::NAN; o.m * o.n];
        gemm_wt(
            &o.x,
            Weights::Rows(&o.w),
            o.m,
            o.n,
            o.k,
            Epilogue::None,
            &mut out,
        );
        all.extend(out);
    }
    all
}

/// The float64 products of [`SHAPES`], of the inputs as they are or (`bf16`) rounded to bf16.
fn products_reference(bf16: bool) -> Vec<f32> {
    let round = |v: Vec<f32>| -> Vec<f32> {
        if bf16 {
            v.into_iter().map(round_bf16).collect()
        } else {
            v
        }
    };
    let mut all = Vec::new();
    for o in operands() {
        all.extend(reference_product(&round(o.x), &round(o.w), (o.m, o.n, o.k)));
    }
    all
}

/// bf16 products on one kernel, every shape, with the plain and the bias + GELU epilogue (or,
/// with `gelu` false, the plain products alone).
fn gemm_bf16_on(kernel: Bf16Kernel, gelu: bool) -> Vec<f32> {
    let mut all = Vec::new();
    for o in operands() {
        let (m, n, k) = (o.m, o.n, o.k);
        let packed = PackedWeightBf16::for_kernel(kernel, &o.w, n, k);
        let epilogues = if gelu {
            vec![Epilogue::None, Epilogue::BiasGelu(&o.b)]
        } else {
            vec![Epilogue::None]
        };
        for ep in epilogues {
            let mut out = vec![f32::NAN; m * n];
            gemm_wt_bf16(&o.x, &packed, m, n, k, ep, &mut out);
            all.extend(out);
        }
    }
    all
}

fn best_bf16() -> Bf16Kernel {
    Bf16Kernel::best().expect("no bf16 kernel on this CPU")
}

/// The products of mixed-precision fine-tuning at the predictor's widths, on the best kernel:
/// the forward x·Wᵀ (W packed as it lies), and the backward's g·W and gᵀ·x, whose right
/// operands are packed from the transpose as it lies (`PackedWeightBf16::new_transposed`).
/// Shapes: 72 rows (a window), D = 128, hidden 512.
fn training_products_bf16() -> Vec<f32> {
    let mut all = Vec::new();
    for (t, (m, n, k)) in TRAINING_SHAPES.into_iter().enumerate() {
        let t = t as u64 * 10 + 700;
        let x = values(m * k, t + 1);
        // the right operand W [n, k] given as its transpose [k, n]
        let wt = values(k * n, t + 2);
        let packed = PackedWeightBf16::new_transposed(&wt, n, k);
        let mut out = vec![f32::NAN; m * n];
        gemm_wt_bf16(&x, &packed, m, n, k, Epilogue::None, &mut out);
        all.extend(out);
    }
    all
}

fn training_products_reference() -> Vec<f32> {
    let mut all = Vec::new();
    for (t, (m, n, k)) in TRAINING_SHAPES.into_iter().enumerate() {
        let t = t as u64 * 10 + 700;
        let x: Vec<f32> = values(m * k, t + 1).into_iter().map(round_bf16).collect();
        let wt: Vec<f32> = values(k * n, t + 2).into_iter().map(round_bf16).collect();
        let w: Vec<f32> = (0..n * k).map(|i| wt[(i % k) * n + i / k]).collect();
        all.extend(reference_product(&x, &w, (m, n, k)));
    }
    all
}

/// (m, n, k) of fc1's forward, its dx = g·W (K = hidden) and its dW = gᵀ·x (K = the rows).
const TRAINING_SHAPES: [(usize, usize, usize); 3] =
    [(72, 512, 128), (72, 128, 512), (512, 128, 72)];

struct Block {
    m: usize,
    d: usize,
    hidden: usize,
    x: Vec<f32>,
    ln_w: Vec<f32>,
    ln_b: Vec<f32>,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
}

impl Block {
    fn norm(&self) -> RowNorm<'_> {
        RowNorm {
            weight: &self.ln_w,
            bias: &self.ln_b,
            eps: 1e-5,
        }
    }
}

/// A pre-norm MLP half at the predictor's width (128, hidden 512), 72 rows (a batch-1 window).
fn mlp_block() -> Block {
    let (m, d, hidden) = (72, 128, 512);
    Block {
        m,
        d,
        hidden,
        x: values(m * d, 101),
        ln_w: values(d, 102).iter().map(|v| 1.0 + 0.2 * v).collect(),
        ln_b: values(d, 103),
        w1: values(hidden * d, 104).iter().map(|v| v * 0.1).collect(),
        b1: values(hidden, 105),
        w2: values(d * hidden, 106).iter().map(|v| v * 0.05).collect(),
        b2: values(d, 107),
    }
}

fn residual_mlp_f32() -> Vec<f32> {
    let c = mlp_block();
    let norm = c.norm();
    let (p1, p2) = (
        PackedWeight::new(&c.w1, c.hidden, c.d),
        PackedWeight::new(&c.w2, c.d, c.hidden),
    );
    let mut out = vec![f32::NAN; c.m * c.d];
    residual_mlp(&c.x, c.m, norm, &p1, &c.b1, &p2, &c.b2, &mut out);
    out
}

fn residual_mlp_bf16_best() -> Vec<f32> {
    let c = mlp_block();
    let norm = c.norm();
    let (p1, p2) = (
        PackedWeightBf16::for_kernel(best_bf16(), &c.w1, c.hidden, c.d),
        PackedWeightBf16::for_kernel(best_bf16(), &c.w2, c.d, c.hidden),
    );
    let mut out = vec![f32::NAN; c.m * c.d];
    residual_mlp_bf16(&c.x, c.m, norm, &p1, &c.b1, &p2, &c.b2, &mut out);
    out
}

/// 1 where two outputs differ in any bit, else 0.
fn bits_differ(got: &[f32], want: &[f32]) -> Vec<f32> {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(g, w)| (g.to_bits() != w.to_bits()) as u8 as f32)
        .collect()
}

/// The bf16 GEMM's own contracts (the kernel crate's unit tests, gemm/bf16/tests.rs, which run
/// only the kernels of the CPU they run on), on the best kernel, as 1 per output value that
/// breaks one: rows computed in any slice of the whole (other block, tail and task boundaries,
/// the tall split into chunks included) equal the whole's; an empty K gives the epilogue of
/// zeros; the fused MLP half equals its three parts; a weight packed from its transpose gives
/// the same products. (Not the thread counts: the emulated CPU runs one thread.)
fn bf16_kernel_contracts() -> Vec<f32> {
    let kernel = best_bf16();
    let mut all = Vec::new();
    let (m, n, k) = (1100, 96, 200);
    let (x, w) = (values(m * k, 801), values(n * k, 802));
    let packed = PackedWeightBf16::for_kernel(kernel, &w, n, k);
    let rows = |r0: usize, count: usize| {
        let mut out = vec![f32::NAN; count * n];
        let xs = &x[r0 * k..(r0 + count) * k];
        gemm_wt_bf16(xs, &packed, count, n, k, Epilogue::None, &mut out);
        out
    };
    let whole = rows(0, m);
    // (first row, rows): single rows, a 16-row tail, a block boundary, the tall split's chunks
    let slices = [
        (0, 1),
        (5, 1),
        (3, 70),
        (31, 17),
        (40, 16),
        (500, 600),
        (999, 101),
    ];
    for (r0, count) in slices {
        let part = &whole[r0 * n..(r0 + count) * n];
        all.extend(bits_differ(&rows(r0, count), part));
    }
    let b = values(40, 803);
    let empty = PackedWeightBf16::for_kernel(kernel, &[], 40, 0);
    let mut out = vec![f32::NAN; 3 * 40];
    gemm_wt_bf16(&[], &empty, 3, 40, 0, Epilogue::Bias(&b), &mut out);
    all.extend(bits_differ(&out, &b.repeat(3)));
    for (m, d, hidden) in [(72, 128, 2048), (13, 40, 300)] {
        let x = values(m * d, 810);
        let (lw, lb) = (values(d, 811), values(d, 812));
        let norm = RowNorm {
            weight: &lw,
            bias: &lb,
            eps: 1e-6,
        };
        let (w1, b1) = (values(hidden * d, 813), values(hidden, 814));
        let (w2, b2) = (values(d * hidden, 815), values(d, 816));
        let p1 = PackedWeightBf16::for_kernel(kernel, &w1, hidden, d);
        let p2 = PackedWeightBf16::for_kernel(kernel, &w2, d, hidden);
        let mut ln = vec![0f32; m * d];
        layer_norm_rows(&x, d, norm, &mut ln);
        let mut h = vec![0f32; m * hidden];
        gemm_wt_bf16(&ln, &p1, m, hidden, d, Epilogue::BiasGelu(&b1), &mut h);
        let mut parts = vec![0f32; m * d];
        let ep = Epilogue::BiasResidual {
            bias: &b2,
            residual: &x,
        };
        gemm_wt_bf16(&h, &p2, m, d, hidden, ep, &mut parts);
        let mut fused = vec![f32::NAN; m * d];
        residual_mlp_bf16(&x, m, norm, &p1, &b1, &p2, &b2, &mut fused);
        all.extend(bits_differ(&fused, &parts));
    }
    // sizes off the panel and step multiples of every kernel
    let (n, k, m) = (37, 45, 20);
    let w = values(n * k, 820);
    let x = values(m * k, 821);
    let (a, b) = (
        PackedWeightBf16::new(&w, n, k),
        PackedWeightBf16::new_transposed(&transpose(&w, n, k), n, k),
    );
    let (mut ya, mut yb) = (vec![0f32; m * n], vec![0f32; m * n]);
    gemm_wt_bf16(&x, &a, m, n, k, Epilogue::None, &mut ya);
    gemm_wt_bf16(&x, &b, m, n, k, Epilogue::None, &mut yb);
    all.extend(bits_differ(&ya, &yb));
    all
}

/// The attention half at the predictor's width: 2 windows of 36 tokens, 128 wide, 8 heads of 16.
fn residual_attention_f32() -> Vec<f32> {
    let (b, l, d, heads) = (2, 36, 128, 8);
    let x = values(b * l * d, 201);
    let wqkv: Vec<f32> = values(3 * d * d, 202).iter().map(|v| v * 0.2).collect();
    let bq = values(3 * d, 203);
    let wo: Vec<f32> = values(d * d, 204).iter().map(|v| v * 0.1).collect();
    let bo = values(d, 205);
    let (pq, po) = (
        PackedWeight::new(&wqkv, 3 * d, d),
        PackedWeight::new(&wo, d, d),
    );
    let mut out = vec![f32::NAN; b * l * d];
    let scale = 1.0 / ((d / heads) as f32).sqrt();
    let fused = residual_attention(&x, (b, l), &pq, &bq, heads, scale, &po, &bo, &mut out);
    assert!(fused, "residual_attention declined a width of 128");
    out
}

/// DINOv2's wide heads (64): 2 images of `l` tokens, 128 wide, 2 heads.
fn wide_head_input(l: usize) -> (Vec<f32>, Vec<f32>, (usize, usize), usize, usize) {
    let (b, d, heads) = (2, 128, 2);
    let y: Vec<f32> = values(b * l * 3 * d, 301).iter().map(|v| v * 2.0).collect();
    (y, values(3 * d, 302), (b, l), heads, d)
}

/// The sequence lengths of the wide-head cases: odd (as DINOv2's 197 and 257 tokens) and even
/// (k = l of p·v then ends on a whole pair, and on AMX its 40 rows run as a 32-row block and a
/// 16-row tail, its K in two steps).
const WIDE_HEAD_LENGTHS: [usize; 2] = [21, 40];

/// `wide_head_attention` or `wide_head_attention_bf16`: (qkv rows, bias, (images, tokens),
/// heads, out).
type WideHeadAttention = fn(&[f32], &[f32], (usize, usize), usize, &mut [f32]);

/// A wide-head attention kernel's outputs at every length of [`WIDE_HEAD_LENGTHS`].
fn wide_heads(attention: WideHeadAttention) -> Vec<f32> {
    let mut all = Vec::new();
    for l in WIDE_HEAD_LENGTHS {
        let (y, bias, (b, l), heads, d) = wide_head_input(l);
        let mut out = vec![f32::NAN; b * l * d];
        attention(&y, &bias, (b, l), heads, &mut out);
        all.extend(out);
    }
    all
}

/// Small heads (the slot attention's and the predictor's 16): plain, and with keys masked.
fn packed_attention_both() -> Vec<f32> {
    let (b, l, d, heads) = (3, 10, 128, 8);
    let qkv: Vec<f32> = values(b * l * 3 * d, 401).iter().map(|v| v * 3.0).collect();
    let keep: Vec<u8> = (0..b * l).map(|i| (i % 4 != 1) as u8).collect();
    let mut all = packed_attention(&qkv, (b, l, 3 * d), heads, 0.25);
    all.extend(packed_attention_masked(
        &qkv,
        (b, l, 3 * d),
        heads,
        0.25,
        &keep,
    ));
    all
}

/// The row kernels that `simd_dispatch!` compiles three times, on rows long enough for every
/// vector width and a remainder: GELU, bias + GELU, softmax, bias + residual, LayerNorm, the
/// head split, and the transpose.
fn row_kernels() -> Vec<f32> {
    let (rows, n) = (7, 133);
    let x: Vec<f32> = values(rows * n, 501).iter().map(|v| v * 6.0).collect();
    let y = values(rows * n, 502);
    let bias = values(n, 503);
    let mut all = Vec::new();
    let mut out = vec![f32::NAN; rows * n];
    gelu(&x, &mut out);
    all.extend_from_slice(&out);
    bias_gelu(&x, &bias, &mut out);
    all.extend_from_slice(&out);
    softmax(&x, n, &mut out);
    all.extend_from_slice(&out);
    add_bias_residual(&x, &y, &bias, &mut out);
    all.extend_from_slice(&out);
    let (w, b) = (values(n, 504), values(n, 505));
    let norm = RowNorm {
        weight: &w,
        bias: &b,
        eps: 1e-6,
    };
    layer_norm_rows(&x, n, norm, &mut out);
    all.extend_from_slice(&out);
    let (m, tokens, d3, heads) = (2, 6, 3 * 48, 3);
    let qkv = values(m * tokens * d3, 506);
    all.extend(split_heads_bias(&qkv, &values(d3, 507), (m, tokens), heads));
    all.extend(transpose(&x, rows, n));
    all.extend(transpose(&values(40 * 70, 508), 40, 70));
    all
}

/// The training kernels (f32) that the fine-tuning step runs: attention forward and backward
/// with dropout and key masks, LayerNorm and bias + activation forward and backward.
fn train_kernels() -> Vec<f32> {
    let (b, l, d, heads) = (2, 9, 64, 4);
    let x = values(b * l * 3 * d, 601);
    let hll = heads * l * l;
    let keep: Vec<u8> = (0..b * hll).map(|i| (i % 7 != 3) as u8).collect();
    let key_keep: Vec<u8> = (0..b * l).map(|i| (i % 5 != 2) as u8).collect();
    let (scale, ds) = (0.25, 1.0 / 0.9);
    let out = attention_forward(
        &x,
        Some(&keep),
        Some(&key_keep),
        (b, l, d),
        heads,
        scale,
        ds,
    );
    let g = values(out.len(), 602);
    let dx = attention_backward(
        &x,
        &out,
        &g,
        Some(&keep),
        Some(&key_keep),
        (b, l, d),
        heads,
        scale,
        ds,
    );
    let mut all = out;
    all.extend(dx);
    let (rows, n) = (70, 96);
    let xs: Vec<f32> = values(rows * n, 603).iter().map(|v| v * 3.0).collect();
    let (w, bias) = (values(n, 604), values(n, 605));
    let g = values(rows * n, 606);
    all.extend(layer_norm_forward(&xs, &w, &bias, 1e-5));
    let (dx, dw, db) = layer_norm_backward(&xs, &w, &g, 1e-5);
    all.extend(dx);
    all.extend(dw);
    all.extend(db);
    let keep: Vec<u8> = (0..rows * n).map(|i| (i % 9 != 4) as u8).collect();
    for act in [Act::Identity, Act::Gelu, Act::Relu] {
        all.extend(bias_act_forward(&xs, &bias, Some(&keep), act, ds));
        let (dx, db) = bias_act_backward(&xs, &bias, Some(&keep), &g, act, ds);
        all.extend(dx);
        all.extend(db);
    }
    all
}

/// f32 tolerance as the kernel crate's own GEMM tests state it, at the largest K here (300).
const F32_SUM: f64 = 4e-5;
/// The GELU epilogue's vector forms: 1.1e-6 relative to the exact GELU each (gemm/epilogue/x86.rs).
const GELU: f64 = 1e-5;
/// The AVX-512 small-head attention (8 or 16 features): the portable kernel's arithmetic up to
/// the order of the feature sums, and `exp16` for `exp_f32` (attention/x86.rs).
const SMALL_HEAD: f64 = 2e-6;
/// bf16 blocks: one rounding of an intermediate to bf16 (8 bits) can flip on a last-bit
/// difference of the f32 sum before it (a wrong kernel is off by O(1)).
const BF16_BLOCK: f64 = 1e-3;

/// Whole models in f32, emulated against native: the GELU and small-head differences above,
/// through a few layers.
const MODEL_F32: f64 = 1e-5;
/// Whole models in bf16, emulated (AVX512-BF16) against native (the f32 kernel on bf16
/// values): sums in another order, so some intermediate roundings to bf16 flip.
const MODEL_BF16: f64 = 2e-2;
/// Against PyTorch's float64 outputs: the parity tests' bounds (tests/encoder_parity.rs,
/// tests/predictor_parity.rs), and for bf16 what 8-bit inputs to every product allow.
const ENCODER_REF: f64 = 1e-4;
const PREDICTOR_REF: f64 = 1e-5;
/// Full size with random weights: PyTorch's own float32 forward is 5e-5 from its float64 one
/// (tests/predictor_parity.rs, F32_FULL_TOL).
const PREDICTOR_FULL_REF: f64 = 3e-4;
const MODEL_BF16_REF: f64 = 5e-2;
/// Fine-tuning against PyTorch's float64 autograd: tests/finetune_grads.rs's bounds (f32: every
/// loss term and gradient within 1e-3 relative; bf16: every gradient cosine ≥ 0.999).
const FINETUNE_F32: f64 = 1e-3;
const FINETUNE_BF16: f64 = 1e-3;

static CASES: &[Case] = &[
    Case {
        name: "gemm_f32: 5 shapes x rows/packed x none, bias, bias+ReLU, bias+residual",
        expect: Expect::Bits,
        reference: None,
        run: || gemm_f32_epilogues(false),
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_f32: 5 shapes x rows/packed x bias+GELU",
        expect: Expect::Close(GELU),
        reference: None,
        run: || gemm_f32_epilogues(true),
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_f32: plain products",
        expect: Expect::Bits,
        reference: Some(Reference::Computed(|| products_reference(false), F32_SUM)),
        run: gemm_f32_plain,
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_bf16 on the f32 kernel (bf16 values on the f32 tile): plain products",
        expect: Expect::Bits,
        reference: Some(Reference::Computed(|| products_reference(true), F32_SUM)),
        run: || gemm_bf16_on(Bf16Kernel::F32, false),
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_bf16 on the best kernel: plain and bias+GELU",
        expect: Expect::Close(F32_SUM),
        reference: None,
        run: || gemm_bf16_on(best_bf16(), true),
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_bf16 on the best kernel: plain products",
        expect: Expect::Close(F32_SUM),
        reference: Some(Reference::Computed(|| products_reference(true), F32_SUM)),
        run: || gemm_bf16_on(best_bf16(), false),
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_bf16 on the best kernel: fine-tuning's products at full width, transposed packs",
        expect: Expect::Close(F32_SUM),
        reference: Some(Reference::Computed(training_products_reference, F32_SUM)),
        run: training_products_bf16,
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "gemm_bf16's own contracts on the best kernel: row slices, empty K, fused MLP = parts, pack from the transpose (1 where broken)",
        expect: Expect::Bits,
        reference: Some(Reference::Zeros(0.0)),
        run: bf16_kernel_contracts,
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "residual_mlp f32 (fused LayerNorm, fc1 + GELU, fc2 + residual)",
        expect: Expect::Close(GELU),
        reference: None,
        run: residual_mlp_f32,
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "residual_mlp_bf16 on the best kernel",
        expect: Expect::Close(BF16_BLOCK),
        reference: None,
        run: residual_mlp_bf16_best,
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "residual_attention f32 (fused in-projection, heads, out-projection)",
        expect: Expect::Close(SMALL_HEAD),
        reference: None,
        run: residual_attention_f32,
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "wide_head_attention f32 (64-wide heads)",
        expect: Expect::Bits,
        reference: None,
        run: || wide_heads(wide_head_attention),
        bf16: false,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "wide_head_attention_bf16 on the best kernel",
        expect: Expect::Close(BF16_BLOCK),
        reference: None,
        run: || wide_heads(wide_head_attention_bf16),
        bf16: true,
        slow: false,
        dispatched: false,
    },
    Case {
        name: "packed_attention, plain and key-masked (16-wide heads)",
        expect: Expect::Close(SMALL_HEAD),
        reference: None,
        run: packed_attention_both,
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "row kernels (GELU, softmax, LayerNorm, bias + residual, head split, transpose)",
        expect: Expect::Bits,
        reference: None,
        run: row_kernels,
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "training kernels f32 (attention, LayerNorm, bias + act; forward and backward)",
        expect: Expect::Bits,
        reference: None,
        run: train_kernels,
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "encoder tiny hf f32: every stage (backbone to decoder masks)",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::encoder_expected("tiny", "hf", false), ENCODER_REF)),
        run: || models::encoder("tiny", "hf", Precision::F32, false),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "encoder tiny timm f32: every stage",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::encoder_expected("tiny", "timm", false), ENCODER_REF)),
        run: || models::encoder("tiny", "timm", Precision::F32, false),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "encoder tiny hf bf16: every stage",
        expect: Expect::Close(MODEL_BF16),
        reference: Some(Reference::Computed(|| models::encoder_expected("tiny", "hf", false), MODEL_BF16_REF)),
        run: || models::encoder("tiny", "hf", Precision::Bf16, false),
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor tiny pusht f32",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::predictor_expected("tiny", "pusht"), PREDICTOR_REF)),
        run: || models::predictor("tiny", "pusht", Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor tiny clevrer f32",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::predictor_expected("tiny", "clevrer"), PREDICTOR_REF)),
        run: || models::predictor("tiny", "clevrer", Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor tiny libero f32",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::predictor_expected("tiny", "libero"), PREDICTOR_REF)),
        run: || models::predictor("tiny", "libero", Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor tiny libero_fac f32",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::predictor_expected("tiny", "libero_fac"), PREDICTOR_REF)),
        run: || models::predictor("tiny", "libero_fac", Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor tiny libero bf16",
        expect: Expect::Close(MODEL_BF16),
        reference: Some(Reference::Computed(|| models::predictor_expected("tiny", "libero"), MODEL_BF16_REF)),
        run: || models::predictor("tiny", "libero", Precision::Bf16),
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor full libero f32 (fixtures/full, made by just fixtures)",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::predictor_expected("full", "libero"), PREDICTOR_FULL_REF)),
        run: || models::predictor("full", "libero", Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "predictor full libero bf16",
        expect: Expect::Close(MODEL_BF16),
        reference: Some(Reference::Computed(|| models::predictor_expected("full", "libero"), MODEL_BF16_REF)),
        run: || models::predictor("full", "libero", Precision::Bf16),
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name:
            "fine-tuning gradients f32, 6 losses x dropout off/on: worst relative errors to PyTorch",
        expect: Expect::Close(FINETUNE_F32),
        reference: Some(Reference::Zeros(FINETUNE_F32)),
        run: || models::finetune(Precision::F32),
        bf16: false,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "fine-tuning gradients bf16 (mixed precision): 1 - smallest gradient cosine",
        expect: Expect::Close(FINETUNE_BF16),
        reference: Some(Reference::Zeros(FINETUNE_BF16)),
        run: || models::finetune(Precision::Bf16),
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "batching: tiny libero predictors f32 and bf16, 5 samples at once minus each alone (all 0)",
        expect: Expect::Bits,
        reference: Some(Reference::Zeros(0.0)),
        run: tiny_predictor_batching,
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "batching: tiny encoder hf f32 and bf16, 1 and 3 frames at a time minus 4 (all 0)",
        expect: Expect::Bits,
        reference: Some(Reference::Zeros(0.0)),
        run: encoder_batching,
        bf16: true,
        slow: false,
        dispatched: true,
    },
    Case {
        name: "encoder full hf f32, first frame: every stage (fixtures/full)",
        expect: Expect::Close(MODEL_F32),
        reference: Some(Reference::Computed(|| models::encoder_expected("full", "hf", true), ENCODER_REF)),
        run: || models::encoder("full", "hf", Precision::F32, true),
        bf16: false,
        slow: true,
        dispatched: true,
    },
    Case {
        name: "encoder full hf bf16, first frame: every stage",
        expect: Expect::Close(MODEL_BF16),
        reference: Some(Reference::Computed(|| models::encoder_expected("full", "hf", true), MODEL_BF16_REF)),
        run: || models::encoder("full", "hf", Precision::Bf16, true),
        bf16: true,
        slow: true,
        dispatched: true,
    },
    Case {
        name: "batching: full libero predictor f32, 5 samples at once minus each alone (all 0)",
        expect: Expect::Bits,
        reference: Some(Reference::Zeros(0.0)),
        run: || models::predictor_batching("full", "libero", Precision::F32),
        bf16: false,
        slow: true,
        dispatched: true,
    },
    Case {
        name: "batching: full libero predictor bf16, 5 samples at once minus each alone (all 0)",
        expect: Expect::Bits,
        reference: Some(Reference::Zeros(0.0)),
        run: || models::predictor_batching("full", "libero", Precision::Bf16),
        bf16: true,
        slow: true,
        dispatched: true,
    },
];

fn tiny_predictor_batching() -> Vec<f32> {
    let mut all = Vec::new();
    for config in ["libero", "libero_fac"] {
        for precision in [Precision::F32, Precision::Bf16] {
            all.extend(models::predictor_batching("tiny", config, precision));
        }
    }
    all
}

fn encoder_batching() -> Vec<f32> {
    let mut all = models::encoder_batching("tiny", "hf", Precision::F32);
    all.extend(models::encoder_batching("tiny", "hf", Precision::Bf16));
    all
}

/// Bits of [`ljepa_isa_features`]: 1 AVX2 + FMA, 2 AVX-512 (F/VL/DQ/BW), 4 AVX512-BF16,
/// 8 AMX-BF16 usable; bits 8–15 the best bf16 kernel (0 none, 1 f32, 2 AVX512-BF16, 3 AMX).
pub fn features() -> u32 {
    let best = match Bf16Kernel::best() {
        None => 0,
        Some(Bf16Kernel::F32) => 1,
        Some(Bf16Kernel::Avx512Bf16) => 2,
        Some(Bf16Kernel::Amx) => 3,
    };
    has_avx2_fma() as u32
        | (has_avx512() as u32) << 1
        | (has_avx512_bf16() as u32) << 2
        | (has_amx_bf16() as u32) << 3
        | best << 8
}

#[no_mangle]
pub extern "C" fn ljepa_isa_features() -> u32 {
    catch_unwind(features).unwrap_or(0)
}

#[no_mangle]
pub extern "C" fn ljepa_isa_case_count() -> u32 {
    CASES.len() as u32
}

/// Writes the case's name (UTF-8, not terminated) into `buf`; returns its length, 0 for an
/// unknown case.
///
/// # Safety
/// `buf` must be valid for `cap` bytes of writes.
#[no_mangle]
pub unsafe extern "C" fn ljepa_isa_case_name(case: u32, buf: *mut u8, cap: usize) -> usize {
    let Some(c) = CASES.get(case as usize) else {
        return 0;
    };
    let n = c.name.len().min(cap);
    std::ptr::copy_nonoverlapping(c.name.as_ptr(), buf, n);
    n
}

/// 0 where the emulated output must equal the native one bit for bit, else the tolerance;
/// −1 for an unknown case.
#[no_mangle]
pub extern "C" fn ljepa_isa_case_tolerance(case: u32) -> f64 {
    match CASES.get(case as usize).map(|c| c.expect) {
        Some(Expect::Bits) => 0.0,
        Some(Expect::Close(t)) => t,
        None => -1.0,
    }
}

/// 1 for a case that takes minutes in the emulator (run on request), 0 otherwise, −1 for an
/// unknown case.
#[no_mangle]
pub extern "C" fn ljepa_isa_case_slow(case: u32) -> i32 {
    CASES.get(case as usize).map_or(-1, |c| c.slow as i32)
}

/// 1 for a case that reaches the kernels only through their run-time dispatch (so it runs on a
/// CPU without AVX2 + FMA too), 0 for one that calls a variant directly, −1 for an unknown case.
#[no_mangle]
pub extern "C" fn ljepa_isa_case_dispatched(case: u32) -> i32 {
    CASES.get(case as usize).map_or(-1, |c| c.dispatched as i32)
}

/// 1 for a case that runs the best bf16 kernel (whichever the CPU has: AMX, AVX512-BF16 or the
/// f32 tile), 0 otherwise, −1 for an unknown case.
#[no_mangle]
pub extern "C" fn ljepa_isa_case_bf16(case: u32) -> i32 {
    CASES.get(case as usize).map_or(-1, |c| c.bf16 as i32)
}

/// The tolerance against the case's reference; −1 where it has none.
#[no_mangle]
pub extern "C" fn ljepa_isa_case_reference_tolerance(case: u32) -> f64 {
    match CASES.get(case as usize).and_then(|c| c.reference) {
        Some(Reference::Computed(_, t) | Reference::Zeros(t)) => t,
        None => -1.0,
    }
}

/// Runs a case (or, with `reference` ≠ 0, its float64 reference) and copies the output into
/// `out` when it fits; returns the output's length, −1 if it panicked, −2 for no such case (or
/// no reference), −3 where the reference is zeros as many as the output (nothing is run: the
/// caller has the output's length).
///
/// # Safety
/// `out` must be valid for `cap` f32 writes.
#[no_mangle]
pub unsafe extern "C" fn ljepa_isa_case_run(
    case: u32,
    reference: u32,
    out: *mut f32,
    cap: usize,
) -> i64 {
    let Some(c) = CASES.get(case as usize) else {
        return -2;
    };
    let run = if reference != 0 {
        match c.reference {
            Some(Reference::Computed(r, _)) => r,
            Some(Reference::Zeros(_)) => return -3,
            None => return -2,
        }
    } else {
        c.run
    };
    match catch_unwind(run) {
        Ok(v) => {
            if v.len() <= cap {
                std::ptr::copy_nonoverlapping(v.as_ptr(), out, v.len());
            }
            v.len() as i64
        }
        Err(_) => -1,
    }
}

/// A one-thread rayon pool whose worker waits inside a job until released: while it waits, code
/// emulated with its FS base (its thread-local storage) runs as that worker — rayon's parallel
/// loops find their worker and run inline, and the allocator uses the worker's arena, which no
/// thread of the caller holds (the caller's own thread keeps running Python, whose allocations
/// would deadlock on an arena lock that the emulated code holds across a system call).
pub struct ParkedWorker {
    release: std::sync::mpsc::Sender<()>,
    done: std::sync::mpsc::Receiver<()>,
    _pool: rayon::ThreadPool,
}

/// The calling thread's FS base: on x86-64 glibc the thread control block starts with a pointer
/// to itself, at FS:0.
#[cfg(target_arch = "x86_64")]
fn fs_base() -> u64 {
    let fs: u64;
    // SAFETY: reads the TCB's self-pointer, which glibc keeps at FS:0 on every thread.
    unsafe {
        std::arch::asm!("mov {}, fs:0", out(reg) fs, options(nostack, readonly, preserves_flags))
    };
    fs
}

/// Starts the pool, parks its worker, writes the worker's FS base to `fs_out`; returns the
/// handle for [`ljepa_isa_release_worker`], or null if the pool could not start.
///
/// # Safety
/// `fs_out` must be valid for one u64 write.
#[cfg(target_arch = "x86_64")]
#[no_mangle]
pub unsafe extern "C" fn ljepa_isa_park_worker(fs_out: *mut u64) -> *mut ParkedWorker {
    let Ok(pool) = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .start_handler(|_| flush_subnormals_on_this_thread())
        .build()
    else {
        return std::ptr::null_mut();
    };
    let (fs_tx, fs_rx) = std::sync::mpsc::channel();
    let (release, release_rx) = std::sync::mpsc::channel::<()>();
    let (done_tx, done) = std::sync::mpsc::channel();
    pool.spawn(move || {
        let _ = fs_tx.send(fs_base());
        let _ = release_rx.recv();
        let _ = done_tx.send(());
    });
    match fs_rx.recv() {
        Ok(fs) => {
            *fs_out = fs;
            Box::into_raw(Box::new(ParkedWorker {
                release,
                done,
                _pool: pool,
            }))
        }
        Err(_) => std::ptr::null_mut(),
    }
}

/// Lets the parked worker finish its job and drops the pool.
///
/// # Safety
/// `worker` must come from [`ljepa_isa_park_worker`] and not be released before.
#[no_mangle]
pub unsafe extern "C" fn ljepa_isa_release_worker(worker: *mut ParkedWorker) {
    if worker.is_null() {
        return;
    }
    let w = Box::from_raw(worker);
    let _ = w.release.send(());
    let _ = w.done.recv();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_runs_natively_and_meets_its_reference() {
        for (i, c) in CASES.iter().enumerate() {
            let got = (c.run)();
            assert!(
                !got.is_empty() && got.iter().all(|v| v.is_finite()),
                "{}",
                c.name
            );
            if let Some(r) = c.reference {
                let (want, tol) = match r {
                    Reference::Computed(reference, tol) => (reference(), tol),
                    Reference::Zeros(tol) => (vec![0.0; got.len()], tol),
                };
                assert_eq!(want.len(), got.len(), "case {i}");
                let scale = want.iter().fold(0f64, |a, v| a.max(v.abs() as f64));
                let worst = got
                    .iter()
                    .zip(&want)
                    .fold(0f64, |a, (g, w)| a.max((*g as f64 - *w as f64).abs()));
                assert!(worst <= tol * (1.0 + scale), "{}: {worst}", c.name);
            }
        }
    }
}
