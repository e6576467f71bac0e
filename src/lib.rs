//! libero-jepa: run and fine-tune object-centric JEPA world models (a frozen VideoSAUR slot
//! encoder over DINOv2, and a C-JEPA-style action-conditioned predictor) on candle.
//!
//! One module per concern: `checkpoint` (the exported file format), `error` (the kinds of
//! failure the boundaries map), `formats`
//! (every file kind, format version and metadata key), `models`, `data`,
//! `eval`, `planning` (the C-JEPA planning cost, CEM, offline and closed-loop evaluation),
//! `report`, `finetune`, `train`, `task_match` (the ALOE head and the horizon sweep). The `ljepa` binary (src/bin/ljepa/) owns the command line.

// Only the kernel crate (crates/ljepa-kernels) uses `unsafe`. `deny` rather than `forbid`
// because ndarray's `s!` macro expands to an `#[allow(unsafe_code)]`, which `forbid` rejects;
// no `unsafe` is written in this crate.
#![deny(unsafe_code)]

pub mod checkpoint;
pub mod data;
pub mod device;
pub mod error;
pub mod eval;
pub mod finetune;
pub mod formats;
pub mod models;
pub mod planning;
pub mod progress;
pub mod report;
pub mod task_match;
pub mod train;
pub mod util;
