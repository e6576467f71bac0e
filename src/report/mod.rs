//! The action-sensitivity report (docs/protocol.md §3.3): statistics, plots, tables; and the
//! qualitative rollout figure (docs/figures.md).

pub mod action_sensitivity;
pub mod figures;
pub mod plot;
pub mod stats;
