//! Model definitions, one file per model, parameter paths mirroring the PyTorch names.
//!
//! Layers, in import order: `ops` (the candle adaptors of the `ljepa_kernels` kernels), `layers`
//! (building blocks shared by the models, and the dropout keep-mask sources), then the models
//! (`dinov2`, `videosaur`, `cjepa`, and `aloe`: SlotFormer's ALOE question-answering head).
//! Every module names its two paths alike: `forward` is the differentiable (training) path,
//! `forward_inference` the fused inference path without a backward.

pub mod aloe;
pub mod cjepa;
pub mod dinov2;
pub mod layers;
pub mod ops;
pub mod videosaur;

/// `return Err(candle_core::Error::Msg(format!(..)))`: how the models refuse their inputs, in
/// candle's error type (the models' one; the library's [`crate::error::Error`] at the edges,
/// loading files included).
/// Unlike `candle_core::bail!` it records no backtrace, so a message reads the same whatever
/// `RUST_BACKTRACE` says.
macro_rules! bail {
    ($($arg:tt)+) => {
        return Err(candle_core::Error::Msg(format!($($arg)+)))
    };
}

/// [`bail!`] unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($arg:tt)+) => {
        if !$cond {
            $crate::models::bail!($($arg)+)
        }
    };
}
pub(crate) use {bail, ensure};
