//! The candle adaptors of the kernels in `ljepa_kernels`: every custom op, every fallback to
//! candle's own ops, and the weight packs tied to a tensor id, in one place. The kernels take
//! slices; this module takes tensors, checks shapes, reaches the storage and picks the path.
//!
//! * `inference.rs`: element-wise and attention ops without a backward (GELU, bias + GELU,
//!   softmax, bias + residual, the head split, packed (optionally key-masked) and wide-head
//!   attention);
//! * `fixed_shape.rs`: candle's matmul in blocks of one shape, where it runs (a GPU), so that
//!   a sample's numbers do not depend on its batch;
//! * `linear.rs`: `x·Wᵀ` with its epilogues, the weight packs ([`WeightPack`]), and the fused
//!   MLP and attention halves of a block;
//! * `train.rs`: the training ops, each with its backward.
//!
//! Every op runs its kernel on f32 (training: f32 and f64) CPU tensors and falls back to
//! candle's own ops on other devices and dtypes (the CUDA build). `LJEPA_GEMM=crate` switches
//! the inference matmuls from the small AVX-512 GEMM to the `gemm` crate (to measure the two
//! against each other); `LJEPA_KERNELS=candle` turns every kernel off and runs candle's ops on
//! the CPU too — the ops the CUDA build runs on a GPU, so that path can be held to the fixtures
//! on a machine without one (`kernels_run_on`). Imports run downward only: the kernels below,
//! the layers and models above (docs/kernels.md).

use candle_core::{bail, CpuStorage, Device, Layout, Result, Storage, Tensor, WithDType};

pub mod fixed_shape;
mod inference;
mod linear;
mod precision;
pub mod train;

#[cfg(test)]
mod tests;

pub use inference::{
    add_bias_residual_inference, bias_gelu_erf_inference, gelu_erf_inference, key_padding_bias,
    layer_norm_inference, packed_attention_inference, packed_attention_masked_inference,
    packed_attention_masked_reference, packed_attention_reference, softmax_last_dim_inference,
    split_heads_bias_inference, wide_head_attention_inference,
};
pub use linear::{
    matmul_wt, matmul_wt_inference, packed_linear_inference, residual_attention_inference,
    residual_mlp_inference, After, WeightPack,
};
pub use precision::{bf16_rounded, Precision};

/// Whether the kernels of `ljepa_kernels` run on tensors on `dev`: on the CPU, unless
/// `LJEPA_KERNELS=candle` asks for candle's own ops there as well. Those are the ops every other
/// device runs (the GPU's bf16 products included), so with it a CPU-only machine checks the path
/// the CUDA build takes. Its numbers are candle's, its products in blocks of one shape
/// ([`fixed_shape`]) so that they do not depend on the batch there either.
pub(crate) fn kernels_run_on(dev: &Device) -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    dev.is_cpu()
        && !*OFF.get_or_init(|| std::env::var("LJEPA_KERNELS").is_ok_and(|v| v == "candle"))
}

/// Which matmul the f32 CPU inference paths use: the small GEMM of `ljepa_kernels::gemm` where
/// the CPU runs it (AVX-512, or AVX2 + FMA), unless `LJEPA_GEMM=crate` asks for the `gemm` crate
/// (to measure the two against each other; its numbers depend on the row count, so `--batch`
/// can change them there).
fn use_small_gemm() -> bool {
    static USE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *USE.get_or_init(|| {
        ljepa_kernels::gemm::small_gemm_available()
            && std::env::var("LJEPA_GEMM").map_or(true, |v| v != "crate")
    })
}

// ------------------------------------------------------------------------------------------------
// Storage access: one set for every op here (each op takes contiguous inputs)

/// The values of a contiguous input `v` with layout `l` of the op `op`. Every op of this module
/// reads its inputs through here, so with `LJEPA_KERNELS=candle` one that was reached all the
/// same fails, as it would on a GPU (where candle has no version of it), instead of quietly
/// running on the CPU and making that route's checks pass for a path a GPU cannot take.
fn contiguous<'a, T>(op: &str, v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    if !kernels_run_on(&Device::Cpu) {
        bail!("{op}: a kernel of ljepa_kernels was reached with LJEPA_KERNELS=candle (a GPU has none)")
    }
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{op}: contiguous inputs only"),
    }
}

/// The values of a contiguous CPU input of dtype `T` of the op `op`.
fn cpu_values<'a, T: WithDType>(op: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let Ok(v) = T::cpu_storage_as_slice(s) else {
        bail!("{op}: {:?} inputs only", T::DTYPE)
    };
    contiguous(op, v, l)
}

/// The values behind a (contiguous) tensor's storage guard, which must be on the CPU.
fn storage_values<'a, T: WithDType>(op: &str, s: &'a Storage, l: &Layout) -> Result<&'a [T]> {
    let Storage::Cpu(cpu) = s else {
        bail!("{op}: CPU tensors only")
    };
    cpu_values(op, cpu, l)
}

/// Runs `f` on the values of a CPU tensor (made contiguous first).
fn with_values<T: WithDType, R>(
    op: &str,
    t: &Tensor,
    f: impl FnOnce(&[T]) -> Result<R>,
) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    f(storage_values(op, &s, l)?)
}
