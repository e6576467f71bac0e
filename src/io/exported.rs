//! The libero-jepa safetensors container, as `export/ljepa_format.py` writes it.
//!
//! Every file carries `ljepa.kind`, `ljepa.format_version` and `ljepa.config` (JSON) in its
//! safetensors metadata; tensors are float32 under the PyTorch module names. Opening a file
//! checks all of that and turns every problem into a message that names the file.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::error::{bail, Context, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use serde::de::DeserializeOwned;

use crate::formats::{FORMAT_VERSION, KEY_CONFIG, KEY_KIND, KEY_SOURCE, KEY_VERSION};

/// Shape and dtype of one stored tensor, read from the header without loading data.
#[derive(Debug, Clone)]
pub struct TensorEntry {
    /// The safetensors dtype as its Debug name (`F32`, `BF16`, …).
    pub dtype: String,
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
}

/// Reads the header of any safetensors file: metadata and the tensor table.
pub fn read_header(
    path: &Path,
) -> Result<(HashMap<String, String>, BTreeMap<String, TensorEntry>)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| {
        crate::error::err!(
            "{}: not a valid safetensors file ({e}); is it truncated?",
            path.display()
        )
    })?;
    let table = meta
        .tensors()
        .into_iter()
        .map(|(k, info)| {
            (
                k,
                TensorEntry {
                    dtype: format!("{:?}", info.dtype),
                    shape: info.shape.clone(),
                },
            )
        })
        .collect();
    Ok((meta.metadata().clone().unwrap_or_default(), table))
}

/// A loaded libero-jepa file.
#[derive(Clone)]
pub struct LjepaFile {
    /// Where the file was opened from (messages name it).
    pub path: PathBuf,
    /// `ljepa.kind`: what the file holds (`videosaur_encoder`, `cjepa_predictor`, `aloe_head`, …;
    /// `formats::kind`).
    pub kind: String,
    /// `ljepa.format_version`; a file newer than this build's `FORMAT_VERSION` is refused.
    pub format_version: u32,
    /// `ljepa.config`, parsed JSON: the model's configuration (see [`Self::parse_config`]).
    pub config: serde_json::Value,
    /// `ljepa.source`, parsed JSON when present and valid: where the model came from
    /// (docs/formats.md §2).
    pub source: Option<serde_json::Value>,
    /// The whole safetensors metadata, string to string, `ljepa.*` keys included.
    pub metadata: HashMap<String, String>,
    /// Every tensor by its stored name (the PyTorch module path), float32, on the device given to
    /// `open`; shared, so clones are cheap.
    pub tensors: Arc<HashMap<String, Tensor>>,
}

impl LjepaFile {
    /// Opens `path`, checks the container (metadata, float32 tensors, no NaN) and loads every tensor.
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        let p = path.display();
        let bytes = std::fs::read(path).with_context(|| format!("{p}: cannot read"))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            crate::error::err!("{p}: not a valid safetensors file ({e}); is it truncated?")
        })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| crate::error::err!("{p}: not a valid safetensors file ({e})"))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let kind = metadata.get(KEY_KIND).cloned().with_context(|| {
            format!("{p}: not a libero-jepa file (no `{KEY_KIND}` in its metadata); export it with export/")
        })?;
        let format_version: u32 = metadata
            .get(KEY_VERSION)
            .with_context(|| format!("{p}: no `{KEY_VERSION}` in its metadata"))?
            .parse()
            .with_context(|| format!("{p}: `{KEY_VERSION}` is not an integer"))?;
        if format_version > FORMAT_VERSION {
            bail!("{p}: format version {format_version} is newer than this build understands ({FORMAT_VERSION})");
        }
        let config: serde_json::Value = serde_json::from_str(
            metadata
                .get(KEY_CONFIG)
                .with_context(|| format!("{p}: no `{KEY_CONFIG}` in its metadata"))?,
        )
        .with_context(|| format!("{p}: `{KEY_CONFIG}` is not valid JSON"))?;
        let source = metadata
            .get(KEY_SOURCE)
            .and_then(|s| serde_json::from_str(s).ok());
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                bail!(
                    "{p}: tensor `{name}` has dtype {:?}, expected F32",
                    view.dtype()
                );
            }
            let t = Tensor::from_raw_buffer(view.data(), DType::F32, view.shape(), &Device::Cpu)?;
            crate::util::check_finite(&t, &format!("{p}: tensor `{name}`"))?;
            tensors.insert(name, t.to_device(device)?);
        }
        Ok(Self {
            path: path.to_path_buf(),
            kind,
            format_version,
            config,
            source,
            metadata,
            tensors: Arc::new(tensors),
        })
    }

    /// Opens a file and insists on its kind, so that a predictor passed as an encoder says so.
    pub fn open_kind(path: &Path, expected: &str, device: &Device) -> Result<Self> {
        let f = Self::open(path, device)?;
        if f.kind != expected {
            bail!(
                "{}: holds a `{}`, but a `{expected}` is needed here",
                path.display(),
                f.kind
            );
        }
        Ok(f)
    }

    /// Deserialises `ljepa.config` into `T` (e.g. a `CjepaConfig`); the error names the file and
    /// its kind.
    pub fn parse_config<T: DeserializeOwned>(&self) -> Result<T> {
        serde_json::from_value(self.config.clone()).with_context(|| {
            format!(
                "{}: `{KEY_CONFIG}` does not describe a {}",
                self.path.display(),
                self.kind
            )
        })
    }

    /// A VarBuilder over the file's tensors whose errors name the file, the tensor and the problem.
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        let backend = FileBackend {
            path: self.path.clone(),
            tensors: self.tensors.clone(),
        };
        VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone())
    }
}

struct FileBackend {
    path: PathBuf,
    tensors: Arc<HashMap<String, Tensor>>,
}

impl SimpleBackend for FileBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            return Err(candle_core::Error::Msg(format!(
                "{}: tensor `{name}` has shape {:?}, expected {:?}",
                self.path.display(),
                t.dims(),
                s.dims()
            )));
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => Err(candle_core::Error::Msg(format!(
                "{}: tensor `{name}` is missing",
                self.path.display()
            ))),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}
