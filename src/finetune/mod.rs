//! `ljepa finetune`: fine-tuning an exported C-JEPA predictor on extracted slots with the
//! paper's contrastive action loss and its baselines (docs/protocol.md §4), on the model-independent
//! training infrastructure of [`crate::train`].

pub mod config;
pub mod data;
pub mod eval;
pub mod loss;
pub mod run;
