//! The action-sensitivity report (docs/protocol.md §3.3): statistics, plots, tables.

pub mod action_sensitivity;
pub mod plot;
pub mod stats;
