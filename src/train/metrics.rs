//! Per-step training metrics: one JSON object per line, flushed line by line, and the same
//! numbers through `tracing`.
//!
//! A line is `{"step":S,"loss":{...},"lr":{...},"grad_norm":G,"extra":{...}}`, where `step`
//! counts optimiser steps done (1 for the first). Maps are sorted by key, so two runs that
//! compute the same numbers write the same bytes. On resume from a checkpoint at step S the
//! file is cut back to its lines with step ≤ S, so that it ends up byte-equal to the file of
//! an uninterrupted run.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// One line of the metrics file (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct StepRecord {
    /// Optimiser steps done, 1 for the first.
    pub step: u64,
    /// Every loss term by name (and `total`).
    pub loss: BTreeMap<String, f64>,
    /// The learning rate of every parameter group at this step.
    pub lr: BTreeMap<String, f64>,
    /// Global gradient L2 norm before clipping.
    pub grad_norm: Option<f64>,
    /// Whatever else the caller records at this step (e.g. `hinge_active`); left out of the line
    /// when empty.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// Appends `StepRecord`s to a JSON-lines file, one flushed line per step.
pub struct MetricsWriter {
    path: PathBuf,
    file: File,
}

impl MetricsWriter {
    /// Starts a fresh file (an existing one is emptied).
    pub fn create(path: &Path) -> Result<Self> {
        crate::io::write_bytes_atomic(path, b"")?;
        Self::append(path)
    }

    /// Continues `path` after a resume at `step`: lines with a larger step (written after the
    /// checkpoint by the run that was killed) are dropped, as is a torn last line (no newline)
    /// left by a kill in mid-write. Any other unreadable line is an error naming the line.
    pub fn resume(path: &Path, step: u64) -> Result<Self> {
        let p = path.display();
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(e).with_context(|| format!("{p}: cannot read")),
        };
        let mut kept = String::new();
        let mut last = 0u64;
        let lines: Vec<&str> = text.split_inclusive('\n').collect();
        for (i, line) in lines.iter().enumerate() {
            let torn = i + 1 == lines.len() && !line.ends_with('\n');
            let rec: StepRecord = match serde_json::from_str(line.trim_end()) {
                Ok(r) => r,
                Err(_) if torn => break,
                Err(e) => bail!("{p}: line {} is not a metrics record ({e})", i + 1),
            };
            if rec.step > step {
                break;
            }
            if torn {
                // A complete record without its newline: the kill came between the two writes.
                kept.push_str(line);
                kept.push('\n');
            } else {
                kept.push_str(line);
            }
            last = rec.step;
        }
        if last != step {
            tracing::warn!(
                "{p}: the last kept metrics line is step {last}, but the run resumes at step {step}"
            );
        }
        crate::io::write_bytes_atomic(path, kept.as_bytes())?;
        Self::append(path)
    }

    fn append(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("{}: cannot open for appending", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// The file the records go to.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record as one line and flushes it; logs it at `info`.
    pub fn write(&mut self, rec: &StepRecord) -> Result<()> {
        let mut line = serde_json::to_string(rec)?;
        line.push('\n');
        // One write call per line, so that a kill leaves at most one torn line (the resume
        // tests make that torn line on purpose: half a line, then a crash point).
        let mut rest = line.as_bytes();
        if crate::io::crash_points_armed() {
            let (head, tail) = rest.split_at(rest.len() / 2);
            self.file.write_all(head).and_then(|_| self.file.flush())?;
            crate::io::crash_point(&format!("torn-line:{}", crate::io::file_label(&self.path)));
            rest = tail;
        }
        self.file
            .write_all(rest)
            .and_then(|_| self.file.flush())
            .with_context(|| format!("{}: cannot write", self.path.display()))?;
        crate::io::crash_point(&format!("line:{}", crate::io::file_label(&self.path)));
        tracing::info!(target: "train", step = rec.step, "{}", summary(rec));
        Ok(())
    }
}

/// `loss total=0.1234 pred=… | lr predictor=2.0e-4 … | grad_norm 1.23`
fn summary(rec: &StepRecord) -> String {
    let mut s = String::from("loss");
    for (k, v) in &rec.loss {
        s.push_str(&format!(" {k}={v:.6}"));
    }
    s.push_str(" | lr");
    for (k, v) in &rec.lr {
        s.push_str(&format!(" {k}={v:.3e}"));
    }
    if let Some(g) = rec.grad_norm {
        s.push_str(&format!(" | grad_norm {g:.4}"));
    }
    for (k, v) in &rec.extra {
        s.push_str(&format!(" | {k} {v}"));
    }
    s
}

/// The `extra.eval` of every line of an evaluation log (`eval.jsonl`), by step; an absent file
/// is an empty log. Each caller names the evaluation type it wrote.
pub(crate) fn read_evals<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<(u64, T)>> {
    let p = path.display();
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e).with_context(|| format!("{p}: cannot read")),
    };
    let mut out = vec![];
    for (i, line) in text.lines().enumerate() {
        let rec: StepRecord = serde_json::from_str(line)
            .with_context(|| format!("{p}: line {} is not an evaluation record", i + 1))?;
        let eval = rec
            .extra
            .get("eval")
            .cloned()
            .with_context(|| format!("{p}: line {} has no `eval`", i + 1))?;
        let r: T = serde_json::from_value(eval)
            .with_context(|| format!("{p}: line {} has an unreadable `eval`", i + 1))?;
        out.push((rec.step, r));
    }
    Ok(out)
}
