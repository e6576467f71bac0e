//! `--device cpu|cuda:N`.

use anyhow::{bail, Result};
use candle_core::Device;

pub fn parse_device(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::Cpu);
    }
    if let Some(rest) = spec.strip_prefix("cuda") {
        let ordinal: usize = match rest.strip_prefix(':') {
            Some(n) => n
                .parse()
                .map_err(|_| anyhow::anyhow!("--device {spec}: expected cuda:N"))?,
            None if rest.is_empty() => 0,
            None => bail!("--device {spec}: expected cpu or cuda:N"),
        };
        #[cfg(feature = "cuda")]
        {
            return Ok(Device::new_cuda(ordinal)?);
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
