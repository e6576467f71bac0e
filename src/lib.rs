//! libero-jepa: run and fine-tune object-centric JEPA world models (a frozen VideoSAUR slot
//! encoder over DINOv2, and a C-JEPA-style action-conditioned predictor) on candle.
//!
//! One module per concern: `checkpoint` (the exported file format), `models`, `data`,
//! `eval`,
//! `report`, `finetune`, `train`. The `ljepa` binary (src/bin/ljepa/) owns the command line.

pub mod checkpoint;
pub mod data;
pub mod device;
pub mod eval;
pub mod finetune;
pub mod models;
pub mod progress;
pub mod report;
pub mod train;
pub mod util;
