//! Training windows from the output of `ljepa extract`: every run of T_h + T_p consecutive
//! frames (stride 1, the paper's §6.2; docs/protocol.md §2) of every training-split demo, with actions and proprio
//! normalised by the manifest's statistics (computed over the training split by `extract`).
//!
//! All training demos are held in memory (slots are small: N × D floats a frame); a batch is the
//! windows `epoch_batch(seed, step, …)` picks, so the order is a seeded per-epoch shuffle that a
//! resumed run recomputes without saved loader state.

use crate::error::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

use super::loss::Batch;
use crate::data::slots::{read_demo, Manifest};
use crate::models::cjepa::CjepaConfig;

struct Demo {
    slots: Tensor,
    actions: Tensor,
    proprio: Tensor,
}

/// Every training window of the slots folder's training split, with the demos' slots and normalised
/// actions and proprio held in memory.
pub struct Windows {
    demos: Vec<Demo>,
    /// (demo index into `demos`, first frame)
    index: Vec<(usize, usize)>,
    frames: usize,
    /// Training demos that gave at least one window (shorter demos are skipped with a warning).
    pub train_demos: usize,
}

impl Windows {
    /// Every window of `frames` frames of the training split.
    pub fn load(m: &Manifest, frames: usize, device: &Device) -> Result<Self> {
        let mut demos = vec![];
        let mut index = vec![];
        for task in &m.tasks {
            for &d in &task.train {
                let arr = read_demo(m, task, d, device)?;
                let t = arr.slots.dim(0)?;
                let p = task.output_file.display();
                ensure!(
                    arr.actions.dim(0)? == t && arr.proprio.dim(0)? == t,
                    "{p}: demo_{d} has {t} slot frames but {} action and {} proprio rows",
                    arr.actions.dim(0)?,
                    arr.proprio.dim(0)?
                );
                if t < frames {
                    tracing::warn!(
                        "{p}: demo_{d} has {t} frames, fewer than a window's {frames}; skipped"
                    );
                    continue;
                }
                let i = demos.len();
                index.extend((0..=t - frames).map(|s| (i, s)));
                demos.push(Demo {
                    slots: arr.slots,
                    actions: m.action_stats.normalise(&arr.actions)?,
                    proprio: m.proprio_stats.normalise(&arr.proprio)?,
                });
            }
        }
        ensure!(
            !index.is_empty(),
            "{}: no training demo has the {frames} frames a window needs",
            m.path.display()
        );
        Ok(Self {
            train_demos: demos.len(),
            demos,
            index,
            frames,
        })
    }

    /// How many windows (each demo of t frames gives t − frames + 1).
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Never true after `load` (it refuses a split with no window); for clippy's `len` convention.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The windows `ids` stacked into a batch, cast to `dtype`.
    pub fn batch(&self, ids: &[usize], cfg: &CjepaConfig, dtype: DType) -> Result<Batch> {
        let (mut s, mut a, mut p) = (vec![], vec![], vec![]);
        for &i in ids {
            let &(d, start) = self.index.get(i).context("window index out of range")?;
            let demo = &self.demos[d];
            s.push(demo.slots.narrow(0, start, self.frames)?);
            a.push(demo.actions.narrow(0, start, self.frames)?);
            p.push(demo.proprio.narrow(0, start, self.frames)?);
        }
        let stack =
            |v: Vec<Tensor>| -> Result<Tensor> { Ok(Tensor::stack(&v, 0)?.to_dtype(dtype)?) };
        Ok(Batch {
            slots: stack(s)?,
            actions: if cfg.has_action() {
                Some(stack(a)?)
            } else {
                None
            },
            proprio: if cfg.proprio { Some(stack(p)?) } else { None },
        })
    }
}
