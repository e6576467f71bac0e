//! Optimal assignment (the `lapjv` crate, Jonker-Volgenant) and slot matching on top of it.
//!
//! `linear_sum_assignment` follows scipy's function of that name: it minimises the total cost of
//! a rectangular matrix and returns the matched (row, column) pairs sorted by row. Slot matching
//! uses squared-L2 cost over D (C-JEPA's rollout reordering, docs/cjepa.md §2.1) or 1 − cos (the
//! cos@k metric, docs/protocol.md §3.3).

use crate::error::{bail, ensure, Result};
use candle_core::{DType, Tensor, D};
use ndarray::Array2;

use crate::models::ops::fixed_shape;

/// Minimum-cost assignment of a `rows × cols` row-major cost matrix. Returns `min(rows, cols)`
/// pairs `(row, col)` sorted by row, like scipy's `linear_sum_assignment`.
pub fn linear_sum_assignment(
    cost: &[f64],
    rows: usize,
    cols: usize,
) -> Result<Vec<(usize, usize)>> {
    ensure!(
        cost.len() == rows * cols,
        "cost matrix has {} values, expected {rows} × {cols}",
        cost.len()
    );
    if rows == 0 || cols == 0 {
        return Ok(vec![]);
    }
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        bail!(
            "cost matrix holds a non-finite value ({} at row {}, column {})",
            cost[i],
            i / cols,
            i % cols
        );
    }
    // lapjv wants a square matrix: pad with zero-cost dummy rows or columns, which cannot
    // change which real pairs are optimal.
    let n = rows.max(cols);
    let mut m = Array2::<f64>::zeros((n, n));
    for r in 0..rows {
        for c in 0..cols {
            m[(r, c)] = cost[r * cols + c];
        }
    }
    let (row_to_col, _) = lapjv::lapjv(&m).map_err(|e| crate::error::err!("lapjv failed: {e}"))?;
    Ok((0..rows)
        .filter_map(|r| {
            let c = row_to_col[r];
            (c < cols).then_some((r, c))
        })
        .collect())
}

/// Total cost of an assignment.
pub fn assignment_cost(cost: &[f64], cols: usize, pairs: &[(usize, usize)]) -> f64 {
    pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
}

/// Which slot cost to match on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlotCost {
    /// Σ_d (a − b)² (C-JEPA's reordering and Hungarian loss).
    SquaredL2,
    /// 1 − cos(a, b) (cos@k).
    Cosine,
}

/// Pairwise cost between the slots of `a` [B,N,D] and `b` [B,M,D]: [B,N,M], computed as the
/// direct difference (not ‖a‖² + ‖b‖² − 2ab, which can go negative through cancellation).
pub fn slot_cost(a: &Tensor, b: &Tensor, kind: SlotCost) -> Result<Tensor> {
    let (ba, _, da) = a.dims3()?;
    let (bb, _, db) = b.dims3()?;
    ensure!(
        ba == bb && da == db,
        "slot sets have shapes {:?} and {:?}; batch and D must agree",
        a.dims(),
        b.dims()
    );
    Ok(match kind {
        SlotCost::SquaredL2 => a
            .unsqueeze(2)?
            .broadcast_sub(&b.unsqueeze(1)?)?
            .sqr()?
            .sum(D::Minus1)?,
        SlotCost::Cosine => {
            let unit = |x: &Tensor| -> candle_core::Result<Tensor> {
                let n = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-8)?;
                x.broadcast_div(&n)
            };
            let cos = fixed_shape::matmul(&unit(a)?, &unit(b)?.t()?)?;
            (1.0 - cos)?
        }
    })
}

/// For each batch element, the permutation `perm` with `b[perm[i]]` matched to `a[i]`
/// (`a` [B,N,D] the reference order, `b` [B,N,D] the slots to reorder).
pub fn match_slots(a: &Tensor, b: &Tensor, kind: SlotCost) -> Result<Vec<Vec<usize>>> {
    let (_, n, _) = a.dims3()?;
    let (_, m, _) = b.dims3()?;
    ensure!(
        n == m,
        "cannot match {n} slots to {m}: reordering needs equal slot counts"
    );
    let cost = slot_cost(a, b, kind)?.to_dtype(DType::F64)?;
    let cost = cost.to_vec3::<f64>()?;
    cost.iter()
        .map(|c| {
            let flat: Vec<f64> = c.iter().flatten().copied().collect();
            Ok(linear_sum_assignment(&flat, n, n)?
                .into_iter()
                .map(|(_, col)| col)
                .collect())
        })
        .collect()
}

/// Reorders the slot axis (axis 2) of `x` [B,T,N,D] per batch element: out[b,t,i] = x[b,t,perm_b[i]].
pub fn permute_slots(x: &Tensor, perms: &[Vec<usize>]) -> Result<Tensor> {
    let (b, t, n, d) = x.dims4()?;
    ensure!(
        perms.len() == b,
        "{} permutations for a batch of {b}",
        perms.len()
    );
    let mut idx = Vec::with_capacity(b * t * n * d);
    for p in perms {
        ensure!(p.len() == n, "a permutation of {} slots for {n}", p.len());
        for _ in 0..t {
            for &j in p {
                idx.extend(std::iter::repeat_n(j as u32, d));
            }
        }
    }
    let idx = Tensor::from_vec(idx, (b, t, n, d), x.device())?;
    Ok(x.contiguous()?.gather(&idx, 2)?)
}
