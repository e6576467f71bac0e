//! Inputs: clips for the encoder, preprocessing, (later) LIBERO demo files.

pub mod clip;
pub mod extract;
pub mod libero;
pub mod preprocess;
pub mod synth;
