//! Reading the output of `ljepa extract` (written by `data::extract`): the manifest (split,
//! statistics) and per-demo slots, stacked actions and proprio from the per-task HDF5 files.
//!
//! A task is identified everywhere by its output file's path relative to the slots folder (the
//! manifest's `output_file`), never by its task name: the released `libero_10/` and OpenVLA's
//! `libero_10_no_noops/` hold files of the same name side by side.

use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde_json::Value;

use crate::formats::{MANIFEST_FORMAT, MANIFEST_NAME};
use crate::io::sha256_file;
use crate::models::cjepa::CjepaConfig;

/// Per-dimension z-score statistics. Dimensions whose std is below `STD_FLOOR` (constant over the
/// training split, e.g. an unused rotation axis) are left unscaled (std taken as 1), so that
/// normalising a condition's raw actions cannot blow up.
#[derive(Debug, Clone)]
pub struct Stats {
    /// Per-dimension mean over the statistics split's rows (`stats.<what>.mean`).
    pub mean: Vec<f32>,
    /// Per-dimension population std, with stds below [`STD_FLOOR`] replaced by 1.
    pub std: Vec<f32>,
}

/// The std below which a dimension counts as constant and is left unscaled (docs/protocol.md §2).
pub const STD_FLOOR: f32 = 1e-6;

impl Stats {
    fn from_json(v: &Value, what: &str, path: &Path) -> Result<Self> {
        let arr = |k: &str| -> Result<Vec<f32>> {
            v.get(k)
                .and_then(Value::as_array)
                .with_context(|| format!("{}: stats.{what}.{k} is missing", path.display()))?
                .iter()
                .map(|x| {
                    x.as_f64().map(|f| f as f32).with_context(|| {
                        format!("{}: stats.{what}.{k} holds a non-number", path.display())
                    })
                })
                .collect()
        };
        let (mean, std) = (arr("mean")?, arr("std")?);
        // `extract` writes square roots; a negative std is a hand edit that would flip signs
        if let Some(i) = std.iter().position(|&s| s < 0.0) {
            bail!(
                "{}: stats.{what}.std[{i}] is {}; a standard deviation cannot be negative",
                path.display(),
                std[i]
            );
        }
        ensure!(
            mean.len() == std.len() && !mean.is_empty(),
            "{}: stats.{what} mean/std lengths differ",
            path.display()
        );
        ensure!(
            mean.iter().chain(&std).all(|x| x.is_finite()),
            "{}: stats.{what} holds NaN",
            path.display()
        );
        let std = std
            .into_iter()
            .map(|s| if s < STD_FLOOR { 1.0 } else { s })
            .collect();
        Ok(Self { mean, std })
    }

    /// `(raw - mean) / std` over the last dimension of `raw` (`[.., D]`, D = the stats' width),
    /// broadcast over the leading ones, in `raw`'s dtype and on its device.
    pub fn normalise(&self, raw: &Tensor) -> Result<Tensor> {
        let d = raw.device();
        let mean = Tensor::new(self.mean.as_slice(), d)?.to_dtype(raw.dtype())?;
        let std = Tensor::new(self.std.as_slice(), d)?.to_dtype(raw.dtype())?;
        Ok(raw.broadcast_sub(&mean)?.broadcast_div(&std)?)
    }
}

/// One task file of a slots folder: its entry in the manifest's `tasks`.
#[derive(Debug, Clone)]
pub struct TaskEntry {
    /// The task name (file stem without `_demo`); not unique within a folder (the module docs say
    /// why), empty when the manifest has none.
    pub task: String,
    /// The task's identity: its output file relative to the slots folder (`output_file`).
    pub file: String,
    /// The slot file itself: the slots folder joined with `file`.
    pub output_file: PathBuf,
    /// The task's instruction (`language` in the manifest, as LIBERO derives it from the file
    /// name); empty when the manifest has none.
    pub language: String,
    /// Demo indices (`demo_<i>` numbers) of the training split.
    pub train: Vec<usize>,
    /// Demo indices of the test split; disjoint from `train`.
    pub test: Vec<usize>,
    /// (demo index, kept frames)
    pub frames: Vec<(usize, usize)>,
}

/// A slots folder's `manifest.json`, read and checked (docs/formats.md §3.2).
#[derive(Debug, Clone)]
pub struct Manifest {
    /// The slots folder.
    pub dir: PathBuf,
    /// `<dir>/manifest.json`.
    pub path: PathBuf,
    /// SHA-256 of the manifest file (hex): what consumers record instead of its path.
    pub sha256: String,
    /// The whole manifest as read, for the keys no field here carries.
    pub raw: Value,
    /// Object slots per frame, N.
    pub num_slots: usize,
    /// Slot width, D.
    pub slot_dim: usize,
    /// Width of a stacked action row, A = 7K (K = frameskip).
    pub action_dim: usize,
    /// Proprio width, P: 8 as `extract` writes it, ee_pos(3), ee_ori axis-angle(3),
    /// gripper_states(2).
    pub proprio_dim: usize,
    /// Normalisation statistics of the stacked actions (`stats.action`), A wide.
    pub action_stats: Stats,
    /// Normalisation statistics of the proprio (`stats.proprio`), `proprio_dim` wide.
    pub proprio_stats: Stats,
    /// The task files, in the manifest's order (sorted by path).
    pub tasks: Vec<TaskEntry>,
}

impl Manifest {
    /// Opens `<dir>/manifest.json`, written by `ljepa extract` once every task file is done.
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST_NAME);
        let p = path.display();
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!("{p}: cannot read the manifest (is {} the output folder of a finished `ljepa extract`?)", dir.display())
        })?;
        let raw: Value =
            serde_json::from_str(&text).with_context(|| format!("{p}: not valid JSON"))?;
        ensure!(
            raw.get("format").and_then(Value::as_str) == Some(MANIFEST_FORMAT),
            "{p}: not an ljepa slot manifest"
        );
        let num = |k: &str| -> Result<usize> {
            raw.get(k)
                .and_then(Value::as_u64)
                .map(|v| v as usize)
                .with_context(|| format!("{p}: `{k}` is missing"))
        };
        let stats = raw
            .get("stats")
            .with_context(|| format!("{p}: the normalisation statistics (`stats`) are missing"))?;
        let action_stats =
            Stats::from_json(stats.get("action").unwrap_or(&Value::Null), "action", &path)?;
        let proprio_stats = Stats::from_json(
            stats.get("proprio").unwrap_or(&Value::Null),
            "proprio",
            &path,
        )?;
        let mut tasks = vec![];
        for t in raw
            .get("tasks")
            .and_then(Value::as_array)
            .with_context(|| format!("{p}: `tasks` is missing"))?
        {
            let ids = |k: &str| -> Vec<usize> {
                t.get(k)
                    .and_then(Value::as_array)
                    .map(|a| {
                        a.iter()
                            .filter_map(Value::as_u64)
                            .map(|v| v as usize)
                            .collect()
                    })
                    .unwrap_or_default()
            };
            let frames = t
                .get("demos")
                .and_then(Value::as_array)
                .map(|a| {
                    a.iter()
                        .filter_map(|d| {
                            Some((
                                d.get("index")?.as_u64()? as usize,
                                d.get("frames")?.as_u64()? as usize,
                            ))
                        })
                        .collect()
                })
                .unwrap_or_default();
            let out = t
                .get("output_file")
                .and_then(Value::as_str)
                .with_context(|| format!("{p}: a task has no output_file"))?;
            ensure!(
                !out.is_empty()
                    && !Path::new(out).is_absolute()
                    && !out.split('/').any(|c| c == ".."),
                "{p}: output_file {out:?} is not a path inside the slots folder"
            );
            ensure!(
                !tasks.iter().any(|e: &TaskEntry| e.file == out),
                "{p}: output_file {out} is listed twice"
            );
            let (train, test) = (ids("train"), ids("test"));
            if let Some(d) = train.iter().find(|d| test.contains(d)) {
                bail!("{p}: {out}: demo {d} is in both the train and the test split");
            }
            tasks.push(TaskEntry {
                file: out.to_string(),
                task: t
                    .get("task")
                    .and_then(Value::as_str)
                    .unwrap_or("")
                    .to_string(),
                output_file: dir.join(out),
                language: t
                    .get("language")
                    .and_then(Value::as_str)
                    .unwrap_or("")
                    .to_string(),
                train,
                test,
                frames,
            });
        }
        let m = Self {
            dir: dir.to_path_buf(),
            sha256: sha256_file(&path)?,
            path: path.clone(),
            num_slots: num("num_slots")?,
            slot_dim: num("slot_dim")?,
            action_dim: num("action_dim")?,
            proprio_dim: num("proprio_dim")?,
            action_stats,
            proprio_stats,
            tasks,
            raw,
        };
        ensure!(
            m.action_stats.mean.len() == m.action_dim,
            "{p}: action stats have {} dims, action_dim is {}",
            m.action_stats.mean.len(),
            m.action_dim
        );
        ensure!(
            m.proprio_stats.mean.len() == m.proprio_dim,
            "{p}: proprio stats have {} dims, proprio_dim is {}",
            m.proprio_stats.mean.len(),
            m.proprio_dim
        );
        Ok(m)
    }
}

impl Manifest {
    /// The task whose output file is `file` (relative to the slots folder).
    pub fn task(&self, file: &str) -> Result<&TaskEntry> {
        self.tasks
            .iter()
            .find(|t| t.file == file)
            .with_context(|| format!("{}: no task with output_file {file}", self.path.display()))
    }

    /// Checks that these slots fit the predictor `cfg` read from `predictor` (before anything
    /// runs): the same encoder layout (N slots of D), the same stacked action width, proprio of
    /// the same width.
    pub fn check_predictor(&self, cfg: &CjepaConfig, predictor: &Path) -> Result<()> {
        let (pp, mp) = (predictor.display(), self.path.display());
        ensure!(
            cfg.num_slots == self.num_slots && cfg.slot_dim == self.slot_dim,
            "{pp}: the predictor takes {} object slots of {} values, but {mp} holds {} slots of {} (slots of another encoder configuration?)",
            cfg.num_slots,
            cfg.slot_dim,
            self.num_slots,
            self.slot_dim
        );
        if cfg.has_action() {
            ensure!(
                cfg.action_width() == self.action_dim,
                "{pp}: the predictor's action token takes {} values ({} × {}), the stacked actions in {mp} have {} (another frameskip?)",
                cfg.action_width(),
                cfg.action_dim,
                cfg.action_block,
                self.action_dim
            );
        }
        if cfg.proprio {
            ensure!(
                cfg.proprio_dim == self.proprio_dim,
                "{pp}: the predictor's proprio token takes {} values, the proprio in {mp} has {}",
                cfg.proprio_dim,
                self.proprio_dim
            );
        }
        Ok(())
    }
}

/// One demo's extracted arrays: slots [T,N,D], raw stacked actions [T,A], raw proprio [T,P].
#[derive(Debug, Clone)]
pub struct DemoArrays {
    /// The corrected slots of every kept frame, `[T',N,D]` f32.
    pub slots: Tensor,
    /// Raw stacked actions of every kept frame, `[T',A]` f32, not normalised.
    pub actions: Tensor,
    /// Raw proprio at every kept frame, `[T',P]` f32, not normalised.
    pub proprio: Tensor,
}

/// Reads `demo_<demo>` of `task`'s slot file onto `device`: each array's shape is checked
/// against the manifest's N, D, A and P, and every value must be finite.
pub fn read_demo(
    m: &Manifest,
    task: &TaskEntry,
    demo: usize,
    device: &Device,
) -> Result<DemoArrays> {
    let p = task.output_file.display();
    let f = hdf5::File::open(&task.output_file).with_context(|| format!("{p}: cannot open"))?;
    let g = f
        .group(&format!("data/demo_{demo}"))
        .with_context(|| format!("{p}: demo_{demo} is missing"))?;
    let read = |name: &str, width: &[usize]| -> Result<Tensor> {
        let ds = g
            .dataset(name)
            .with_context(|| format!("{p}: demo_{demo}/{name} is missing"))?;
        let shape = ds.shape();
        ensure!(
            shape.len() == width.len() + 1 && shape[1..] == *width,
            "{p}: demo_{demo}/{name} has shape {shape:?}, expected [T,{}]",
            width
                .iter()
                .map(|w| w.to_string())
                .collect::<Vec<_>>()
                .join(",")
        );
        let v: Vec<f32> = ds
            .read_raw()
            .with_context(|| format!("{p}: demo_{demo}/{name} cannot be read as f32"))?;
        if v.iter().any(|x| !x.is_finite()) {
            bail!("{p}: demo_{demo}/{name} holds NaN or infinite values");
        }
        Ok(Tensor::from_vec(v, shape, device)?)
    };
    let slots = read("slots", &[m.num_slots, m.slot_dim])?;
    let actions = read("actions", &[m.action_dim])?;
    let proprio = read("proprio", &[m.proprio_dim])?;
    Ok(DemoArrays {
        slots,
        actions,
        proprio,
    })
}
