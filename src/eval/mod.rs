//! Evaluation machinery over in-memory tensors: optimal slot matching and the autoregressive
//! rollout engine of docs/protocol.md §3.

pub mod hungarian;
pub mod rollout;
pub mod windows;
