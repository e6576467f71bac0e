//! Training checkpoints: one safetensors file in the project's container format
//! (`crate::checkpoint`), so that `predict`, `rollout` and `report` can open a fine-tuning
//! checkpoint as they open an exported predictor.
//!
//! Tensors (all float32):
//! * `<name>`: the live weights, under exactly the names the model's export uses;
//! * `ema.<name>`: the EMA weights;
//! * `optim.<group>.<param>.exp_avg` / `.exp_avg_sq`: the AdamW moments.
//!
//! Metadata: `ljepa.kind` (the model's kind, e.g. `cjepa_predictor`), `ljepa.format_version`,
//! `ljepa.config` (the model configuration), optionally `ljepa.source`, and `ljepa.train`: the
//! JSON [`TrainMeta`] (step, seeds, RNG states, optimiser groups and step counts, EMA settings,
//! data statistics, input hashes, the training configuration).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::error::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::ema::{EmaMeta, EMA_PREFIX};
use super::optim::OptimMeta;
use super::rng::RngState;
use crate::formats::{metadata, KEY_SOURCE, KEY_TRAIN, TRAIN_META_VERSION};
use crate::io::LjepaFile;

pub(crate) const OPTIM_PREFIX: &str = "optim.";

/// The `ljepa.train` metadata of a training checkpoint: where the run stands and everything a
/// resume must restore or match.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainMeta {
    /// Version of this metadata's layout (`TRAIN_META_VERSION`).
    pub version: u32,
    /// Optimiser steps done.
    pub step: u64,
    /// The run's total optimiser steps.
    pub total_steps: u64,
    /// The run's seed.
    pub seed: u64,
    /// Every RNG stream the run draws from, by name, at its position after `step` steps.
    pub rng: BTreeMap<String, RngState>,
    /// The optimiser's non-tensor state: group settings and per-parameter step counts.
    pub optim: OptimMeta,
    /// The EMA's decay and weight names; None: the run keeps no EMA.
    pub ema: Option<EmaMeta>,
    /// Normalisation statistics of the training data (whatever the caller computed).
    pub data_stats: serde_json::Value,
    /// SHA-256 of every input file, by role (initial weights, data, encoder ...).
    pub inputs: BTreeMap<String, String>,
    /// The training options, as the caller records them; a resume must match them.
    pub train_config: serde_json::Value,
    /// What the loop itself needs equal on resume (checked even if the caller's
    /// `train_config` forgets an option).
    pub loop_settings: LoopSettings,
}

/// The loop options that change the numbers of a run (the checkpoint interval does not).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopSettings {
    /// The learning-rate schedule (kind, total steps, warm-up).
    pub schedule: super::schedule::Schedule,
    /// Max global gradient norm; None: no clipping.
    pub clip: Option<f64>,
    /// Base learning rate of every group (the saved group lr is the scheduled one).
    pub base_lr: BTreeMap<String, f64>,
}

/// A training checkpoint as read back: the model file's parts plus the EMA, the optimiser state and
/// the training metadata.
#[derive(Debug, Clone)]
pub struct TrainCheckpoint {
    /// `ljepa.kind` of the model the weights make up (e.g. `cjepa_predictor`).
    pub kind: String,
    /// The model's `ljepa.config`.
    pub config: serde_json::Value,
    /// The model's `ljepa.source`, when the file has one.
    pub source: Option<serde_json::Value>,
    /// The live weights by tensor name.
    pub weights: BTreeMap<String, Tensor>,
    /// EMA weights under the live names (without the `ema.` prefix).
    pub ema: BTreeMap<String, Tensor>,
    /// Optimiser tensors under their full names (`optim.<group>.<param>.exp_avg`).
    pub optim: HashMap<String, Tensor>,
    /// The `ljepa.train` metadata.
    pub meta: TrainMeta,
}

/// The file's EMA weights under the live names, in place of the live ones, so that `predict`,
/// `rollout` and `report` evaluate the EMA (docs/protocol.md §4: "used for evaluation when asked")
/// through the usual `LjepaFile::var_builder`. Fails, naming the file, when it holds no EMA.
pub fn ema_view(f: &LjepaFile) -> Result<LjepaFile> {
    let p = f.path.display();
    let mut tensors = HashMap::new();
    for (n, t) in f.tensors.iter() {
        if let Some(live) = n.strip_prefix(EMA_PREFIX) {
            tensors.insert(live.to_string(), t.clone());
        }
    }
    if tensors.is_empty() {
        bail!("{p}: holds no EMA weights (`{EMA_PREFIX}*` tensors); it is not a training checkpoint with --ema");
    }
    // Weights outside the EMA (e.g. frozen ones) keep their live values.
    for (n, t) in f.tensors.iter() {
        if !n.starts_with(EMA_PREFIX) && !n.starts_with(OPTIM_PREFIX) && !tensors.contains_key(n) {
            tensors.insert(n.clone(), t.clone());
        }
    }
    let mut out = f.clone();
    out.tensors = std::sync::Arc::new(tensors);
    Ok(out)
}

/// Writes `ck` to `path` atomically (a kill mid-write leaves the previous checkpoint intact).
pub fn write(path: &Path, ck: &TrainCheckpoint) -> Result<()> {
    let p = path.display();
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for (n, t) in &ck.weights {
        if n.starts_with(EMA_PREFIX) || n.starts_with(OPTIM_PREFIX) {
            bail!("{p}: weight `{n}` starts with a prefix reserved for the EMA / optimiser");
        }
        tensors.push((n.clone(), t.clone()));
    }
    for (n, t) in &ck.ema {
        tensors.push((format!("{EMA_PREFIX}{n}"), t.clone()));
    }
    let mut optim: Vec<_> = ck.optim.iter().collect();
    optim.sort_by(|a, b| a.0.cmp(b.0));
    for (n, t) in optim {
        if !n.starts_with(OPTIM_PREFIX) {
            bail!("{p}: optimiser tensor `{n}` must start with `{OPTIM_PREFIX}`");
        }
        tensors.push((n.clone(), t.clone()));
    }
    for (n, t) in &tensors {
        if t.dtype() != DType::F32 {
            bail!(
                "{p}: tensor `{n}` is {:?}; the container holds float32 only",
                t.dtype()
            );
        }
    }
    let mut meta = metadata(&ck.kind, &ck.config);
    if let Some(s) = &ck.source {
        meta.insert(KEY_SOURCE.to_string(), serde_json::to_string(s)?);
    }
    meta.insert(KEY_TRAIN.to_string(), serde_json::to_string(&ck.meta)?);
    crate::io::save_safetensors(path, &tensors, Some(meta))
        .with_context(|| format!("{p}: cannot write the training checkpoint"))
}

/// Reads a training checkpoint, checking its kind and that every tensor its `ljepa.train`
/// promises (EMA weights, moments of every stepped parameter) is there with the weight's shape.
pub fn read(path: &Path, expected_kind: &str, device: &Device) -> Result<TrainCheckpoint> {
    let p = path.display();
    let f = LjepaFile::open_kind(path, expected_kind, device)?;
    let meta: TrainMeta = serde_json::from_str(f.metadata.get(KEY_TRAIN).with_context(|| {
        format!("{p}: no `{KEY_TRAIN}` in its metadata; it is an exported model, not a training checkpoint")
    })?)
    .with_context(|| format!("{p}: `{KEY_TRAIN}` is not a valid training state"))?;
    if meta.version > TRAIN_META_VERSION {
        bail!(
            "{p}: training-state version {} is newer than this build understands ({TRAIN_META_VERSION})",
            meta.version
        );
    }
    if meta.step > meta.total_steps {
        bail!(
            "{p}: step {} is past the run's {} steps",
            meta.step,
            meta.total_steps
        );
    }
    let mut weights = BTreeMap::new();
    let mut ema = BTreeMap::new();
    let mut optim = HashMap::new();
    for (n, t) in f.tensors.iter() {
        if let Some(rest) = n.strip_prefix(EMA_PREFIX) {
            ema.insert(rest.to_string(), t.clone());
        } else if n.starts_with(OPTIM_PREFIX) {
            optim.insert(n.clone(), t.clone());
        } else {
            weights.insert(n.clone(), t.clone());
        }
    }
    let shape_of = |name: &str| -> Result<&[usize]> {
        Ok(weights
            .get(name)
            .with_context(|| format!("{p}: weight `{name}` is missing"))?
            .dims())
    };
    match &meta.ema {
        Some(em) => {
            for n in &em.names {
                let t = ema
                    .get(n)
                    .with_context(|| format!("{p}: tensor `{EMA_PREFIX}{n}` is missing"))?;
                if t.dims() != shape_of(n)? {
                    bail!(
                        "{p}: tensor `{EMA_PREFIX}{n}` has shape {:?}, but weight `{n}` has {:?}",
                        t.dims(),
                        shape_of(n)?
                    );
                }
            }
            if let Some(extra) = ema.keys().find(|k| !em.names.contains(k)) {
                bail!("{p}: tensor `{EMA_PREFIX}{extra}` is not listed in `{KEY_TRAIN}`");
            }
        }
        None if !ema.is_empty() => {
            bail!("{p}: holds `{EMA_PREFIX}*` tensors but `{KEY_TRAIN}` has no EMA settings")
        }
        None => {}
    }
    for g in &meta.optim.groups {
        for prm in &g.params {
            let shape = shape_of(prm)?;
            if meta.optim.steps.contains_key(prm) {
                let (a, b) = super::optim::moment_names(&g.name, prm);
                for n in [a, b] {
                    let t = optim
                        .get(&n)
                        .with_context(|| format!("{p}: tensor `{n}` is missing"))?;
                    if t.dims() != shape {
                        bail!(
                            "{p}: tensor `{n}` has shape {:?}, but weight `{prm}` has {shape:?}",
                            t.dims()
                        );
                    }
                }
            }
        }
    }
    Ok(TrainCheckpoint {
        kind: f.kind.clone(),
        config: f.config.clone(),
        source: f.source.clone(),
        weights,
        ema,
        optim,
        meta,
    })
}
