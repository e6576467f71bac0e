//! Inputs: LIBERO demo files (reader, synthetic writer and its ground-truth side files, `truth`),
//! the extraction job and the reader of its output folder (`slots`), the robomimic sidecars of
//! extracted slots (`robomimic`), clips, preprocessing; and which synthetic demos serve which role
//! of a study (`splits`).

pub mod clip;
pub mod extract;
pub mod libero;
pub mod lock;
pub mod preprocess;
pub mod robomimic;
pub mod slots;
pub mod splits;
pub mod synth;
pub mod truth;
