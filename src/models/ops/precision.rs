//! The precision of the inference products (`--dtype`), apart from the ops that take it, so that
//! the linear layers and the other inference ops both use it without depending on each other.

use candle_core::{DType, Device, Result, Tensor};
use ljepa_kernels::gemm;

use super::{kernels_run_on, use_small_gemm};

/// The precision of an inference path's matrix products (`--dtype`): f32, or bf16 inputs with f32
/// accumulation and output (`ljepa_kernels::gemm::bf16`). Everything else — LayerNorm
/// statistics, softmax, the predictor's attention products, GELU, the slot-attention
/// normalisation, the GRU, the Hungarian matching — stays f32 either way (docs/kernels.md §8).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 inputs and accumulation (the default, and the reference numerics).
    #[default]
    F32,
    /// bf16-rounded inputs, f32 accumulation and output.
    Bf16,
}

impl Precision {
    /// As `--dtype` takes it and outputs record it.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }

    /// The kernel the matrix products on `dev` run on at this precision (for outputs' metadata):
    /// one of ours on the CPU, else candle's matmul on that device with the shape of its blocks
    /// (`candle-cuda-bf16-blocks512x16`: rows of a 2-D product, matrices of a batched one, which
    /// the numbers there depend on; [`super::fixed_shape`]).
    pub fn kernel_name(self, dev: &Device) -> String {
        if !kernels_run_on(dev) {
            let place = match dev {
                Device::Cpu => "cpu",
                Device::Cuda(_) => "cuda",
                Device::Metal(_) => "metal",
            };
            let (rows, matrices) = (
                super::fixed_shape::ROW_BLOCK,
                super::fixed_shape::BATCH_BLOCK,
            );
            return format!("candle-{place}-{}-blocks{rows}x{matrices}", self.name());
        }
        // the gemm crate, where it runs, in tiles of one shape (its sums follow the shape)
        let tiles = || {
            let (rows, cols) = (gemm::GEMM_CRATE_ROW_BLOCK, gemm::GEMM_CRATE_COL_BLOCK);
            format!("gemm-crate-tiles{rows}x{cols}")
        };
        match self {
            Self::F32 if use_small_gemm() && ljepa_kernels::cpu::has_avx512() => {
                "f32-small-gemm".into()
            }
            Self::F32 if use_small_gemm() => "f32-small-gemm-avx2".into(),
            Self::F32 => format!("f32-{}", tiles()),
            Self::Bf16 => gemm::Bf16Kernel::best().map_or_else(
                || format!("bf16-rounded-f32-{}", tiles()),
                |k| k.name().into(),
            ),
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!("unknown dtype {other:?} (f32 or bf16)")),
        }
    }
}

/// `t` rounded to bf16 (candle's conversion: ties to even, subnormals kept) and widened back to
/// its dtype: the inputs of a product that sums exact bf16 products in f32.
pub fn bf16_rounded(t: &Tensor) -> Result<Tensor> {
    t.to_dtype(DType::BF16)?.to_dtype(t.dtype())
}
