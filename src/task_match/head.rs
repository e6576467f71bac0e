//! A task-match head file: an ALOE head (kind `aloe_head`, docs/formats.md) whose metadata also
//! holds the benchmark settings it was trained under (`ljepa.task_match`: the question and the
//! instruction pool), so that the sweep asks the frozen head exactly the questions it learned.

use std::path::{Path, PathBuf};

use crate::error::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde_json::Value;

use super::benchmark::{repeat_per_choice, text_ids, Choices, TaskMatchSpec, Vocab, CHOICES};
use crate::data::slots::Manifest;
use crate::formats::{kind, metadata, KEY_SOURCE, KEY_TASK_MATCH};
use crate::io::LjepaFile;
use crate::io::{save_safetensors, sha256_file};
use crate::models::aloe::{Aloe, AloeConfig};

pub(crate) struct TaskHead {
    pub model: Aloe,
    pub spec: TaskMatchSpec,
    pub vocab: Vocab,
    pub path: PathBuf,
    pub sha256: String,
}

impl TaskHead {
    /// Opens a head written by `aloe train` (an exported head without the task-match settings
    /// is refused: train it on the slots first, `aloe train --init`).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let p = path.display();
        let file = LjepaFile::open_kind(path, kind::ALOE_HEAD, device)?;
        let spec: TaskMatchSpec = file
            .metadata
            .get(KEY_TASK_MATCH)
            .with_context(|| {
                format!("{p}: an ALOE head without task-match settings (`{KEY_TASK_MATCH}`); make one with `ljepa aloe train` (from this file with --init)")
            })
            .and_then(|s| {
                serde_json::from_str(s)
                    .with_context(|| format!("{p}: `{KEY_TASK_MATCH}` is not valid"))
            })?;
        let model = Aloe::from_file(&file, device)?;
        let vocab = Vocab::from_words(model.cfg.vocab.clone())
            .with_context(|| format!("{p}: vocabulary"))?;
        ensure!(
            spec.choices == CHOICES,
            "{p}: the head was trained with {} choices per question; the benchmark has {CHOICES}",
            spec.choices
        );
        Ok(Self {
            model,
            spec,
            vocab,
            path: path.to_path_buf(),
            sha256: sha256_file(path)?,
        })
    }

    /// The slots of `m` fit the head (N slots of D values).
    pub(crate) fn check_slots(&self, m: &Manifest) -> Result<()> {
        check_head_fits(&self.model.cfg, &self.path, m)
    }

    /// The four logits of every trajectory: `slots` [B,F,N,D] (already resampled to the head's
    /// frames), `choices` one per trajectory; `chunk` trajectories per forward (the logits do
    /// not depend on it: the head's inference path is batch-invariant).
    pub fn logits(
        &self,
        slots: &Tensor,
        choices: &[Choices],
        chunk: usize,
    ) -> Result<Vec<Vec<f32>>> {
        let b = slots.dim(0)?;
        ensure!(
            b == choices.len(),
            "{b} trajectories but {} choice sets",
            choices.len()
        );
        ensure!(chunk >= 1, "the head's batch must be at least 1");
        let c = &self.model.cfg;
        let mut out = Vec::with_capacity(b);
        for start in (0..b).step_by(chunk) {
            let len = chunk.min(b - start);
            let (q, ch) = text_ids(
                &self.vocab,
                &self.spec.question,
                c.question_len,
                c.choice_len,
                &choices[start..start + len],
                slots.device(),
            )?;
            let s = repeat_per_choice(&slots.narrow(0, start, len)?)?;
            let l = self
                .model
                .mc_logits_inference(&s, &q, &ch)?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1::<f32>()?;
            out.extend(l.chunks(CHOICES).map(<[f32]>::to_vec));
        }
        Ok(out)
    }
}

/// The head of configuration `cfg` (from the file `path`) reads the slots of `m`: N slots of D
/// values per frame.
pub(crate) fn check_head_fits(cfg: &AloeConfig, path: &Path, m: &Manifest) -> Result<()> {
    ensure!(
        cfg.num_slots == m.num_slots && cfg.slot_dim == m.slot_dim,
        "{}: the head reads {} slots of {} values per frame, but {} holds {} slots of {}",
        path.display(),
        cfg.num_slots,
        cfg.slot_dim,
        m.path.display(),
        m.num_slots,
        m.slot_dim
    );
    Ok(())
}

/// Writes a head file atomically: the model's tensors, its configuration, the task-match
/// settings and where it came from.
pub fn write_head(
    path: &Path,
    tensors: &[(String, Tensor)],
    cfg: &AloeConfig,
    spec: &TaskMatchSpec,
    source: &Value,
) -> Result<()> {
    let mut meta = metadata(kind::ALOE_HEAD, &serde_json::to_value(cfg)?);
    meta.insert(KEY_TASK_MATCH.to_string(), serde_json::to_string(spec)?);
    meta.insert(KEY_SOURCE.to_string(), source.to_string());
    save_safetensors(path, tensors, Some(meta))
        .with_context(|| format!("{}: cannot write the head", path.display()))
}
