//! Model definitions, one file per model, parameter paths mirroring the PyTorch names.
//!
//! Layers, in import order: `ops` (the candle adaptors of the `ljepa_kernels` kernels), `layers`
//! (building blocks shared by the models), then the models (`dinov2`, `videosaur`, `cjepa`).
//! Every module names its two paths alike: `forward` is the differentiable (training) path,
//! `forward_inference` the fused inference path without a backward.

pub mod cjepa;
pub mod dinov2;
pub mod layers;
pub mod ops;
pub mod videosaur;
