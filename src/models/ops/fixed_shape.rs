//! Matrix products in shapes that do not depend on the batch, where candle's matmul computes
//! them (a GPU; the CPU under `LJEPA_KERNELS=candle`).
//!
//! cuBLAS, like the `gemm` crate on the CPU, picks its kernel — tile sizes, how the K sum is
//! split and blocked — from the product's shape. A sample's rows inside a batch of 32 are then
//! summed in another order than the same rows alone, and `--batch` moves numbers in their last
//! bits. Within one shape and one layout the order is the same for every row, whatever its
//! position and whatever the other rows hold (measured on the `gemm` crate: every row of a
//! 512-row product bit-equal to the same row at the top of another, docs/kernels.md §5), so
//! here every product is cut into blocks of one fixed size — `ROW_BLOCK` rows of a 2-D
//! product, `BATCH_BLOCK` matrices of a batched one — the last block padded with zeros, each
//! block one candle matmul, the pieces put back together and the padding dropped. On the CPU
//! kernels of `ljepa_kernels` this module is not used: their sums do not depend on the row
//! count (docs/kernels.md §5), and the products that still go to candle there keep candle's one
//! call.

use candle_core::{Result, Tensor};

use super::kernels_run_on;

/// Rows per block of a 2-D product off the kernels: two frames' tokens (197 each) or eleven
/// predictor windows (45 rows each) per launch, and a single window padded 11-fold. Chosen, not
/// tuned: what a block costs on a GPU against one call is what the device check's `block_cost`
/// measures (on this CPU through candle's ops: README, "The GPU's ops, checked on the CPU").
pub(crate) const ROW_BLOCK: usize = 512;

/// Matrices per block of a batched product off the kernels (along its first dimension: the
/// samples of an attention product, each with all of its heads).
pub(crate) const BATCH_BLOCK: usize = 16;

/// `a · b` as candle's matmul computes it, except off the kernels of `ljepa_kernels` (see the
/// module note), where it runs in blocks of one fixed shape: a 2-D `a` [M, K] with a 2-D `b`
/// [K, N] in blocks of `ROW_BLOCK` rows of `a`; batched operands [G, .., M, K] · [G, .., K,
/// N] in blocks of `BATCH_BLOCK` along G. Differentiable (narrow, zero padding and cat are).
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if kernels_run_on(a.device()) {
        return a.matmul(b);
    }
    in_blocks(a, b)
}

/// [`matmul`]'s blocks, on any device.
pub(super) fn in_blocks(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let block = if a.rank() == 2 {
        ROW_BLOCK
    } else {
        BATCH_BLOCK
    };
    let n = a.dim(0)?;
    // cut operands contiguous first, so that every block — the padded last one too — has one
    // layout (a transposed view and a copy of it would take different kernels); a shared 2-D b
    // is the same for every block as it is (a weight's transpose stays a view)
    let a = a.contiguous()?;
    let b = if b.rank() == 2 {
        b.clone()
    } else {
        b.contiguous()?
    };
    let shared = b.rank() == 2;
    // block i of t: a view where it is whole, a zero-padded copy of the rest at the end (only
    // the tail is copied)
    let cut = |t: &Tensor, i: usize| -> Result<Tensor> {
        let len = block.min(n - i * block);
        let part = t.narrow(0, i * block, len)?;
        if len == block {
            Ok(part)
        } else {
            part.pad_with_zeros(0, 0, block - len)
        }
    };
    let out = (0..n.div_ceil(block).max(1))
        .map(|i| {
            let bi = if shared { b.clone() } else { cut(&b, i)? };
            cut(&a, i)?.matmul(&bi)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&out, 0)?.narrow(0, 0, n)
}

/// `x·Wᵀ + b` for an `nn.Linear` (weight [out, in]) and x [.., in]: candle's `Linear` on the
/// kernels' CPU (its numbers unchanged), elsewhere [`super::matmul_wt`]'s fixed-shape blocks.
pub(crate) fn linear(x: &Tensor, lin: &candle_nn::Linear) -> Result<Tensor> {
    use candle_nn::Module;
    if kernels_run_on(x.device()) {
        return lin.forward(x);
    }
    let y = super::matmul_wt(x, lin.weight())?;
    match lin.bias() {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}
