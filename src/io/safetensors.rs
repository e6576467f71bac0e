//! safetensors files the toolkit writes (outputs, reports' dumps, checkpoints) and the input
//! files it reads tensors from by name.

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use crate::error::{Context, Result};
use candle_core::{Device, Tensor};

use super::atomic::write_bytes_atomic;
use crate::util::check_finite;

/// Saves named tensors (any dtype) and string metadata as one safetensors file, atomically.
/// The bytes are a function of the contents alone: the safetensors crate writes the metadata
/// map in hash order (two runs of the same job gave files with different sha256), so the header
/// is written again here with every map in sorted key order.
pub fn save_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let contiguous: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(contiguous.iter().map(|(k, t)| (k.as_str(), t)), metadata)
        .with_context(|| format!("{}: cannot serialise tensors", path.display()))?;
    let bytes = with_sorted_header(bytes)
        .with_context(|| format!("{}: cannot serialise tensors", path.display()))?;
    write_bytes_atomic(path, &bytes)
}

/// Rewrites a serialised safetensors file's JSON header with sorted keys (same entries, so the
/// same length once padded; the data offsets do not move).
fn with_sorted_header(mut bytes: Vec<u8>) -> Result<Vec<u8>> {
    use std::collections::BTreeMap;
    let n = u64::from_le_bytes(bytes[..8].try_into()?) as usize;
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n])?;
    let sorted: BTreeMap<&str, serde_json::Value> = header
        .iter()
        .map(|(k, v)| {
            let v = match v.as_object() {
                // every object in the header, `__metadata__` included, in key order
                Some(o) => serde_json::to_value(o.iter().collect::<BTreeMap<_, _>>())?,
                None => v.clone(),
            };
            Ok((k.as_str(), v))
        })
        .collect::<Result<_>>()?;
    let mut text = serde_json::to_vec(&sorted)?;
    crate::error::ensure!(text.len() <= n, "the sorted header grew");
    text.resize(n, b' ');
    bytes[8..8 + n].copy_from_slice(&text);
    Ok(bytes)
}

/// Reads the tensors `names` of a safetensors input file as F32 on `device` (F32 or F64
/// stored), each checked finite; other tensors are skipped with a warning. Errors name the file
/// and the tensor.
pub fn read_input_tensors(
    path: &Path,
    names: &[&str],
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    use candle_core::DType;
    let p = path.display();
    let bytes = fs::read(path).with_context(|| format!("{p}: cannot read"))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| crate::error::err!("{p}: not a valid safetensors file ({e})"))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if !names.contains(&name.as_str()) {
            tracing::warn!(
                tensor = name,
                "{p}: ignoring an input tensor that is not used"
            );
            continue;
        }
        let dtype = match view.dtype() {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::F64 => DType::F64,
            d => crate::error::bail!("{p}: tensor `{name}` has dtype {d:?}, expected F32"),
        };
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?
            .to_dtype(DType::F32)?;
        check_finite(&t, &format!("{p}: tensor `{name}`"))?;
        out.insert(name, t.to_device(device)?);
    }
    Ok(out)
}
