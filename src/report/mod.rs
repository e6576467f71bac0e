//! The action-sensitivity report (docs/protocol.md §3.3): statistics, plots, tables; and the
//! qualitative rollout figure (docs/figures.md); the study's comparison of recipes over seeds.

pub mod action_sensitivity;
pub mod figures;
pub mod plot;
pub mod stats;
pub mod study;
