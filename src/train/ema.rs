//! Exponential moving average of named weights, kept beside the live ones (docs/protocol.md §4).
//!
//! Update, torch-style (`ema.mul_(decay).add_(live, alpha=1-decay)`):
//! `ema = decay * ema + (1 - decay) * live`, after every optimiser step. The shadow starts as
//! a copy of the live weights. Shadow tensors are plain (detached) tensors: no gradient flows.

use std::collections::{BTreeMap, HashMap};

use crate::error::{bail, Context, Result};
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

/// Checkpoint tensor-name prefix of the EMA weights.
pub(crate) const EMA_PREFIX: &str = "ema.";

/// The EMA's non-tensor state, stored in the checkpoint's `ljepa.train`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmaMeta {
    /// The decay d of `ema = d·ema + (1 − d)·live`.
    pub decay: f64,
    /// The names of the averaged weights (the `ema.*` tensors without the prefix).
    pub names: Vec<String>,
}

/// The shadow copy of named weights, updated after every optimiser step (`update`).
pub struct Ema {
    decay: f64,
    shadow: BTreeMap<String, Tensor>,
}

impl Ema {
    /// Starts an EMA of `names` (keys of `live`) at their current values.
    pub fn new(decay: f64, live: &BTreeMap<String, Var>, names: &[String]) -> Result<Self> {
        if !(0.0..=1.0).contains(&decay) {
            bail!("EMA decay {decay} must lie in [0, 1]");
        }
        let mut shadow = BTreeMap::new();
        for n in names {
            let v = live
                .get(n)
                .with_context(|| format!("EMA: no weight named `{n}`"))?;
            // `copy` so the shadow never aliases the Var's storage (Var::set writes in place).
            shadow.insert(n.clone(), v.as_detached_tensor().copy()?);
        }
        Ok(Self { decay, shadow })
    }

    /// The decay d of `ema = d·ema + (1 − d)·live`.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// The shadow weights by name (detached, no gradient).
    pub fn tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.shadow
    }

    /// The decay and the weight names, for the checkpoint's metadata.
    pub fn meta(&self) -> EmaMeta {
        EmaMeta {
            decay: self.decay,
            names: self.shadow.keys().cloned().collect(),
        }
    }

    /// One EMA step from the live weights: `ema = d·ema + (1 − d)·live` for every shadowed name.
    pub fn update(&mut self, live: &BTreeMap<String, Var>) -> Result<()> {
        let d = self.decay;
        for (n, e) in self.shadow.iter_mut() {
            let v = live
                .get(n)
                .with_context(|| format!("EMA: no weight named `{n}`"))?
                .as_detached_tensor();
            *e = (e.affine(d, 0.0)? + v.affine(1.0 - d, 0.0)?)?;
        }
        Ok(())
    }

    /// The shadow as checkpoint tensors, `ema.<name>`.
    pub fn export(&self) -> Vec<(String, Tensor)> {
        self.shadow
            .iter()
            .map(|(n, t)| (format!("{EMA_PREFIX}{n}"), t.clone()))
            .collect()
    }

    /// Restores the shadow from checkpoint tensors named `ema.<name>`; `origin` names the file.
    pub fn import(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        meta: &EmaMeta,
        origin: &str,
    ) -> Result<()> {
        let mine: Vec<String> = self.shadow.keys().cloned().collect();
        let mut theirs = meta.names.clone();
        theirs.sort();
        if mine != theirs {
            bail!("{origin}: the EMA holds {theirs:?}, but this run keeps an EMA of {mine:?}");
        }
        if meta.decay != self.decay {
            bail!(
                "{origin}: EMA decay {} differs from this run's {}",
                meta.decay,
                self.decay
            );
        }
        for (n, e) in self.shadow.iter_mut() {
            let key = format!("{EMA_PREFIX}{n}");
            let t = tensors
                .get(&key)
                .with_context(|| format!("{origin}: tensor `{key}` is missing"))?;
            if t.dims() != e.dims() {
                bail!(
                    "{origin}: tensor `{key}` has shape {:?}, expected {:?}",
                    t.dims(),
                    e.dims()
                );
            }
            *e = t.to_dtype(e.dtype())?.to_device(e.device())?;
        }
        Ok(())
    }
}
