//! Training infrastructure that does not depend on any particular model: AdamW with groups and
//! saveable state, learning-rate schedules, EMA, the seeded training RNG, JSONL metrics,
//! training checkpoints in the export format, and a generic loop that resumes exactly.

pub mod checkpoint;
pub mod ema;
pub mod metrics;
pub mod optim;
pub mod rng;
pub mod schedule;
pub mod trainer;
