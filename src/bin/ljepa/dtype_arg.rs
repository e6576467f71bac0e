//! `--dtype`, the one option every model-running command shares.

use clap::Args;
use libero_jepa::models::ops::Precision;

#[derive(Args, Debug, Clone, Copy)]
pub struct DtypeArg {
    /// Precision of the models' matrix products: f32, or bf16 inputs with f32 accumulation (AMX
    /// tiles where the CPU has them; docs/kernels.md §8); everything else stays f32 (norms,
    /// softmax statistics, the GRU, matching, planning costs)
    #[arg(long, default_value = "f32")]
    pub dtype: Precision,
}
