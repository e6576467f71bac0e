//! The tasks of the fused blocks (`gemm::fused`) on the GEMM's tiles: the MLP half, the
//! attention half, the ordered sum of their partial blocks, and one head of wide-head attention.
//! Each body is compiled twice, for AVX-512 (`WIDE`, the plain names) and for AVX2 + FMA (the
//! `_avx2` names), on the matching tile and packing (`mod.rs`): the same sums in the same order.

use std::cell::RefCell;

use super::{aligned, panel_product_on, Prefetch};
use crate::gemm::epilogue::{finish_row, Epilogue};
use crate::gemm::panels::x86::{pack_panel, pack_panel_avx2};
use crate::gemm::panels::{PackedWeight, HC, NR};
use crate::math::round_bf16_in_place;
use crate::rows::{layer_norm_rows, softmax_rows, RowNorm};

thread_local! {
    /// One thread's normalised rows and hidden activations for `MlpTask`.
    static MLP_BUFFERS: RefCell<(Vec<f32>, Vec<f32>)> = const {
        RefCell::new((Vec::new(), Vec::new()))
    };
}

/// One task of `residual_mlp`: rows `r0..r0 + rows` through hidden chunks `j0..j1`.
pub(crate) struct MlpTask<'a> {
    pub x: &'a [f32],
    pub d: usize,
    pub hidden: usize,
    pub norm: RowNorm<'a>,
    /// this task's rows already normalised, or None to normalise them here
    pub normed: Option<&'a [f32]>,
    pub fc1: &'a PackedWeight,
    pub b1: &'a [f32],
    pub fc2: &'a PackedWeight,
    pub b2: &'a [f32],
    /// row r0 of this task's output block, row stride d
    pub out: *mut f32,
    pub r0: usize,
    pub rows: usize,
    /// whether this task's chunks are all of them: then add b2 and the residual
    pub finish: bool,
    /// bf16 products on the f32 tile (`--dtype bf16` without bf16 instructions): round both
    /// GEMMs' inputs, the normalised rows and the hidden activations, to bf16 (the weights
    /// come rounded); `normed`, when given, is rounded already
    pub round: bool,
}

impl MlpTask<'_> {
    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
    pub(crate) unsafe fn run(&self, j0: usize, j1: usize) {
        self.run_on::<true>(j0, j1)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn run_avx2(&self, j0: usize, j1: usize) {
        self.run_on::<false>(j0, j1)
    }

    #[inline(always)]
    unsafe fn run_on<const WIDE: bool>(&self, j0: usize, j1: usize) {
        let (d, hidden, rows, r0) = (self.d, self.hidden, self.rows, self.r0);
        MLP_BUFFERS.with(|bufs| {
            let (ln, h) = &mut *bufs.borrow_mut();
            let a = match self.normed {
                Some(nm) => nm,
                None => {
                    ln.resize(rows * d, 0.0);
                    layer_norm_rows(&self.x[r0 * d..(r0 + rows) * d], d, self.norm, ln);
                    if self.round {
                        round_bf16_in_place(ln);
                    }
                    &ln[..]
                }
            };
            h.resize(rows * HC, 0.0);
            let hp = h.as_mut_ptr();
            let fc2_panels = d.div_ceil(NR);
            for j in j0..j1 {
                let hc = HC.min(hidden - j * HC);
                let first = j * HC / NR;
                let panels = hc.div_ceil(NR);
                // fc1 for this chunk, then its GELU, into h [rows][HC]
                for q in 0..panels {
                    let p = first + q;
                    let cols = NR.min(hidden - p * NR);
                    let mut fetch = if q + 1 < panels {
                        Prefetch::new(self.fc1.panel(p + 1), d * NR * 4, rows, d)
                    } else {
                        Prefetch::new(self.fc2.panel(0).add(j * HC * NR), hc * NR * 4, rows, d)
                    };
                    let c = hp.add(q * NR);
                    panel_product_on::<WIDE>(
                        a.as_ptr(),
                        d,
                        rows,
                        self.fc1.panel(p),
                        d,
                        c,
                        HC,
                        false,
                        cols,
                        &mut fetch,
                    );
                    let bias = Epilogue::BiasGelu(&self.b1[j * HC..j * HC + hc]);
                    for r in 0..rows {
                        let y = std::slice::from_raw_parts_mut(c.add(r * HC), cols);
                        finish_row(y, bias, HC, r, q * NR);
                        if self.round {
                            round_bf16_in_place(y);
                        }
                    }
                }
                // this chunk's share of fc2: h · fc2[:, chunk]ᵀ, added to the earlier ones
                for p2 in 0..fc2_panels {
                    let cols = NR.min(d - p2 * NR);
                    let mut fetch = if p2 + 1 < fc2_panels {
                        Prefetch::new(
                            self.fc2.panel(p2 + 1).add(j * HC * NR),
                            hc * NR * 4,
                            rows,
                            hc,
                        )
                    } else if j + 1 < j1 {
                        Prefetch::new(self.fc1.panel(first + panels), d * NR * 4, rows, hc)
                    } else {
                        Prefetch::none()
                    };
                    let bp = self.fc2.panel(p2).add(j * HC * NR);
                    let c = self.out.add(p2 * NR);
                    panel_product_on::<WIDE>(hp, HC, rows, bp, hc, c, d, j > j0, cols, &mut fetch);
                }
            }
            if self.finish {
                let ep = Epilogue::BiasResidual {
                    bias: self.b2,
                    residual: self.x,
                };
                for r in 0..rows {
                    let y = std::slice::from_raw_parts_mut(self.out.add(r * d), d);
                    finish_row(y, ep, d, r0 + r, 0);
                }
            }
        });
    }
}

thread_local! {
    /// One thread's q/k/v columns [L][3·dg], merged heads [L][dg] and one head's output
    /// [hd][L] for `AttentionTask`.
    static ATTENTION_BUFFERS: RefCell<(Vec<f32>, Vec<f32>, Vec<f32>)> = const {
        RefCell::new((Vec::new(), Vec::new(), Vec::new()))
    };
}

/// One task of `residual_attention`: one sample's rows through head group `g` of `groups`.
pub(crate) struct AttentionTask<'a> {
    /// this sample's rows [L, D]
    pub x: &'a [f32],
    pub l: usize,
    pub d: usize,
    pub qkv: &'a PackedWeight,
    pub bq: &'a [f32],
    pub heads: usize,
    pub scale: f32,
    pub proj: &'a PackedWeight,
    pub bo: &'a [f32],
    /// this sample's first row in this task's output block, row stride D
    pub out: *mut f32,
    /// whether the task has every head: then add bo and the residual
    pub finish: bool,
    /// a bf16 out-projection on the f32 tile: round the merged heads, its input, to bf16 (the
    /// weight comes rounded)
    pub round: bool,
}

impl AttentionTask<'_> {
    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
    pub(crate) unsafe fn run(&self, g: usize, groups: usize) {
        self.run_on::<true>(g, groups)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn run_avx2(&self, g: usize, groups: usize) {
        self.run_on::<false>(g, groups)
    }

    #[inline(always)]
    unsafe fn run_on<const WIDE: bool>(&self, g: usize, groups: usize) {
        let (l, d) = (self.l, self.d);
        let dg = d / groups;
        let (hd, hg) = (d / self.heads, self.heads / groups);
        let (panels, group_panels) = (d / NR, dg / NR);
        ATTENTION_BUFFERS.with(|bufs| {
            let (qkv, merged, ot) = &mut *bufs.borrow_mut();
            qkv.resize(l * 3 * dg, 0.0);
            merged.resize(l * dg, 0.0);
            ot.resize(hd * l, 0.0);
            // the group's q, k and v columns, side by side as a [L, 3·dg] projection
            for part in 0..3 {
                for q in 0..group_panels {
                    let p = part * panels + g * group_panels + q;
                    let c0 = part * dg + q * NR;
                    let c = qkv.as_mut_ptr().add(c0);
                    let mut fetch = Prefetch::none();
                    panel_product_on::<WIDE>(
                        self.x.as_ptr(),
                        d,
                        l,
                        self.qkv.panel(p),
                        d,
                        c,
                        3 * dg,
                        false,
                        NR,
                        &mut fetch,
                    );
                    let bias = Epilogue::Bias(&self.bq[p * NR..(p + 1) * NR]);
                    for r in 0..l {
                        finish_row(
                            &mut qkv[r * 3 * dg + c0..r * 3 * dg + c0 + NR],
                            bias,
                            3 * dg,
                            r,
                            0,
                        );
                    }
                }
            }
            for h in 0..hg {
                crate::attention::one_head(qkv, ot, l, hg, h, self.scale);
                for i in 0..l {
                    for c in 0..hd {
                        merged[i * dg + h * hd + c] = ot[c * l + i];
                    }
                }
            }
            if self.round {
                round_bf16_in_place(merged);
            }
            // the group's share of the out-projection: its features' rows of the weight
            for p2 in 0..panels {
                let bp = self.proj.panel(p2).add(g * dg * NR);
                let c = self.out.add(p2 * NR);
                let mut fetch = Prefetch::none();
                panel_product_on::<WIDE>(
                    merged.as_ptr(),
                    dg,
                    l,
                    bp,
                    dg,
                    c,
                    d,
                    false,
                    NR,
                    &mut fetch,
                );
            }
            if self.finish {
                let ep = Epilogue::BiasResidual {
                    bias: self.bo,
                    residual: self.x,
                };
                for r in 0..l {
                    finish_row(
                        std::slice::from_raw_parts_mut(self.out.add(r * d), d),
                        ep,
                        d,
                        r,
                        0,
                    );
                }
            }
        });
    }
}

/// `out = x + (Σ_g partial[g] + bias)` row by row, the blocks of `partial` ([groups][M][D])
/// added in order from the first: the order in which a K-blocked tile adds its blocks.
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn add_partials(
    partial: &[f32],
    groups: usize,
    m: usize,
    d: usize,
    x: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    add_partials_on(partial, groups, m, d, x, bias, out)
}

/// As [`add_partials`] on AVX2 + FMA.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn add_partials_avx2(
    partial: &[f32],
    groups: usize,
    m: usize,
    d: usize,
    x: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    add_partials_on(partial, groups, m, d, x, bias, out)
}

#[inline(always)]
fn add_partials_on(
    partial: &[f32],
    groups: usize,
    m: usize,
    d: usize,
    x: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let ep = Epilogue::BiasResidual { bias, residual: x };
    for r in 0..m {
        let y = &mut out[r * d..(r + 1) * d];
        y.copy_from_slice(&partial[r * d..(r + 1) * d]);
        for g in 1..groups {
            let p = &partial[(g * m + r) * d..(g * m + r + 1) * d];
            for (y, &p) in y.iter_mut().zip(p) {
                *y += p;
            }
        }
        finish_row(y, ep, d, r, 0);
    }
}

thread_local! {
    /// One thread's q [L][hd], k [L][hd], logits and probabilities [L][L], a panel
    /// buffer for k, and v as the second product's panels, for `wide_head`.
    static WIDE_HEAD_BUFFERS: RefCell<[Vec<f32>; 6]> = const {
        RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()])
    };
}

/// Head `h` of one sample: `rows` [L, 3D] of the projection without its bias; writes the
/// head's [L, hd] output at `out` (row stride D), columns h·hd.. . With `round`, both products'
/// inputs (q, k, v with the bias, and the probabilities) are rounded to bf16: the bf16 attention
/// of `--dtype bf16` on the f32 tile.
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
pub(crate) unsafe fn wide_head(
    rows: &[f32],
    bias: &[f32],
    l: usize,
    heads: usize,
    h: usize,
    out: *mut f32,
    round: bool,
) {
    wide_head_on::<true>(rows, bias, l, heads, h, out, round)
}

/// As [`wide_head`] on AVX2 + FMA.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn wide_head_avx2(
    rows: &[f32],
    bias: &[f32],
    l: usize,
    heads: usize,
    h: usize,
    out: *mut f32,
    round: bool,
) {
    wide_head_on::<false>(rows, bias, l, heads, h, out, round)
}

#[inline(always)]
unsafe fn wide_head_on<const WIDE: bool>(
    rows: &[f32],
    bias: &[f32],
    l: usize,
    heads: usize,
    h: usize,
    out: *mut f32,
    round: bool,
) {
    let d = bias.len() / 3;
    let hd = d / heads;
    let v_panels = hd.div_ceil(NR);
    WIDE_HEAD_BUFFERS.with(|bufs| {
        let [q, k, logits, probs, kpanel, vpanels] = &mut *bufs.borrow_mut();
        q.resize(l * hd, 0.0);
        k.resize(l * hd, 0.0);
        logits.resize(l * l, 0.0);
        probs.resize(l * l, 0.0);
        let kp = aligned(kpanel, hd * NR);
        let vp = aligned(vpanels, v_panels * l * NR);
        let (qo, ko, vo) = (h * hd, d + h * hd, 2 * d + h * hd);
        let add = |dst: &mut [f32], src: &[f32], b: &[f32]| {
            for ((o, &x), &b) in dst.iter_mut().zip(src).zip(b) {
                *o = x + b;
            }
            if round {
                round_bf16_in_place(dst);
            }
        };
        for r in 0..l {
            let row = &rows[r * 3 * d..(r + 1) * 3 * d];
            add(
                &mut q[r * hd..(r + 1) * hd],
                &row[qo..qo + hd],
                &bias[qo..qo + hd],
            );
            add(
                &mut k[r * hd..(r + 1) * hd],
                &row[ko..ko + hd],
                &bias[ko..ko + hd],
            );
            // p·v as x·Wᵀ takes W = vᵀ, whose packed panels are v's own rows: [L][64]
            for p in 0..v_panels {
                let (c0, cols) = (p * NR, NR.min(hd - p * NR));
                let dst = &mut vp[(p * l + r) * NR..(p * l + r + 1) * NR];
                add(
                    &mut dst[..cols],
                    &row[vo + c0..vo + c0 + cols],
                    &bias[vo + c0..vo + c0 + cols],
                );
                dst[cols..].fill(0.0);
            }
        }
        let mut none = Prefetch::none();
        // logits [L][L] = q · kᵀ, one panel of 64 keys at a time
        for p in 0..l.div_ceil(NR) {
            let (c0, cols) = (p * NR, NR.min(l - p * NR));
            if WIDE {
                pack_panel(k, hd, c0, cols, kp);
            } else {
                pack_panel_avx2(k, hd, c0, cols, kp);
            }
            let c = logits.as_mut_ptr().add(c0);
            panel_product_on::<WIDE>(
                q.as_ptr(),
                hd,
                l,
                kp.as_ptr(),
                hd,
                c,
                l,
                false,
                cols,
                &mut none,
            );
        }
        softmax_rows(probs, logits, l);
        if round {
            round_bf16_in_place(probs);
        }
        // out [L][hd] = probs · v
        for p in 0..v_panels {
            let (c0, cols) = (p * NR, NR.min(hd - p * NR));
            let bp = vp[p * l * NR..].as_ptr();
            let c = out.add(h * hd + c0);
            panel_product_on::<WIDE>(probs.as_ptr(), l, l, bp, l, c, d, false, cols, &mut none);
        }
    });
}
