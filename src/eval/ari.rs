//! FG-ARI: the adjusted Rand index between a true segmentation and the one a slot model
//! predicts, over the pixels whose true label is foreground (the background label excluded), the
//! predicted label of a pixel being the slot whose mask is largest there.
//!
//! The index is computed exactly as scikit-learn's `adjusted_rand_score` does: from the pair
//! confusion counts (ordered pairs), in exact integer arithmetic, with the same two roundings at
//! the end, and the same special case (no pair split one way but joined the other — which covers
//! empty inputs, one cluster on both sides and every point alone on both sides — gives 1.0).
//! tests/eval_ari.rs holds it to scikit-learn's values (fixtures/ari/cases.json, made by
//! tests/reference/make_ari_fixtures.py) to 1e-12.

use crate::error::{bail, ensure, Result};
use ndarray::{Array3, ArrayView2, ArrayView3, ArrayView4, Axis};

/// The true label that FG-ARI leaves out (the ground-truth side files' background id,
/// docs/formats.md §8).
pub(crate) const BACKGROUND: u8 = 0;

/// The sums of squares the index is made of: over the contingency table's cells, its row sums
/// (true clusters) and its column sums (predicted clusters), and the number of points.
struct PairCounts {
    n: u128,
    cells: u128,
    rows: u128,
    cols: u128,
}

impl PairCounts {
    /// scikit-learn's `adjusted_rand_score` on these counts (its `pair_confusion_matrix`, then
    /// `2.0 * (tp * tn - fn * fp) / ((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn))` with
    /// Python's exact integers; the two float conversions round the same way here).
    fn ari(&self) -> Result<f64> {
        let big = |v: u128| i128::try_from(v).ok();
        let (Some(n), Some(cells), Some(rows), Some(cols)) =
            (big(self.n), big(self.cells), big(self.rows), big(self.cols))
        else {
            bail!("adjusted Rand index: too many points");
        };
        let exact = || -> Option<(i128, i128, i128)> {
            let tp = cells - n;
            let fp = cols - cells;
            let fn_ = rows - cells;
            let tn = n.checked_mul(n)? - fp - fn_ - cells;
            let num = tp.checked_mul(tn)?.checked_sub(fn_.checked_mul(fp)?)?;
            let den = (tp + fn_)
                .checked_mul(fn_ + tn)?
                .checked_add((tp + fp).checked_mul(fp + tn)?)?;
            Some((fp + fn_, num, den))
        };
        let Some((disagreeing, num, den)) = exact() else {
            bail!(
                "adjusted Rand index: {} points overflow the exact pair counts",
                self.n
            );
        };
        if disagreeing == 0 {
            return Ok(1.0);
        }
        Ok(2.0 * (num as f64) / (den as f64))
    }
}

/// Σ c² over the lengths of the runs of equal values in a sorted slice.
fn sum_sq_runs<T: PartialEq>(sorted: &[T]) -> u128 {
    sorted
        .chunk_by(|a, b| a == b)
        .map(|run| (run.len() as u128).pow(2))
        .sum()
}

/// The adjusted Rand index of two labelings of the same points, as scikit-learn's
/// `adjusted_rand_score(labels_true, labels_pred)` (any label values; only equality counts).
pub fn adjusted_rand_index<A, B>(labels_true: &[A], labels_pred: &[B]) -> Result<f64>
where
    A: Ord + Copy,
    B: Ord + Copy,
{
    ensure!(
        labels_true.len() == labels_pred.len(),
        "adjusted Rand index: {} true labels but {} predicted ones",
        labels_true.len(),
        labels_pred.len()
    );
    let mut pairs: Vec<(A, B)> = labels_true
        .iter()
        .copied()
        .zip(labels_pred.iter().copied())
        .collect();
    pairs.sort_unstable();
    let mut t = labels_true.to_vec();
    t.sort_unstable();
    let mut p = labels_pred.to_vec();
    p.sort_unstable();
    PairCounts {
        n: labels_true.len() as u128,
        cells: sum_sq_runs(&pairs),
        rows: sum_sq_runs(&t),
        cols: sum_sq_runs(&p),
    }
    .ari()
}

/// Bilinear taps (align_corners=False, no antialias) from `g` source pixels to `out`
/// (docs/videosaur.md §3.9): per output pixel (first tap, second tap, weight of the second).
pub(crate) fn bilinear_taps(g: usize, out: usize) -> Vec<(usize, usize, f32)> {
    (0..out)
        .map(|i| {
            let x = ((i as f64 + 0.5) * g as f64 / out as f64 - 0.5).max(0.0);
            let i0 = (x.floor() as usize).min(g - 1);
            let i1 = (i0 + 1).min(g - 1);
            (i0, i1, (x - i0 as f64) as f32)
        })
        .collect()
}

/// Slot masks on the encoder's patch grid [N, gh, gw] resized to the image, [N, h, w]: bilinear,
/// align_corners=False, no antialias, as the public code resizes masks for display and probing
/// (docs/videosaur.md §3.9) and PyTorch's `F.interpolate(mode="bilinear")` does. FG-ARI of an
/// encoder's masks against a side file's masks is taken on these (docs/protocol.md §3.5).
pub fn upsample_masks(masks: ArrayView3<f32>, h: usize, w: usize) -> Result<Array3<f32>> {
    let (n, gh, gw) = masks.dim();
    ensure!(
        gh > 0 && gw > 0 && h > 0 && w > 0,
        "upsample_masks: empty grid {gh}×{gw} or target {h}×{w}"
    );
    let (ty, tx) = (bilinear_taps(gh, h), bilinear_taps(gw, w));
    Ok(Array3::from_shape_fn((n, h, w), |(s, y, x)| {
        let ((y0, y1, wy), (x0, x1, wx)) = (ty[y], tx[x]);
        let top = masks[(s, y0, x0)] * (1.0 - wx) + masks[(s, y0, x1)] * wx;
        let bottom = masks[(s, y1, x0)] * (1.0 - wx) + masks[(s, y1, x1)] * wx;
        top * (1.0 - wy) + bottom * wy
    }))
}

/// The predicted segmentation of per-slot masks [N, H, W]: per pixel the slot with the largest
/// mask value, the first one on ties (as `numpy.argmax`). Non-finite values are refused.
pub fn argmax_slots(masks: ArrayView3<f32>) -> Result<ndarray::Array2<u32>> {
    let (n, h, w) = masks.dim();
    ensure!(n > 0, "slot masks: no slots");
    if let Some(((s, y, x), v)) = masks.indexed_iter().find(|(_, v)| !v.is_finite()) {
        bail!("slot masks: slot {s} holds {v} at row {y}, column {x}");
    }
    Ok(ndarray::Array2::from_shape_fn((h, w), |(y, x)| {
        let mut best = 0;
        for s in 1..n {
            if masks[(s, y, x)] > masks[(best, y, x)] {
                best = s;
            }
        }
        best as u32
    }))
}

/// FG-ARI of one frame: the adjusted Rand index between `true_mask` [H, W] and the arg-max of
/// `slot_masks` [N, H, W] over the pixels whose true label is not `BACKGROUND`. A frame with
/// no foreground pixel scores 1.0 (scikit-learn's value for two empty labelings).
pub fn fg_ari(true_mask: ArrayView2<u8>, slot_masks: ArrayView3<f32>) -> Result<f64> {
    let (n, h, w) = slot_masks.dim();
    ensure!(
        true_mask.dim() == (h, w),
        "FG-ARI: true mask is {:?} but the slot masks are {h}×{w}: resize one to the other first",
        true_mask.dim()
    );
    let pred = argmax_slots(slot_masks)?;
    // a dense contingency table: true ids are u8, slots few
    let mut table = vec![0u64; 256 * n];
    for (t, p) in true_mask.iter().zip(pred.iter()) {
        if *t != BACKGROUND {
            table[*t as usize * n + *p as usize] += 1;
        }
    }
    let sq = |c: u64| (c as u128).pow(2);
    let (mut cells, mut rows, mut total) = (0u128, 0u128, 0u64);
    let mut col_sums = vec![0u64; n];
    for row in table.chunks(n) {
        let r: u64 = row.iter().sum();
        rows += sq(r);
        total += r;
        for (s, c) in row.iter().enumerate() {
            cells += sq(*c);
            col_sums[s] += c;
        }
    }
    PairCounts {
        n: total as u128,
        cells,
        rows,
        cols: col_sums.into_iter().map(sq).sum(),
    }
    .ari()
}

/// FG-ARI over a clip or batch of frames.
#[derive(Debug, Clone, PartialEq)]
pub struct FgAriFrames {
    /// One value per frame, in order.
    pub per_frame: Vec<f64>,
    /// Their mean (frames without foreground count, at 1.0).
    pub mean: f64,
    /// How many frames had no foreground pixel (and so scored 1.0 whatever the slots).
    pub empty_frames: usize,
}

/// [`fg_ari`] of every frame of `true_masks` [T, H, W] against `slot_masks` [T, N, H, W], and
/// their mean.
pub fn fg_ari_frames(
    true_masks: ArrayView3<u8>,
    slot_masks: ArrayView4<f32>,
) -> Result<FgAriFrames> {
    let t = true_masks.dim().0;
    ensure!(t > 0, "FG-ARI: no frames");
    ensure!(
        slot_masks.dim().0 == t,
        "FG-ARI: {t} true masks but {} frames of slot masks",
        slot_masks.dim().0
    );
    let per_frame = true_masks
        .axis_iter(Axis(0))
        .zip(slot_masks.axis_iter(Axis(0)))
        .enumerate()
        .map(|(i, (m, s))| fg_ari(m, s).map_err(|e| e.context(format!("frame {i}"))))
        .collect::<Result<Vec<_>>>()?;
    let empty_frames = true_masks
        .axis_iter(Axis(0))
        .filter(|m| m.iter().all(|v| *v == BACKGROUND))
        .count();
    Ok(FgAriFrames {
        mean: per_frame.iter().sum::<f64>() / t as f64,
        per_frame,
        empty_frames,
    })
}
