//! The batch slot-extraction job: every demo of every task file under a data folder through the
//! VideoSAUR encoder, one output HDF5 per task file, and a manifest (split + normalisation
//! statistics) once all task files are done.
//!
//! Crash safety, in three layers:
//! - a finished task output exists only under its final name, and only once complete: it is
//!   written to a temporary sibling, fsynced, then renamed;
//! - finished demos of an unfinished task are kept as small per-demo files under
//!   `<out>/.partial/` (each written atomically), so a killed run loses at most one demo;
//! - every output is a pure function of (inputs, encoder, options): the slot-init noise of each
//!   demo is seeded from (seed, task file, demo number), so resumed and sharded runs write the
//!   same bytes as one uninterrupted run.
//!
//! Over 600 lines because the job's parts share one set of crash-safety rules that are easiest to
//! check side by side: the per-demo cache and its key, the task's lock and temporaries, the
//! output writer (whose handles must close before the rename), the listing that skips and cleans
//! finished tasks, and the manifest that only the last task's run builds. The reader of the
//! output is `data::slots`, the lock `data::lock`.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::error::{bail, ensure, err, Context, Result};
use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use ndarray::{Array1, Array2, Array3};
use serde::{Deserialize, Serialize};
use serde_json::json;
use sha2::{Digest, Sha256};

use super::libero::{list_task_files, read_int_attr, read_string_attr, Flip, TaskFile, Variant};
use super::lock::{Acquired, TaskLock};
use super::preprocess::preprocess_rgb;
use crate::formats::{
    kind, KEY_CACHE, MANIFEST_FORMAT, MANIFEST_NAME, PARTIAL_DIR, SLOTS_FORMAT,
    SLOTS_FORMAT_VERSION,
};
use crate::io::h5::{scalar_attr, untimed_group, vlen_str_attr};
use crate::io::LjepaFile;
use crate::io::{crash_point, remove_dead_temps, sha256_file, write_atomic, write_json_atomic};
use crate::models::ops::Precision;
use crate::models::videosaur::{VideoSaur, VideoSaurConfig};
use crate::util::seeded_normal;

/// Fraction of each task's demos (the last ones by number) held out as the test split.
pub const TEST_FRACTION: f64 = 0.1;

/// Which split an extraction's demos go to (`--split-role`). `Both`, the default, holds out the
/// last [`TEST_FRACTION`] of each task's demos as test ([`test_count`]); a study extracts each
/// set of its split manifest (`data::splits`) as a whole: its fine-tuning set as `Train`, its
/// test set as `Test`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitRole {
    /// Per task, the last ⌈10 %⌉ of the demos are test, the others train.
    #[default]
    Both,
    /// Every demo is train.
    Train,
    /// Every demo is test (the training statistics are then the test demos' own, see
    /// [`build_manifest`]).
    Test,
}

impl crate::util::Choice for SplitRole {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("both", Self::Both),
        ("train", Self::Train),
        ("test", Self::Test),
    ];
}

impl SplitRole {
    fn is_both(&self) -> bool {
        *self == Self::Both
    }

    /// Test demos among `n` demos of a task (the last ones by number).
    pub fn test_count(self, n: usize) -> usize {
        match self {
            Self::Both => test_count(n),
            Self::Train => 0,
            Self::Test => n,
        }
    }

    /// The manifest's `split_rule`.
    fn rule(self) -> String {
        match self {
            Self::Both => format!("per task, the last ceil({TEST_FRACTION} x demos) demos by demo number are test (at least one demo stays in train)"),
            Self::Train => "every demo is train (--split-role train)".to_string(),
            Self::Test => "every demo is test (--split-role test)".to_string(),
        }
    }
}

/// `--shard I/N`: this run handles task files number I, I+N, I+2N, … of the sorted listing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// I: this run's shard, 0-based, below `count`.
    pub index: usize,
    /// N: how many shards the task files are dealt to (at least 1).
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Self { index: 0, count: 1 }
    }
}

impl std::str::FromStr for Shard {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| err!("--shard {s}: expected I/N (0-based I, e.g. 0/4)"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| err!("--shard {s}: I is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| err!("--shard {s}: N is not a number"))?;
        ensure!(count > 0 && index < count, "--shard {s}: need 0 <= I < N");
        Ok(Self { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Positions (in the sorted listing of `n` files) that `shard` handles. Round-robin, so every
/// shard gets a mix of suites and file sizes; depends only on the listing, never on progress.
pub fn shard_indices(n: usize, shard: Shard) -> Vec<usize> {
    (0..n).filter(|i| i % shard.count == shard.index).collect()
}

/// What `ljepa extract` is asked to do ([`run`]).
#[derive(Debug, Clone)]
pub struct ExtractOptions {
    /// The exported encoder (a `videosaur_encoder` safetensors file).
    pub encoder: PathBuf,
    /// The data folder: every `*.hdf5` task file under it, in subfolders too, is extracted.
    pub data: PathBuf,
    /// The slots folder: one slot file per task file at the same relative path, then
    /// `manifest.json`; it must not be the data folder.
    pub out: PathBuf,
    /// K: every K-th raw frame is kept, and each kept frame's row stacks K actions (A = 7K).
    pub frameskip: usize,
    /// Frames per backbone batch.
    pub batch: usize,
    /// Where the encoder runs.
    pub device: Device,
    /// Which task files of the sorted listing this run handles (`--shard`).
    pub shard: Shard,
    /// Redo task files whose output exists (whatever its settings) and drop their cached demos.
    pub force: bool,
    /// Extraction seed: each demo's slot-init noise is seeded from (seed, task file, demo number).
    pub seed: u64,
    /// How stored frames are turned upright before encoding (`--flip`).
    pub flip: Flip,
    /// 0: the action of kept frame f is actions[f .. f+K]; 1: actions[f+1 ..= f+K] (the steps
    /// that lead from obs[f] to obs[f+K] in the released time alignment, docs/libero.md §2.4).
    /// None: by each file's variant ([`action_offset_for`]).
    pub action_offset: Option<usize>,
    /// Sleep after every demo (for the kill-and-resume test, which needs a slow run).
    pub pause_per_demo: Duration,
    /// Show the progress bar (frames encoded, ETA).
    pub progress: bool,
    /// Precision of the backbone's matrix products (`--dtype`).
    pub precision: Precision,
    /// Which split the demos go to (`--split-role`; default: the per-task test fraction).
    pub split_role: SplitRole,
    /// Another slots folder whose normalisation statistics this folder's manifest takes
    /// (`--stats-from`; a study's test set takes its fine-tuning set's) instead of its own.
    pub stats_from: Option<PathBuf>,
}

/// Everything an output depends on besides its inputs; stored in each output and checked on
/// resume, so outputs of different settings never mix in one folder.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct JobKey {
    /// SHA-256 (hex) of the encoder file.
    pub encoder_sha256: String,
    /// K (`--frameskip`): the kept-frame stride and the actions stacked per row.
    pub frameskip: usize,
    /// The setting (None: by file variant); each output also records the offset it used.
    pub action_offset: Option<usize>,
    /// The flip's name: `vertical`, `rotate180` or `none`.
    pub flip: String,
    /// The extraction seed (slot-init noise).
    pub seed: u64,
    /// `--dtype` of the backbone's products: f32 or bf16 slots never mix in one folder.
    #[serde(default = "f32_name")]
    pub dtype: String,
    /// `--split-role`: left out of the key's text (and of the outputs) when it is the default,
    /// so that default outputs and per-demo caches are those of builds before the option.
    #[serde(default, skip_serializing_if = "SplitRole::is_both")]
    pub split_role: SplitRole,
}

/// What outputs written before `--dtype` existed were computed in.
fn f32_name() -> String {
    Precision::F32.name().into()
}

/// Seconds spent per phase.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timings {
    /// SHA-256 of the source task files.
    pub hash: f64,
    /// Opening task files and reading their demos (images, actions, proprio).
    pub decode: f64,
    /// Resizing and normalising frames for the encoder (and, on the first demo encoded,
    /// loading the encoder onto the device).
    pub preprocess: f64,
    /// The backbone and the feature projection, in batches of `ExtractOptions::batch` frames.
    pub backbone: f64,
    /// Slot initialisation and the slot-attention scan over each demo's frames.
    pub slot_attention: f64,
    /// Writing per-demo cache files and the task outputs.
    pub write: f64,
}

impl Timings {
    fn total(&self) -> f64 {
        self.hash + self.decode + self.preprocess + self.backbone + self.slot_attention + self.write
    }
}

/// What one `extract` run did, printed by [`report`] and logged as JSON.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Task files in the data folder, outside the slots folder.
    pub tasks_total: usize,
    /// Of them, those this run's shard handles.
    pub tasks_in_shard: usize,
    /// Task files extracted by this run.
    pub tasks_done: usize,
    /// Task files whose output was already there with the same job key.
    pub tasks_skipped: usize,
    /// Task files another live run held the lock of (left to it).
    pub tasks_elsewhere: usize,
    /// Demos encoded by this run.
    pub demos_encoded: usize,
    /// Demos taken from the per-demo cache of an earlier, interrupted run.
    pub demos_resumed: usize,
    /// Kept frames encoded by this run (resumed demos' frames excluded).
    pub frames_encoded: usize,
    /// Wall time (s) from the listing to the end of the work loop (the manifest excluded).
    pub seconds: f64,
    /// `frames_encoded` per second of the work loop's wall time (the listing excluded; the
    /// encoder loads lazily, on the first demo to encode, so its load is inside).
    pub frames_per_second: f64,
    /// CPU time of this process over the work loop (user + system), to tell a slow machine from
    /// a shared one: on an idle machine it is close to seconds × cores used.
    pub cpu_seconds: f64,
    /// Seconds per phase, summed over the task files.
    pub timings: Timings,
    /// Task files that failed: (path relative to the data folder, the error).
    pub failed: Vec<(String, String)>,
    /// The manifest's path, when this run wrote it (the last task file of the folder finished
    /// here and nothing failed).
    pub manifest: Option<String>,
}

/// The action offset a file gets: the one given, or by its variant — 1 for the released files
/// (LIBERO's dataset script steps the environment, then records the observation, so `obs[t]`
/// follows `actions[t]` and the actions from kept frame f to f+K are steps f+1 … f+K), 0 for
/// OpenVLA's regenerated files (the observation is recorded before stepping). docs/libero.md §2.4.
pub fn action_offset_for(setting: Option<usize>, variant: Variant) -> usize {
    setting.unwrap_or(match variant {
        Variant::Released => 1,
        Variant::Derived => 0,
    })
}

/// Kept raw frame indices for a demo of `t` steps: every frame that has a full block of K
/// actions after it (given the offset).
pub fn kept_frames(t: usize, k: usize, offset: usize) -> Vec<usize> {
    let n = t.saturating_sub(offset) / k;
    (0..n).map(|i| i * k).collect()
}

/// Test demos of a task: the last ⌈10 %⌉ by number, keeping at least one training demo.
pub fn test_count(n: usize) -> usize {
    if n < 2 {
        return 0;
    }
    ((n as f64 * TEST_FRACTION).ceil() as usize).min(n - 1)
}

/// The slot-init seed of one demo, from (seed, task file name, demo number) only. The file name
/// (not the path) identifies the task, so the same demo gets the same slots however the data
/// folder is laid out or sharded.
pub fn demo_seed(seed: u64, task_file_name: &str, demo_index: usize) -> u64 {
    let h =
        Sha256::digest(format!("ljepa-extract/{seed}/{task_file_name}/{demo_index}").as_bytes());
    u64::from_le_bytes(h[..8].try_into().expect("8 bytes"))
}

fn rel_string(data: &Path, path: &Path) -> String {
    path.strip_prefix(data)
        .unwrap_or(path)
        .to_string_lossy()
        .replace('\\', "/")
}

/// Removes temporaries that a killed run left for `path` (this shard owns the task file).
fn remove_stale_temps(path: &Path) {
    let (Some(dir), Some(name)) = (path.parent(), path.file_name()) else {
        return;
    };
    let prefix = format!(".{}.", name.to_string_lossy());
    if let Ok(rd) = fs::read_dir(dir) {
        for e in rd.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with(&prefix) && n.ends_with(".tmp") {
                tracing::info!(file = %e.path().display(), "removing a temporary left by an interrupted run");
                let _ = fs::remove_file(e.path());
            }
        }
    }
}

/// User + system CPU seconds of this process so far (Linux /proc; 0 elsewhere).
fn process_cpu_seconds() -> f64 {
    let Ok(stat) = fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // fields after the parenthesised command name; utime and stime are fields 14 and 15
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    // field 3 is f[0] here; the clock tick is 100 Hz on every Linux configuration we target
    (ticks(11) + ticks(12)) / 100.0
}

/// Reads the job key stored in an output file.
pub fn read_job_key(path: &Path) -> Result<JobKey> {
    let f = hdf5::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let fmt = read_string_attr(&f, "format")
        .with_context(|| format!("{}: not an ljepa slot file", path.display()))?;
    ensure!(
        fmt == SLOTS_FORMAT,
        "{}: format is {fmt}, expected {SLOTS_FORMAT}",
        path.display()
    );
    Ok(JobKey {
        encoder_sha256: read_string_attr(&f, "encoder_sha256")?,
        frameskip: read_int_attr(&f, "frameskip")? as usize,
        action_offset: match read_string_attr(&f, "action_offset_setting") {
            Ok(s) if s == "auto" => None,
            Ok(s) => Some(s.parse().with_context(|| {
                format!(
                    "{}: action_offset_setting {s:?} is not auto or a number",
                    path.display()
                )
            })?),
            // files written before the setting existed hold the offset they used
            Err(_) => Some(read_int_attr(&f, "action_offset")? as usize),
        },
        flip: read_string_attr(&f, "flip")?,
        seed: f.attr("seed")?.read_scalar::<u64>()?,
        // files written before --dtype existed are f32
        dtype: read_string_attr(&f, "dtype").unwrap_or_else(|_| f32_name()),
        // files of the default role (and those written before the option) have no attribute
        split_role: match read_string_attr(&f, "split_role") {
            Err(_) => SplitRole::Both,
            Ok(s) => <SplitRole as crate::util::Choice>::from_name(&s).with_context(|| {
                format!(
                    "{}: split_role {s:?} is not both, train or test",
                    path.display()
                )
            })?,
        },
    })
}

/// One demo's extracted arrays.
struct DemoOut {
    index: usize,
    key: String,
    raw_len: usize,
    frames: Vec<usize>,
    noise_seed: u64,
    /// [T', N, D]
    slots: Vec<f32>,
    /// [T', 7K]
    actions: Vec<f32>,
    /// [T', 8]
    proprio: Vec<f32>,
}

struct Job<'a> {
    opts: &'a ExtractOptions,
    key: JobKey,
    encoder_name: String,
    encoder_config: serde_json::Value,
    /// (N slots, D) from the encoder's config: a task whose demos all come from the cache is
    /// written without ever loading the encoder's weights.
    slot_shape: (usize, usize),
    model: Option<VideoSaur>,
    timings: Timings,
    bar: ProgressBar,
}

impl Job<'_> {
    fn model(&mut self) -> Result<&VideoSaur> {
        if self.model.is_none() {
            let file = LjepaFile::open_kind(
                &self.opts.encoder,
                kind::VIDEOSAUR_ENCODER,
                &self.opts.device,
            )?;
            let mut model = VideoSaur::from_file(&file, &self.opts.device)?;
            model.set_precision(self.opts.precision);
            self.model = Some(model);
        }
        self.model
            .as_ref()
            .ok_or_else(|| err!("{}: the encoder did not load", self.opts.encoder.display()))
    }

    /// The per-demo cache key: the job key plus what could change the numerics (batch, device).
    fn cache_key(&self) -> String {
        format!(
            "{}|batch={}|device={:?}",
            serde_json::to_string(&self.key).expect("json"),
            self.opts.batch,
            self.opts.device.location()
        )
    }

    fn sync(&self) -> Result<()> {
        self.opts.device.synchronize()?;
        Ok(())
    }

    /// Encodes the kept frames of one demo: [T', N, D].
    fn encode(&mut self, demo: &super::libero::Demo, noise_seed: u64) -> Result<Vec<f32>> {
        let batch = self.opts.batch.max(1);
        let device = self.opts.device.clone();
        let t0 = Instant::now();
        let (n, (h, w)) = (demo.frames.len(), demo.hw);
        let model = self.model()?;
        let cfg = model.cfg.clone();
        let frames = preprocess_rgb(
            &demo.rgb,
            (n, h, w),
            cfg.image_size,
            cfg.image_mean,
            cfg.image_std,
            &device,
        )?;
        self.sync()?;
        let t1 = Instant::now();
        self.timings.preprocess += (t1 - t0).as_secs_f64();
        // a field borrow (not `self.model()`), so the timings below stay writable
        let model = self
            .model
            .as_ref()
            .ok_or_else(|| err!("{}: the encoder did not load", self.opts.encoder.display()))?;
        let mut feats = vec![];
        for start in (0..n).step_by(batch) {
            let len = batch.min(n - start);
            let bb = model.backbone_features(&frames.narrow(0, start, len)?)?;
            feats.push(model.features(&bb)?);
        }
        let features = Tensor::cat(&feats, 0)?.unsqueeze(0)?;
        self.opts.device.synchronize()?;
        let t2 = Instant::now();
        self.timings.backbone += (t2 - t1).as_secs_f64();
        let noise = seeded_normal(noise_seed, &[1, cfg.num_slots, cfg.slot_dim], &device)?;
        let slots0 = model.initial_slots(&noise)?;
        let (slots, _, _) = model.scan(&slots0, &features)?;
        let v = slots.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?;
        self.timings.slot_attention += t2.elapsed().as_secs_f64();
        crate::util::check_finite(&Tensor::from_slice(&v, v.len(), &Device::Cpu)?, "slots")?;
        Ok(v)
    }

    fn process_task(
        &mut self,
        path: &Path,
        rel: &str,
        out_path: &Path,
        summary: &mut Summary,
    ) -> Result<()> {
        let th = Instant::now();
        let source_sha = sha256_file(path)?;
        self.timings.hash += th.elapsed().as_secs_f64();
        let td = Instant::now();
        let task = TaskFile::open(path)?;
        self.timings.decode += td.elapsed().as_secs_f64();
        let k = self.opts.frameskip;
        let o = action_offset_for(self.opts.action_offset, task.variant);
        for d in &task.demos {
            ensure!(
                !kept_frames(d.len, k, o).is_empty(),
                "{}: data/{}: {} steps is too short for frameskip {k} (action offset {o})",
                path.display(),
                d.key,
                d.len
            );
        }
        remove_stale_temps(out_path);
        let partial = self
            .opts
            .out
            .join(PARTIAL_DIR)
            .join(rel.trim_end_matches(".hdf5"));
        if self.opts.force && partial.exists() {
            fs::remove_dir_all(&partial)
                .with_context(|| format!("{}: cannot clear", partial.display()))?;
        }
        fs::create_dir_all(&partial)
            .with_context(|| format!("{}: cannot create", partial.display()))?;
        // the source hash is part of the key: a re-downloaded file never reuses old demos
        let cache_key = format!("{}|source={source_sha}", self.cache_key());
        let file_name = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let mut outs = vec![];
        for d in &task.demos {
            let frames = kept_frames(d.len, k, o);
            let noise_seed = demo_seed(self.opts.seed, &file_name, d.index);
            let cache = partial.join(format!("demo_{}.safetensors", d.index));
            let cached = read_cache(&cache, &cache_key, frames.len())?;
            // a demo finished by an earlier (killed) run needs its actions and proprio, not its images
            let image_frames: &[usize] = if cached.is_some() { &[] } else { &frames };
            let td = Instant::now();
            let demo = task.read_demo(d, image_frames, self.opts.flip)?;
            self.timings.decode += td.elapsed().as_secs_f64();
            let slots = match cached {
                Some(s) => {
                    summary.demos_resumed += 1;
                    s
                }
                None => {
                    let s = self.encode(&demo, noise_seed).with_context(|| {
                        format!("{}: data/{}: encoding failed", path.display(), d.key)
                    })?;
                    let tw = Instant::now();
                    let (n_slots, d_slot) = self.slot_shape;
                    let t = Tensor::from_slice(&s, (frames.len(), n_slots, d_slot), &Device::Cpu)?;
                    crate::io::save_safetensors(
                        &cache,
                        &[("slots".to_string(), t)],
                        Some(HashMap::from([(KEY_CACHE.to_string(), cache_key.clone())])),
                    )?;
                    self.timings.write += tw.elapsed().as_secs_f64();
                    summary.demos_encoded += 1;
                    summary.frames_encoded += frames.len();
                    s
                }
            };
            self.bar.inc(frames.len() as u64);
            let mut actions = Vec::with_capacity(frames.len() * 7 * k);
            let mut proprio = Vec::with_capacity(frames.len() * 8);
            for &f in &frames {
                actions.extend(
                    demo.actions[(f + o) * 7..(f + o + k) * 7]
                        .iter()
                        .map(|&x| x as f32),
                );
                proprio.extend(demo.proprio[f * 8..f * 8 + 8].iter().map(|&x| x as f32));
            }
            outs.push(DemoOut {
                index: d.index,
                key: d.key.clone(),
                raw_len: d.len,
                frames,
                noise_seed,
                slots,
                actions,
                proprio,
            });
            if !self.opts.pause_per_demo.is_zero() {
                std::thread::sleep(self.opts.pause_per_demo);
            }
        }
        let tw = Instant::now();
        self.write_output(out_path, rel, &source_sha, &task, o, &outs)?;
        self.timings.write += tw.elapsed().as_secs_f64();
        // the caller removes the partial files once the lock is released (they outlive a
        // failed write, for the next run)
        Ok(())
    }

    fn write_output(
        &self,
        out_path: &Path,
        rel: &str,
        source_sha: &str,
        task: &TaskFile,
        action_offset: usize,
        demos: &[DemoOut],
    ) -> Result<()> {
        let (n_slots, d_slot) = self.slot_shape;
        let k = self.opts.frameskip;
        write_atomic(out_path, |tmp| {
            let f = hdf5::File::create(tmp)?;
            vlen_str_attr(&f, "format", SLOTS_FORMAT)?;
            scalar_attr::<i64>(&f, "format_version", i64::from(SLOTS_FORMAT_VERSION))?;
            vlen_str_attr(&f, "ljepa_version", env!("CARGO_PKG_VERSION"))?;
            vlen_str_attr(&f, "encoder_file", &self.encoder_name)?;
            vlen_str_attr(&f, "encoder_sha256", &self.key.encoder_sha256)?;
            vlen_str_attr(&f, "encoder_config", &self.encoder_config.to_string())?;
            scalar_attr::<i64>(&f, "frameskip", k as i64)?;
            scalar_attr::<i64>(&f, "action_offset", action_offset as i64)?;
            vlen_str_attr(
                &f,
                "action_offset_setting",
                &self
                    .opts
                    .action_offset
                    .map_or("auto".to_string(), |o| o.to_string()),
            )?;
            vlen_str_attr(&f, "flip", &self.key.flip)?;
            scalar_attr::<u64>(&f, "seed", self.key.seed)?;
            vlen_str_attr(&f, "dtype", &self.key.dtype)?;
            if !self.key.split_role.is_both() {
                vlen_str_attr(
                    &f,
                    "split_role",
                    crate::util::Choice::name(self.key.split_role),
                )?;
            }
            vlen_str_attr(
                &f,
                "matmul_kernel",
                &self.opts.precision.kernel_name(&self.opts.device),
            )?;
            vlen_str_attr(&f, "source_file", rel)?;
            vlen_str_attr(&f, "source_sha256", source_sha)?;
            vlen_str_attr(
                &f,
                "source_variant",
                &format!("{:?}", task.variant).to_lowercase(),
            )?;
            vlen_str_attr(&f, "task_name", &task.task_name)?;
            vlen_str_attr(&f, "scene", &task.scene)?;
            vlen_str_attr(&f, "suite", task.suite.as_deref().unwrap_or(""))?;
            vlen_str_attr(&f, "language", &task.language)?;
            vlen_str_attr(
                &f,
                "language_stored",
                task.language_stored.as_deref().unwrap_or(""),
            )?;
            scalar_attr::<i64>(&f, "num_slots", n_slots as i64)?;
            scalar_attr::<i64>(&f, "slot_dim", d_slot as i64)?;
            scalar_attr::<i64>(&f, "action_dim", 7 * k as i64)?;
            scalar_attr::<i64>(&f, "proprio_dim", 8)?;
            // every group and dataset handle is dropped at the end of this block: the file is
            // only complete on disk once the last handle is closed, and it must be complete
            // before the rename (a kill -9 right after it left an unreadable "finished" file)
            {
                let data = untimed_group(&f, "data")?;
                scalar_attr::<i64>(&data, "num_demos", demos.len() as i64)?;
                scalar_attr::<i64>(
                    &data,
                    "total",
                    demos.iter().map(|d| d.frames.len() as i64).sum(),
                )?;
                let n_test = self.key.split_role.test_count(demos.len());
                for (i, d) in demos.iter().enumerate() {
                    let t = d.frames.len();
                    let g = untimed_group(&data, &d.key)?;
                    g.new_dataset_builder()
                        .with_data(&Array3::from_shape_vec(
                            (t, n_slots, d_slot),
                            d.slots.clone(),
                        )?)
                        .create("slots")?;
                    g.new_dataset_builder()
                        .with_data(&Array2::from_shape_vec((t, 7 * k), d.actions.clone())?)
                        .create("actions")?;
                    g.new_dataset_builder()
                        .with_data(&Array2::from_shape_vec((t, 8), d.proprio.clone())?)
                        .create("proprio")?;
                    g.new_dataset_builder()
                        .with_data(&Array1::from_iter(d.frames.iter().map(|&x| x as i64)))
                        .create("frame_index")?;
                    vlen_str_attr(&g, "source_demo", &d.key)?;
                    scalar_attr::<i64>(&g, "demo_index", d.index as i64)?;
                    scalar_attr::<i64>(&g, "num_samples", d.raw_len as i64)?;
                    scalar_attr::<i64>(&g, "num_frames", t as i64)?;
                    scalar_attr::<u64>(&g, "noise_seed", d.noise_seed)?;
                    vlen_str_attr(
                        &g,
                        "split",
                        if i + n_test >= demos.len() {
                            "test"
                        } else {
                            "train"
                        },
                    )?;
                }
            }
            f.flush()?;
            f.close()?;
            Ok(())
        })
    }
}

/// Lock file of the task `rel` (its path relative to the data folder) under `out`.
fn lock_path(out: &Path, rel: &str) -> PathBuf {
    out.join(PARTIAL_DIR).join(format!("{rel}.lock"))
}

/// What a killed run may have left of a task whose output is in place: its lock file (unless a
/// live run holds it) and its per-demo files.
fn clean_finished(out: &Path, rel: &str) {
    let lock = lock_path(out, rel);
    if lock.exists() {
        if let Ok(Acquired::Mine(l)) = TaskLock::try_acquire(&lock) {
            l.release_and_remove();
        }
    }
    remove_partial(out, rel);
}

/// Removes the per-demo files of a finished task, and the folders above them once empty.
fn remove_partial(out: &Path, rel: &str) {
    let root = out.join(PARTIAL_DIR);
    let partial = root.join(rel.trim_end_matches(".hdf5"));
    if partial.exists() {
        let _ = fs::remove_dir_all(&partial);
    }
    let mut dir = partial.parent();
    while let Some(d) = dir {
        // remove_dir refuses non-empty folders, which belong to unfinished tasks
        if !d.starts_with(&root) || fs::remove_dir(d).is_err() {
            break;
        }
        dir = d.parent();
    }
}

/// A finished demo from the per-demo cache, when it was made with the same settings.
fn read_cache(path: &Path, key: &str, frames: usize) -> Result<Option<Vec<f32>>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(&bytes) else {
        return Ok(None);
    };
    let same = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(KEY_CACHE))
        .map(|k| k == key)
        .unwrap_or(false);
    if !same {
        return Ok(None);
    }
    let Ok(st) = safetensors::SafeTensors::deserialize(&bytes) else {
        return Ok(None);
    };
    let Ok(view) = st.tensor("slots") else {
        return Ok(None);
    };
    if view.dtype() != safetensors::Dtype::F32 || view.shape().first() != Some(&frames) {
        return Ok(None);
    }
    Ok(Some(
        view.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    ))
}

/// Output path of a task file: the same relative path under `out`.
pub fn output_path(data: &Path, out: &Path, input: &Path) -> PathBuf {
    out.join(input.strip_prefix(data).unwrap_or(input))
}

/// Runs the job. Failures of single task files are collected in the summary (the caller exits
/// non-zero); errors that stop everything (bad encoder, bad folder) are returned.
pub fn run(opts: &ExtractOptions) -> Result<Summary> {
    ensure!(opts.frameskip >= 1, "--frameskip must be at least 1");
    ensure!(opts.batch >= 1, "--batch must be at least 1");
    ensure!(
        opts.action_offset.is_none_or(|o| o <= 1),
        "--action-offset must be 0 or 1"
    );
    ensure!(opts.data.is_dir(), "{}: not a folder", opts.data.display());
    let start = Instant::now();
    let files = list_task_files(&opts.data)?;
    ensure!(
        !files.is_empty(),
        "{}: no .hdf5 task files (looked in it and its subfolders)",
        opts.data.display()
    );
    // the encoder is checked before anything is created, so a bad one leaves no folder behind
    let encoder_file = LjepaFile::open_kind(&opts.encoder, kind::VIDEOSAUR_ENCODER, &Device::Cpu)?;
    let enc_cfg: VideoSaurConfig = encoder_file.parse_config()?;
    let slot_shape = (enc_cfg.num_slots, enc_cfg.slot_dim);
    let out_existed = opts.out.exists();
    fs::create_dir_all(&opts.out)
        .with_context(|| format!("--out {}: cannot create", opts.out.display()))?;
    let result = run_in(opts, files, encoder_file, slot_shape, start);
    // a run that finished nothing leaves no empty folders behind in a folder it created
    // (cached demos of failed tasks stay, for the next run)
    if !out_existed
        && result
            .as_ref()
            .map_or(true, |s| s.tasks_done + s.tasks_skipped == 0)
    {
        prune_empty_dirs(&opts.out);
    }
    result
}

/// Removes the empty folders under `dir`, and `dir` itself when it ends empty.
fn prune_empty_dirs(dir: &Path) -> bool {
    let Ok(rd) = fs::read_dir(dir) else {
        return false;
    };
    let mut empty = true;
    for e in rd.flatten() {
        let p = e.path();
        if !(p.is_dir() && prune_empty_dirs(&p)) {
            empty = false;
        }
    }
    empty && fs::remove_dir(dir).is_ok()
}

/// A task file still to extract: its path, its output path, and its kept frames (for the bar).
type Pending = (PathBuf, PathBuf, u64);

fn run_in(
    opts: &ExtractOptions,
    files: Vec<PathBuf>,
    encoder_file: LjepaFile,
    slot_shape: (usize, usize),
    start: Instant,
) -> Result<Summary> {
    let files = inputs_outside_out(opts, files)?;
    let key = JobKey {
        encoder_sha256: sha256_file(&opts.encoder)?,
        frameskip: opts.frameskip,
        action_offset: opts.action_offset,
        flip: opts.flip.to_string(),
        seed: opts.seed,
        dtype: opts.precision.name().into(),
        split_role: opts.split_role,
    };
    // read and checked before any work: a source that cannot serve is refused up front
    let stats_from = opts
        .stats_from
        .as_deref()
        .map(StatsSource::read)
        .transpose()?;
    if let Some(src) = &stats_from {
        src.check_fits(&key)?;
    }
    let mine = shard_indices(files.len(), opts.shard);
    let mut summary = Summary {
        tasks_total: files.len(),
        tasks_in_shard: mine.len(),
        ..Default::default()
    };
    let (pending, total_frames) = plan(opts, &files, &mine, &key, &mut summary);
    tracing::info!(
        shard = %opts.shard,
        files = files.len(),
        in_shard = mine.len(),
        done_already = summary.tasks_skipped,
        to_do = pending.len(),
        frames = total_frames,
        frameskip = opts.frameskip,
        "slot extraction"
    );
    // log lines (each task's, the workers' warnings) are written around the bar
    let template =
        "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames  {per_sec}  ETA {eta}  {wide_msg}";
    let (bar, _shown) =
        crate::progress::bar(total_frames, template, opts.progress && total_frames > 0);
    let mut job = Job {
        opts,
        key: key.clone(),
        encoder_name: opts
            .encoder
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        encoder_config: encoder_file.config.clone(),
        slot_shape,
        model: None,
        timings: Timings::default(),
        bar: bar.clone(),
    };
    drop(encoder_file);
    let loop_start = Instant::now();
    let cpu_start = process_cpu_seconds();
    work_loop(opts, &pending, &mut job, &mut summary);
    bar.finish_and_clear();
    // throughput over the work loop: the listing is excluded, the encoder's load is not (it
    // loads lazily, on the first demo to encode)
    let loop_secs = loop_start.elapsed().as_secs_f64();
    summary.cpu_seconds = process_cpu_seconds() - cpu_start;
    summary.timings = job.timings.clone();
    summary.seconds = start.elapsed().as_secs_f64();
    summary.frames_per_second = if loop_secs > 0.0 {
        summary.frames_encoded as f64 / loop_secs
    } else {
        0.0
    };
    finish_manifest(opts, &files, &key, stats_from.as_ref(), &mut summary)?;
    Ok(summary)
}

/// The task files that are not inside the output folder.
fn inputs_outside_out(opts: &ExtractOptions, files: Vec<PathBuf>) -> Result<Vec<PathBuf>> {
    // Outputs mirror the inputs' relative paths, so the two folders must differ, and outputs
    // inside the data folder must not be taken for inputs.
    let (data_abs, out_abs) = (fs::canonicalize(&opts.data)?, fs::canonicalize(&opts.out)?);
    ensure!(
        data_abs != out_abs,
        "--out {} is the data folder; outputs would replace the inputs",
        opts.out.display()
    );
    let files: Vec<PathBuf> = files
        .into_iter()
        .filter(|p| {
            fs::canonicalize(p)
                .map(|c| !c.starts_with(&out_abs))
                .unwrap_or(true)
        })
        .collect();
    ensure!(
        !files.is_empty(),
        "{}: no task files outside the output folder",
        opts.data.display()
    );
    Ok(files)
}

/// What is left to do in this shard, and how many frames that is (for the progress bar).
/// Outputs already done with the same settings are counted as skipped; outputs of other
/// settings and unreadable task files are failures.
fn plan(
    opts: &ExtractOptions,
    files: &[PathBuf],
    mine: &[usize],
    key: &JobKey,
    summary: &mut Summary,
) -> (Vec<Pending>, u64) {
    let mut pending = vec![];
    let mut total_frames = 0u64;
    for &i in mine {
        let path = &files[i];
        let out_path = output_path(&opts.data, &opts.out, path);
        if out_path.exists() && !opts.force {
            match read_job_key(&out_path) {
                Ok(k) if k == *key => {
                    summary.tasks_skipped += 1;
                    // a run killed between the rename and the clean-up leaves the demo files
                    // and its lock file
                    clean_finished(&opts.out, &rel_string(&opts.data, path));
                    tracing::debug!(file = %out_path.display(), "already done");
                }
                Ok(k) => summary.failed.push((
                    rel_string(&opts.data, path),
                    format!(
                        "{} exists but was made with other settings ({k:?}); use --force to redo it or another --out",
                        out_path.display()
                    ),
                )),
                Err(e) => summary.failed.push((
                    rel_string(&opts.data, path),
                    format!("{}: exists but cannot be read ({e:#}); delete it or use --force", out_path.display()),
                )),
            }
            continue;
        }
        match TaskFile::open(path) {
            Ok(t) => {
                let frames = t
                    .demos
                    .iter()
                    .map(|d| {
                        let o = action_offset_for(opts.action_offset, t.variant);
                        kept_frames(d.len, opts.frameskip, o).len() as u64
                    })
                    .sum::<u64>();
                total_frames += frames;
                pending.push((path.clone(), out_path, frames));
            }
            Err(e) => {
                tracing::error!("{e:#}");
                summary
                    .failed
                    .push((rel_string(&opts.data, path), format!("{e:#}")));
            }
        }
    }
    (pending, total_frames)
}

/// Extracts each pending task file under its lock; a task's failure is recorded in the
/// summary and the loop goes on.
fn work_loop(opts: &ExtractOptions, pending: &[Pending], job: &mut Job, summary: &mut Summary) {
    let bar = job.bar.clone();
    for (path, out_path, frames) in pending {
        let rel = rel_string(&opts.data, path);
        bar.set_message(rel.clone());
        // One run per task file at a time: concurrent runs and overlapping shards leave each
        // other's temporaries and caches alone (data::lock).
        let lock = match TaskLock::try_acquire(&lock_path(&opts.out, &rel)) {
            Ok(Acquired::Mine(l)) => l,
            Ok(Acquired::HeldBy(who)) => {
                tracing::info!(file = %rel, holder = %who, "being extracted by another run; left to it");
                summary.tasks_elsewhere += 1;
                bar.inc(*frames);
                continue;
            }
            Err(e) => {
                tracing::error!("{e:#}");
                summary.failed.push((rel, format!("{e:#}")));
                continue;
            }
        };
        // another run may have finished it between the listing above and the lock
        if !opts.force && out_path.exists() && read_job_key(out_path).is_ok_and(|k| k == job.key) {
            lock.release_and_remove();
            remove_partial(&opts.out, &rel);
            summary.tasks_skipped += 1;
            bar.inc(*frames);
            continue;
        }
        let t0 = Instant::now();
        let before = summary.frames_encoded;
        let resumed_before = summary.demos_resumed;
        let result = job.process_task(path, &rel, out_path, summary);
        lock.release_and_remove();
        match result {
            Ok(()) => {
                // the partial files go only once the final output is in place
                remove_partial(&opts.out, &rel);
                crash_point(&format!("cleaned:{rel}"));
                summary.tasks_done += 1;
                let secs = t0.elapsed().as_secs_f64();
                tracing::info!(
                    file = %rel,
                    frames = summary.frames_encoded - before,
                    resumed_demos = summary.demos_resumed - resumed_before,
                    seconds = format!("{secs:.1}"),
                    "task done"
                );
            }
            Err(e) => {
                tracing::error!("{e:#}");
                // the task's cache folder stays only if it holds finished demos
                prune_empty_dirs(&opts.out.join(PARTIAL_DIR));
                summary.failed.push((rel, format!("{e:#}")));
            }
        }
    }
}

/// Writes the manifest once every task file of the folder has its output and nothing failed.
fn finish_manifest(
    opts: &ExtractOptions,
    files: &[PathBuf],
    key: &JobKey,
    stats_from: Option<&StatsSource>,
    summary: &mut Summary,
) -> Result<()> {
    // The manifest needs every task file of the folder, whichever shard made it.
    let missing: Vec<&PathBuf> = files
        .iter()
        .filter(|p| !output_path(&opts.data, &opts.out, p).exists())
        .collect();
    if missing.is_empty() && summary.failed.is_empty() {
        let m = build_manifest(&opts.data, &opts.out, files, key, stats_from)?;
        summary.manifest = Some(m.display().to_string());
    } else if summary.failed.is_empty() {
        tracing::info!(
            waiting_for = missing.len(),
            "manifest not written yet: other shards or runs still have task files to finish (the last of them, or any later run, builds it)"
        );
    }
    Ok(())
}

#[derive(Default)]
struct Moments {
    n: u64,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
}

impl Moments {
    fn add(&mut self, rows: &[f32], dim: usize) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; dim];
            self.sumsq = vec![0.0; dim];
        }
        for r in rows.chunks_exact(dim) {
            for (j, &x) in r.iter().enumerate() {
                self.sum[j] += x as f64;
                self.sumsq[j] += (x as f64) * (x as f64);
            }
            self.n += 1;
        }
    }

    fn to_json(&self) -> serde_json::Value {
        let n = self.n.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self
            .sumsq
            .iter()
            .zip(&mean)
            .map(|(q, m)| (q / n - m * m).max(0.0).sqrt())
            .collect();
        json!({"mean": mean, "std": std, "count": self.n})
    }
}

/// The normalisation statistics of another slots folder (`--stats-from`), as its manifest holds
/// them, with where they came from.
#[derive(Debug, Clone)]
pub struct StatsSource {
    /// The folder's `manifest.json`.
    pub manifest: PathBuf,
    /// SHA-256 of that manifest.
    pub sha256: String,
    /// Its frameskip, which fixes the action statistics' width (7 × K).
    pub frameskip: usize,
    /// Its `stats` object (`split`, `action`, `proprio`).
    pub stats: serde_json::Value,
}

impl StatsSource {
    /// Reads the statistics of the slots folder `dir` (its `manifest.json`, checked as
    /// `report` reads it).
    pub fn read(dir: &Path) -> Result<Self> {
        let m = crate::data::slots::Manifest::open(dir)
            .with_context(|| format!("--stats-from {}", dir.display()))?;
        let frameskip = m
            .raw
            .get("frameskip")
            .and_then(|v| v.as_u64())
            .with_context(|| format!("{}: frameskip is missing", m.path.display()))?
            as usize;
        Ok(Self {
            manifest: m.path.clone(),
            sha256: m.sha256.clone(),
            frameskip,
            stats: m.raw["stats"].clone(),
        })
    }

    /// Refuses a source whose action statistics do not fit this job's rows (another frameskip).
    pub fn check_fits(&self, key: &JobKey) -> Result<()> {
        ensure!(
            self.frameskip == key.frameskip,
            "--stats-from {}: made with frameskip {}, this folder with {}: its action statistics do not fit",
            self.manifest.display(),
            self.frameskip,
            key.frameskip
        );
        Ok(())
    }
}

/// Reads every task output and writes `<out>/manifest.json` atomically; its statistics are its
/// own training demos' (or test demos', for a test-only folder), or `stats_from`'s.
pub fn build_manifest(
    data: &Path,
    out: &Path,
    files: &[PathBuf],
    key: &JobKey,
    stats_from: Option<&StatsSource>,
) -> Result<PathBuf> {
    if let Some(src) = stats_from {
        src.check_fits(key)?;
    }
    let mut tasks = vec![];
    let (mut act, mut pro) = (Moments::default(), Moments::default());
    let (mut n_demos, mut n_train, mut n_frames, mut n_train_frames) =
        (0usize, 0usize, 0usize, 0usize);
    let mut first: Option<(serde_json::Value, String, i64, i64)> = None;
    let stats_split = match key.split_role {
        SplitRole::Test => "test",
        SplitRole::Both | SplitRole::Train => "train",
    };
    for p in files {
        let rel = rel_string(data, p);
        let op = output_path(data, out, p);
        let k = read_job_key(&op)?;
        ensure!(
            &k == key,
            "{}: made with other settings ({k:?}) than this run ({key:?}); the folder mixes jobs",
            op.display()
        );
        let f = hdf5::File::open(&op)?;
        let enc_cfg: serde_json::Value =
            serde_json::from_str(&read_string_attr(&f, "encoder_config")?)?;
        let enc_name = read_string_attr(&f, "encoder_file")?;
        let n_slots = read_int_attr(&f, "num_slots")?;
        let d_slot = read_int_attr(&f, "slot_dim")?;
        if first.is_none() {
            first = Some((enc_cfg, enc_name, n_slots, d_slot));
        }
        let g = f.group("data")?;
        let mut names: Vec<(usize, String)> = g
            .member_names()?
            .into_iter()
            .filter_map(|n| {
                n.strip_prefix("demo_")
                    .and_then(|i| i.parse().ok())
                    .map(|i| (i, n.clone()))
            })
            .collect();
        names.sort();
        let (mut train, mut test, mut demos) = (vec![], vec![], vec![]);
        let mut task_frames = 0;
        for (idx, name) in &names {
            let d = g.group(name)?;
            let split = read_string_attr(&d, "split")?;
            let frames = read_int_attr(&d, "num_frames")? as usize;
            task_frames += frames;
            demos.push(json!({"index": idx, "key": name, "frames": frames,
                              "raw_steps": read_int_attr(&d, "num_samples")?, "split": split}));
            if split == "train" {
                train.push(*idx);
                n_train_frames += frames;
            } else {
                test.push(*idx);
            }
            // the statistics of the training demos; a test-only folder has none, and takes
            // its own test demos' (recorded as such in `stats.split`)
            if split == stats_split {
                let a: Vec<f32> = d.dataset("actions")?.read_raw()?;
                let q: Vec<f32> = d.dataset("proprio")?.read_raw()?;
                act.add(&a, 7 * key.frameskip);
                pro.add(&q, 8);
            }
        }
        n_demos += names.len();
        n_train += train.len();
        n_frames += task_frames;
        let s = |n: &str| read_string_attr(&f, n);
        tasks.push(json!({
            "task": s("task_name")?,
            "suite": s("suite")?,
            "scene": s("scene")?,
            "language": s("language")?,
            "language_stored": s("language_stored")?,
            "source_file": rel,
            "source_sha256": s("source_sha256")?,
            "output_file": rel,
            "action_offset": read_int_attr(&f, "action_offset")?,
            "num_demos": names.len(),
            "num_frames": task_frames,
            "train": train,
            "test": test,
            "demos": demos,
        }));
    }
    let (enc_cfg, enc_name, n_slots, d_slot) = first.ok_or_else(|| err!("no task outputs"))?;
    let mut manifest = json!({
        "format": MANIFEST_FORMAT,
        "format_version": SLOTS_FORMAT_VERSION,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "encoder_file": enc_name,
        "encoder_sha256": key.encoder_sha256,
        "encoder_config": enc_cfg,
        "frameskip": key.frameskip,
        "action_offset": key.action_offset.map_or(json!("auto"), |o| json!(o)),
        "flip": key.flip,
        "seed": key.seed,
        "dtype": key.dtype,
        "num_slots": n_slots,
        "slot_dim": d_slot,
        "action_dim": 7 * key.frameskip,
        "proprio_dim": 8,
        "proprio_layout": "ee_pos(3) | ee_ori axis-angle(3) | gripper_states(2)",
        "split_rule": key.split_role.rule(),
        "tasks": tasks,
        "totals": {"tasks": files.len(), "demos": n_demos, "train_demos": n_train,
                   "test_demos": n_demos - n_train, "frames": n_frames, "train_frames": n_train_frames},
        "stats": match stats_from {
            None => json!({"split": stats_split, "action": act.to_json(), "proprio": pro.to_json()}),
            // the source's own split stays in `from`; `split` says they are not this folder's
            Some(src) => json!({"split": "stats-from", "action": src.stats["action"], "proprio": src.stats["proprio"],
                                "from": {"manifest": src.manifest.display().to_string(), "manifest_sha256": src.sha256,
                                         "split": src.stats["split"]}}),
        },
    });
    // recorded when it is not the default, so that a default manifest is that of earlier builds
    if !key.split_role.is_both() {
        manifest["split_role"] = json!(crate::util::Choice::name(key.split_role));
    }
    let path = out.join(MANIFEST_NAME);
    remove_dead_temps(out);
    write_json_atomic(&path, &manifest)?;
    tracing::info!(file = %path.display(), tasks = files.len(), demos = n_demos, "manifest written");
    Ok(path)
}

/// Prints the end-of-run summary (and returns an error listing failures, for the exit code).
pub fn report(s: &Summary) -> Result<()> {
    let t = &s.timings;
    let tot = t.total().max(1e-9);
    let pct = |x: f64| 100.0 * x / tot;
    eprintln!(
        "extract: {} task files in folder, {} in this shard: {} done now, {} already done, {} left to another run, {} failed",
        s.tasks_total,
        s.tasks_in_shard,
        s.tasks_done,
        s.tasks_skipped,
        s.tasks_elsewhere,
        s.failed.len()
    );
    eprintln!(
        "  demos encoded {} (+{} resumed from partial files), frames {} in {:.1} s: {:.2} frames/s ({:.1} CPU-s, {:.3} CPU-s/frame)",
        s.demos_encoded,
        s.demos_resumed,
        s.frames_encoded,
        s.seconds,
        s.frames_per_second,
        s.cpu_seconds,
        s.cpu_seconds / s.frames_encoded.max(1) as f64
    );
    eprintln!(
        "  time: hash {:.1}s ({:.0}%), decode {:.1}s ({:.0}%), preprocess {:.1}s ({:.0}%), backbone {:.1}s ({:.0}%), slot attention {:.1}s ({:.0}%), write {:.1}s ({:.0}%)",
        t.hash, pct(t.hash), t.decode, pct(t.decode), t.preprocess, pct(t.preprocess),
        t.backbone, pct(t.backbone), t.slot_attention, pct(t.slot_attention), t.write, pct(t.write)
    );
    tracing::info!(summary = %serde_json::to_string(s).unwrap_or_default(), "extract summary");
    if let Some(m) = &s.manifest {
        eprintln!("  manifest: {m}");
    }
    if !s.failed.is_empty() {
        let list: Vec<String> = s
            .failed
            .iter()
            .map(|(f, e)| format!("  {f}: {e}"))
            .collect();
        bail!(
            "{} task file(s) failed:\n{}",
            s.failed.len(),
            list.join("\n")
        );
    }
    Ok(())
}
