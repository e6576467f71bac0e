//! `--device cpu|cuda:N`.

use crate::error::{bail, Result};
use candle_core::Device;

/// The device a `--device` value names: `cpu`, `cuda` (ordinal 0) or `cuda:N`; anything else is an
/// error naming the value.
pub fn parse_device(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::Cpu);
    }
    if let Some(rest) = spec.strip_prefix("cuda") {
        let ordinal: usize = match rest.strip_prefix(':') {
            Some(n) => n
                .parse()
                .map_err(|_| crate::error::err!("--device {spec}: expected cuda:N"))?,
            None if rest.is_empty() => 0,
            None => bail!("--device {spec}: expected cpu or cuda:N"),
        };
        #[cfg(feature = "cuda")]
        {
            // candle's error names only the driver call; say which device and what to check
            // (CUDA_ERROR_STUB_LIBRARY: the link-time stand-in of scripts/cuda-toolchain.sh was
            // loaded, no driver; CUDA_ERROR_NO_DEVICE / INVALID_DEVICE: no such GPU)
            return Device::new_cuda(ordinal).map_err(|e| {
                let e = e.to_string();
                let first = e.lines().next().unwrap_or_default();
                crate::error::err!(
                    "--device {spec}: cannot open the GPU ({first}); needs an NVIDIA driver for \
                     CUDA 13.0 or newer (libcuda.so.1) and a GPU of that ordinal"
                )
            });
        }
        #[cfg(not(feature = "cuda"))]
        {
            let _ = ordinal;
            bail!(
                "--device {spec}: this build has no CUDA support (rebuild with `--features cuda`)"
            );
        }
    }
    bail!("--device {spec}: expected cpu or cuda:N")
}
