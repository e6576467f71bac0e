//! Models from exported files: the loaders of the encoder, the predictor and the ALOE head.
//! The models themselves are built from `(cfg, vb)` and never open a file (`models::*::new`);
//! this is where a file's kind, configuration and tensor names are checked and its
//! `VarBuilder` made. (Inherent methods, so a caller still writes `Cjepa::load(path, device)`.)

use std::path::Path;

use crate::error::Context;
use candle_core::{DType, Device};

use super::exported::LjepaFile;
use crate::formats::{kind, KEY_TRAIN};
use crate::models::aloe::{Aloe, AloeConfig};
use crate::models::cjepa::{expected_tensor_names, Cjepa, CjepaConfig};
use crate::models::videosaur::{VideoSaur, VideoSaurConfig};

impl VideoSaur {
    /// Loads an exported encoder (`export/export_videosaur.py`).
    pub fn load(path: &Path, device: &Device) -> crate::error::Result<Self> {
        let file = LjepaFile::open_kind(path, kind::VIDEOSAUR_ENCODER, device)?;
        Self::from_file(&file, device)
    }

    /// The encoder from an already opened file: its `ljepa.config` parsed and validated, then built
    /// from its tensors (the kind is not checked here; `load` checks it).
    pub fn from_file(file: &LjepaFile, device: &Device) -> crate::error::Result<Self> {
        let cfg: VideoSaurConfig = file.parse_config()?;
        cfg.validate()
            .with_context(|| format!("{}: invalid encoder configuration", file.path.display()))?;
        Ok(Self::new(&file.var_builder(device), &cfg)?)
    }
}

impl Cjepa {
    /// Loads an exported predictor (`export/export_predictor.py`, or a fine-tuning checkpoint) in
    /// f32.
    pub fn load(path: &Path, device: &Device) -> crate::error::Result<Self> {
        Self::load_with_dtype(path, device, DType::F32)
    }

    /// Loads with the weights in `dtype`: F32 normally; F64 for parity and gradient checks
    /// against the float64 PyTorch reference (the file stores float32 values, exact in F64).
    pub fn load_with_dtype(
        path: &Path,
        device: &Device,
        dtype: DType,
    ) -> crate::error::Result<Self> {
        let file = LjepaFile::open_kind(path, kind::CJEPA_PREDICTOR, device)?;
        Self::from_file_with_dtype(&file, device, dtype)
    }

    /// [`Self::from_file_with_dtype`] in f32.
    pub fn from_file(file: &LjepaFile, device: &Device) -> crate::error::Result<Self> {
        Self::from_file_with_dtype(file, device, DType::F32)
    }

    /// The predictor from an opened file with the weights in `dtype`: the configuration validated,
    /// and every tensor accounted for by it (a checkpoint's training-side tensors are skipped).
    pub fn from_file_with_dtype(
        file: &LjepaFile,
        device: &Device,
        dtype: DType,
    ) -> crate::error::Result<Self> {
        let cfg: CjepaConfig = file.parse_config()?;
        let p = file.path.display();
        cfg.validate()
            .with_context(|| format!("{p}: inconsistent predictor configuration"))?;
        let known = expected_tensor_names(&cfg);
        let mut extra: Vec<&String> = file
            .tensors
            .keys()
            .filter(|k| !known.contains(*k))
            .filter(|k| !is_training_side_tensor(file, k))
            .collect();
        extra.sort();
        if !extra.is_empty() {
            crate::error::bail!(
                "{p}: holds tensors the configuration does not account for (token layout {:?}): {:?}",
                cfg.token_order,
                extra
            );
        }
        Self::new(&file.var_builder(device).set_dtype(dtype), &cfg)
            .with_context(|| format!("{p}: cannot build the predictor"))
    }
}

impl Aloe {
    /// A head from an `aloe_head` file: the configuration is validated, and the file must hold
    /// exactly the tensors of `Self::tensor_shapes`, each of its shape (a fine-tuning
    /// checkpoint's `ema.*` / `optim.*` are skipped when it carries `ljepa.train`).
    pub fn from_file(file: &LjepaFile, device: &Device) -> crate::error::Result<Self> {
        Self::from_file_with_dtype(file, device, DType::F32)
    }

    /// [`Self::from_file`] with the weights in `dtype` (F64 for parity checks against the float64
    /// PyTorch reference; the stored float32 values are exact in F64).
    pub fn from_file_with_dtype(
        file: &LjepaFile,
        device: &Device,
        dtype: DType,
    ) -> crate::error::Result<Self> {
        let p = file.path.display();
        crate::error::ensure!(
            file.kind == kind::ALOE_HEAD,
            "{p}: holds a `{}`, but an `{}` is needed here",
            file.kind,
            kind::ALOE_HEAD
        );
        let cfg: AloeConfig = file.parse_config()?;
        cfg.validate()
            .with_context(|| format!("{p}: inconsistent ALOE configuration"))?;
        let want = Self::tensor_shapes(&cfg);
        let training = file.metadata.contains_key(KEY_TRAIN);
        let mut missing = vec![];
        let mut wrong = vec![];
        for (name, shape) in &want {
            match file.tensors.get(name) {
                None => missing.push(name.clone()),
                Some(t) if t.dims() != shape.as_slice() => {
                    wrong.push(format!("`{name}` is {:?}, expected {shape:?}", t.dims()))
                }
                Some(_) => {}
            }
        }
        let known: std::collections::HashSet<&str> = want.iter().map(|(n, _)| n.as_str()).collect();
        let mut extra: Vec<&String> = file
            .tensors
            .keys()
            .filter(|k| !known.contains(k.as_str()))
            .filter(|k| !(training && (k.starts_with("ema.") || k.starts_with("optim."))))
            .collect();
        extra.sort();
        let (d, l) = (cfg.d_model(), cfg.seq_len());
        let layout = format!(
            "{} layers, d_model {d} = ({} + 2) × {} heads, {l} positions = 1 + {}×{} slots + {} + {} words, vocab {}, answers {}",
            cfg.layers, cfg.input_dim, cfg.heads, cfg.frames, cfg.num_slots,
            cfg.question_len, cfg.choice_len, cfg.vocab.len(), cfg.answer_vocab
        );
        if !missing.is_empty() {
            missing.sort();
            crate::error::bail!(
                "{p}: tensors missing for its configuration ({layout}): {missing:?}"
            );
        }
        if !wrong.is_empty() {
            wrong.sort();
            crate::error::bail!(
                "{p}: tensors of the wrong shape for its configuration ({layout}): {}",
                wrong.join("; ")
            );
        }
        if !extra.is_empty() {
            crate::error::bail!(
                "{p}: holds tensors its configuration does not account for ({layout}): {extra:?}"
            );
        }
        Self::new(&file.var_builder(device).set_dtype(dtype), &cfg)
            .with_context(|| format!("{p}: cannot build the ALOE head"))
    }

    /// Loads an exported ALOE head (`export/export_aloe.py`, or `RUN/head.safetensors` of `ljepa
    /// aloe train`) in f32.
    pub fn load(path: &Path, device: &Device) -> crate::error::Result<Self> {
        let file = LjepaFile::open_kind(path, kind::ALOE_HEAD, device)?;
        Self::from_file(&file, device)
    }
}

/// Tensors a fine-tuning checkpoint (`ljepa.train` in its metadata) holds beside the model's:
/// EMA weights, optimiser moments and the inverse-dynamics head. The predictor loaders skip
/// them, so `predict`, `report` and rollouts read a training checkpoint as an export.
fn is_training_side_tensor(file: &LjepaFile, name: &str) -> bool {
    file.metadata.contains_key(KEY_TRAIN)
        && ["ema.", "optim.", "inverse_dynamics."]
            .iter()
            .any(|p| name.starts_with(p))
}
