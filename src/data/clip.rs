//! Clip files for `ljepa encode`: plain safetensors holding either `frames` f32 [T,3,S,S]
//! (already normalised) or `rgb` u8 [T,H,W,3] (gets the extraction preprocessing), optionally
//! with a leading batch axis, plus an optional `noise` [N,D] / [B,N,D] (the initializer's ε).

use std::collections::HashMap;
use std::path::Path;

use crate::error::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

use super::preprocess::preprocess_rgb;

/// A clip read for `ljepa encode`, normalised and with a batch axis.
#[derive(Debug)]
pub struct Clip {
    /// [B,T,3,S,S] normalised frames
    pub frames: Tensor,
    /// [B,N,D] when the file carries ε
    pub noise: Option<Tensor>,
}

fn load_raw(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        crate::error::err!(
            "{}: not a valid safetensors file ({e}); is it truncated?",
            path.display()
        )
    })?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::U8 => DType::U8,
            other => bail!("{}: tensor `{name}` has dtype {other:?}; clips hold f32 `frames`/`noise` or u8 `rgb`", path.display()),
        };
        out.insert(
            name,
            Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?,
        );
    }
    Ok(out)
}

impl Clip {
    /// Reads a clip for an encoder with input side `image_size` and slot size `slot_dim`.
    pub fn load(
        path: &Path,
        image_size: usize,
        slot_dim: usize,
        mean: [f32; 3],
        std: [f32; 3],
        device: &Device,
    ) -> Result<Self> {
        let p = path.display();
        let mut raw = load_raw(path)?;
        let frames = match (raw.remove("frames"), raw.remove("rgb")) {
            (Some(_), Some(_)) => bail!("{p}: holds both `frames` and `rgb`; give one of them"),
            (None, None) => bail!("{p}: tensor `frames` (f32 [T,3,{image_size},{image_size}]) or `rgb` (u8 [T,H,W,3]) is missing"),
            (Some(f), None) => {
                ensure!(f.dtype() == DType::F32, "{p}: tensor `frames` has dtype {:?}, expected F32", f.dtype());
                let stored = f.dims().to_vec();
                let f = match f.rank() {
                    4 => f.unsqueeze(0)?,
                    5 => f,
                    _ => bail!("{p}: tensor `frames` has shape {stored:?}, expected [T,3,{image_size},{image_size}] or [B,T,3,..]"),
                };
                let d = f.dims();
                ensure!(
                    d[2] == 3 && d[3] == image_size && d[4] == image_size && d[0] > 0 && d[1] > 0,
                    "{p}: tensor `frames` has shape {stored:?}, but this encoder needs [T,3,{image_size},{image_size}] (or [B,T,3,{image_size},{image_size}])"
                );
                crate::util::check_finite(&f, &format!("{p}: tensor `frames`"))?;
                f.to_device(device)?
            }
            (None, Some(r)) => {
                ensure!(r.dtype() == DType::U8, "{p}: tensor `rgb` has dtype {:?}, expected U8", r.dtype());
                let r = match r.rank() {
                    4 => r.unsqueeze(0)?,
                    5 => r,
                    _ => bail!("{p}: tensor `rgb` has shape {:?}, expected [T,H,W,3] or [B,T,H,W,3]", r.dims()),
                };
                let d = r.dims().to_vec();
                ensure!(
                    d[4] == 3 && d[..4].iter().all(|&x| x > 0),
                    "{p}: tensor `rgb` has shape {d:?}, expected [T,H,W,3] (or [B,T,H,W,3]) with no axis of size 0"
                );
                let bytes = r.flatten_all()?.to_vec1::<u8>()?;
                let f = preprocess_rgb(&bytes, (d[0] * d[1], d[2], d[3]), image_size, mean, std, device)?;
                f.reshape((d[0], d[1], 3, image_size, image_size))?
            }
        };
        let b = frames.dim(0)?;
        let noise = match raw.remove("noise") {
            None => None,
            Some(n) => {
                ensure!(
                    n.dtype() == DType::F32,
                    "{p}: tensor `noise` has dtype {:?}, expected F32",
                    n.dtype()
                );
                let n = if n.rank() == 2 { n.unsqueeze(0)? } else { n };
                let d = n.dims();
                ensure!(
                    d.len() == 3 && d[0] == b && d[2] == slot_dim,
                    "{p}: tensor `noise` has shape {d:?}, expected [N,{slot_dim}] (or [{b},N,{slot_dim}])"
                );
                crate::util::check_finite(&n, &format!("{p}: tensor `noise`"))?;
                Some(n.to_device(device)?)
            }
        };
        Ok(Self { frames, noise })
    }
}
