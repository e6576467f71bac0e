//! Evaluation machinery over in-memory tensors: optimal slot matching, the autoregressive
//! rollout engine of docs/protocol.md §3, and the FG-ARI of predicted slot masks against the
//! synthetic scene's ground truth (`ari`), and the horizons a report reads (`horizons`, checked once).

pub mod ari;
pub mod horizons;
pub mod hungarian;
pub mod rollout;
pub mod windows;
