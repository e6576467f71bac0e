//! Semantic fidelity (docs/protocol.md §1.3, §3.4; the paper's Figure 3): the LIBERO task-match
//! benchmark, the training of its ALOE head on ground-truth slots (`aloe train`), and the
//! horizon sweep that feeds partly predicted trajectories to the frozen head (`sweep`).

pub mod benchmark;
pub mod head;
pub mod sweep;
pub mod train;
