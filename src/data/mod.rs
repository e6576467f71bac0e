//! Inputs: LIBERO demo files (reader, synthetic writer), the extraction job, clips, preprocessing.

pub mod clip;
pub mod extract;
pub mod h5;
pub mod libero;
pub mod preprocess;
pub mod synth;
