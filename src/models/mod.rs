//! Model definitions, one file per model, parameter paths mirroring the PyTorch names.

pub mod cjepa;
pub mod dinov2;
pub mod layers;
pub mod ops;
pub mod small_attention;
pub mod small_gemm;
pub mod train_ops;
pub mod videosaur;
