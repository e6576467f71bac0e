//! f32 `x·Wᵀ` (+ an epilogue) for the inference paths on CPUs with AVX-512 (or AVX2 + FMA, the
//! same tile on 8 lanes), written for the short activations of a batch-1 rollout (72 rows of
//! 128 features).
//!
//! Why not `gemm`: it packs the right-hand side on every call, and an `nn.Linear` weight
//! [out, in] is that side *transposed*, so its packing is a strided scalar gather: 26 % of a
//! batch-1 predictor forward in `perf`, beside 33 % in the microkernel. Keeping transposed
//! copies of the weights (so `gemm` reads them unpacked) moved the cost into its microkernel
//! instead (benches/README.md). Here a panel of 64 weight rows is transposed with 16×16
//! register transposes into a 64-byte aligned [K][64] buffer that stays in L1/L2 while every
//! row block of x runs over it, so the weights are read once per call in their own layout and
//! nothing needs caching (a fine-tuned model's weights change between calls). The next panel is
//! prefetched while one computes: packing reads a panel as 16 short strided streams, which the
//! hardware prefetcher does not follow, and at batch 1 the 13.5 MB of predictor weights come
//! from L3 on every forward.
//!
//! Register tile: 6 rows × 64 columns = 24 zmm accumulators, 4 for the panel, 1 broadcast (of
//! 32); the k loop is unrolled by 4. (12 × 32 measured slower: 12 broadcasts per 24 FMAs and
//! more address arithmetic.) K is blocked by 256. The epilogue (bias, bias + erf-GELU, bias +
//! residual) runs on each finished panel's rows while they are in cache, instead of a second
//! pass over the output. Work is split over rayon's pool by column panels (and by row chunks
//! when there are many rows); every output element is computed by one task in one fixed order,
//! so results do not depend on the thread count.
//!
//! Files, each using only those after it: `bf16/` (the bf16 GEMM and blocks), `fused.rs` (the
//! fused blocks on the f32 tiles: the MLP half, the attention half, wide-head attention),
//! `tile.rs` (the f32 GEMM's entry and task split), `x86/` (the register tile's intrinsics),
//! `epilogue/` (what is applied to each finished row), `panels/` (the operands: the packed
//! weights' layout, the tile's sizes, the split into tasks, the transposes), and `fallback.rs`
//! (the `gemm` crate, where this kernel does not run). This file only gathers them.

pub mod bf16;
mod epilogue;
pub mod fallback;
mod fused;
mod panels;
#[cfg(test)]
mod tests;
mod tile;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use bf16::{
    bf16_bits, gemm_wt_bf16, residual_attention_bf16, residual_mlp_bf16, round_bf16,
    wide_head_attention_bf16, Bf16Kernel, PackedWeightBf16,
};
pub use epilogue::Epilogue;
pub use fallback::{gemm_crate_wt, GEMM_CRATE_COL_BLOCK, GEMM_CRATE_ROW_BLOCK};
pub use fused::{residual_attention, residual_mlp, wide_head_attention};
pub use panels::{small_gemm_available, transpose, PackedWeight, Weights};
pub use tile::gemm_wt;
