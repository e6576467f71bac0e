//! Extracted slots as an observation robomimic reads: for each task file of a slot folder, an
//! HDF5 sidecar of the LIBERO file in which `data/demo_<i>/obs/<key>` holds that demo's slots,
//! one row per raw step, beside the file's own observations.
//!
//! The sidecar copies nothing large: its `data` group is a shallow copy of the source's (the
//! `data` and `demo_<i>` attributes robomimic and LIBERO read: `num_samples`, `env_args`,
//! `problem_info`, `model_file`, `init_state`, …), and every dataset of the source
//! (`actions`, `states`, `obs/agentview_rgb`, …) and every other root member (`mask`) is an HDF5
//! external link into the source file, stored as a path relative to the sidecar's folder (HDF5
//! resolves a relative target against the folder of the file holding the link, so the two
//! folders move together; the absolute path is recorded too). The only data written is the
//! slots themselves.
//!
//! Alignment ("hold"): extraction keeps the raw frames f = 0, K, 2K, … (K = frameskip, the
//! manifest's), so raw step t gets the slots of kept frame K·⌊t/K⌋, clamped to the last kept
//! frame for the tail steps after it (the steps without a full block of K actions, plus the
//! action offset). Each step's slots therefore come from a frame at or before it (never from
//! the future), and the frame they came from is written beside them as
//! `data/demo_<i>/<key>_frame_index` [T] int64.
//!
//! The slots are written flat, float32 [T, N·D] (slot n in columns n·D … (n+1)·D − 1): what
//! robomimic's low-dim observation handling and networks take (a 1-D shape per step).

use std::fs;
use std::path::{Component, Path, PathBuf};

use crate::error::{bail, ensure, Context, Result};
use ndarray::{Array1, Array2};
use serde_json::Value;

use super::extract::kept_frames;
use super::libero::{read_int_attr, read_string_attr, TaskFile};
use super::slots::{Manifest, TaskEntry};
use crate::formats::SLOTS_FORMAT;
use crate::io::h5::{scalar_attr, untimed_group, vlen_str_attr};
use crate::io::{sha256_file, write_atomic};
use hdf5::plist::ObjectCopy;

/// `format` root attribute of a sidecar.
pub const ROBOMIMIC_FORMAT: &str = "ljepa-robomimic";
/// `format_version` root attribute of a sidecar: the version of its layout.
pub const ROBOMIMIC_FORMAT_VERSION: i64 = 1;
/// How slot rows are aligned to raw steps (the `alignment` attribute).
pub const ALIGNMENT: &str = "hold";

/// The inputs and settings of `ljepa robomimic`: which slots go into which sidecars.
#[derive(Debug, Clone)]
pub struct RobomimicOptions {
    /// The output folder of `ljepa extract` (with its manifest).
    pub slots: PathBuf,
    /// The LIBERO data folder the slots were extracted from, or one of its task files.
    pub data: PathBuf,
    /// Output folder: one sidecar per task file, at the manifest's `output_file` path.
    pub out: PathBuf,
    /// The observation key (`obs/<key>`).
    pub key: String,
    /// Replace sidecars that exist.
    pub force: bool,
}

/// One sidecar written.
#[derive(Debug, Clone)]
pub struct Written {
    /// The sidecar's path.
    pub path: PathBuf,
    /// The LIBERO task file it links into.
    pub source: PathBuf,
    /// Demos the sidecar holds slots for.
    pub demos: usize,
    /// Raw steps written over all its demos (one slot row each).
    pub steps: usize,
}

/// One task, checked and ready to write.
struct Job {
    rel: String,
    source: PathBuf,
    source_sha: String,
    slot_file: PathBuf,
    out: PathBuf,
    task: TaskFile,
    frameskip: usize,
    action_offset: usize,
}

/// The raw frame whose slots raw step `t` holds, for a demo with `kept` kept frames.
pub fn hold_frame(t: usize, k: usize, kept: usize) -> usize {
    (t / k).min(kept.saturating_sub(1)) * k
}

fn check_key(key: &str) -> Result<()> {
    ensure!(
        !key.is_empty() && key != "." && key != ".." && !key.contains('/') && !key.contains('\0'),
        "--key {key:?}: an observation key must be a non-empty name without `/`"
    );
    Ok(())
}

fn canonical_or(p: &Path) -> PathBuf {
    fs::canonicalize(p).unwrap_or_else(|_| std::path::absolute(p).unwrap_or(p.to_path_buf()))
}

/// `to` relative to the folder `from` (both made absolute and canonical first).
fn relative_path(from: &Path, to: &Path) -> PathBuf {
    let (from, to) = (canonical_or(from), canonical_or(to));
    let a: Vec<Component> = from.components().collect();
    let b: Vec<Component> = to.components().collect();
    let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..a.len() {
        out.push("..");
    }
    for c in &b[common..] {
        out.push(c.as_os_str());
    }
    out
}

/// Checks everything (every task of the manifest against its source file and slot file, the
/// output paths) before writing anything; then writes one sidecar per task.
pub fn write_robomimic(opts: &RobomimicOptions) -> Result<Vec<Written>> {
    check_key(&opts.key)?;
    let m = Manifest::open(&opts.slots)?;
    let mp = m.path.display().to_string();
    let k = m
        .raw
        .get("frameskip")
        .and_then(Value::as_u64)
        .with_context(|| format!("{mp}: `frameskip` is missing"))? as usize;
    ensure!(k >= 1, "{mp}: frameskip is 0");
    let tasks = m
        .raw
        .get("tasks")
        .and_then(Value::as_array)
        .with_context(|| format!("{mp}: `tasks` is missing"))?;
    let field = |t: &Value, name: &str| -> Result<String> {
        t.get(name)
            .and_then(Value::as_str)
            .map(str::to_string)
            .with_context(|| format!("{mp}: a task has no `{name}`"))
    };
    let single = opts.data.is_file();
    ensure!(
        single || opts.data.is_dir(),
        "--data {}: no such file or folder",
        opts.data.display()
    );
    // (manifest task, source path, its sha256)
    let mut picked: Vec<(&Value, PathBuf, String)> = vec![];
    if single {
        let sha = sha256_file(&opts.data)?;
        let name = opts
            .data
            .file_name()
            .map(|n| n.to_string_lossy().into_owned());
        let by_sha = tasks
            .iter()
            .find(|t| t.get("source_sha256").and_then(Value::as_str) == Some(sha.as_str()));
        match by_sha {
            Some(t) => picked.push((t, opts.data.clone(), sha)),
            None => {
                let same_name = tasks.iter().find(|t| {
                    t.get("source_file")
                        .and_then(Value::as_str)
                        .and_then(|s| Path::new(s).file_name())
                        .map(|n| n.to_string_lossy().into_owned())
                        == name
                });
                match same_name {
                    Some(t) => bail!(
                        "{}: its SHA-256 ({sha}) differs from the one {mp} records for {} ({}): the slots were extracted from another version of this file",
                        opts.data.display(),
                        field(t, "source_file")?,
                        field(t, "source_sha256")?
                    ),
                    None => bail!(
                        "{}: not a task file of {} (no task of its manifest has this file's name or SHA-256)",
                        opts.data.display(),
                        opts.slots.display()
                    ),
                }
            }
        }
    } else {
        for t in tasks {
            let rel = field(t, "source_file")?;
            ensure!(
                !Path::new(&rel).is_absolute() && !rel.split('/').any(|c| c == ".."),
                "{mp}: source_file {rel:?} is not a path inside a data folder"
            );
            let src = opts.data.join(&rel);
            ensure!(
                src.is_file(),
                "{}: missing: {mp} lists {rel} as a source file, but --data {} does not hold it (the folder the slots were extracted from?)",
                src.display(),
                opts.data.display()
            );
            let sha = sha256_file(&src)?;
            let want = field(t, "source_sha256")?;
            ensure!(
                sha == want,
                "{}: its SHA-256 ({sha}) differs from the one {mp} records for it ({want}): the slots were extracted from another version of this file",
                src.display()
            );
            picked.push((t, src, sha));
        }
    }
    ensure!(!picked.is_empty(), "{mp}: the manifest lists no task");

    let mut jobs = vec![];
    for (t, source, source_sha) in picked {
        let rel = field(t, "output_file")?;
        let entry = m.task(&rel)?;
        jobs.push(check_task(
            &m,
            entry,
            source,
            source_sha,
            opts.out.join(&rel),
            k,
            &opts.key,
        )?);
    }
    // the outputs: never over a source or a slot file, never over an existing file without force
    for j in &jobs {
        let o = canonical_or(&j.out);
        ensure!(
            o != canonical_or(&j.source) && o != canonical_or(&j.slot_file),
            "--out {}: {} would replace its own input; write the sidecars to another folder",
            opts.out.display(),
            j.out.display()
        );
        ensure!(
            opts.force || !j.out.exists(),
            "{}: exists (pass --force to replace it)",
            j.out.display()
        );
    }
    let mut written = vec![];
    for j in &jobs {
        written.push(write_sidecar(&m, j, &opts.key)?);
    }
    Ok(written)
}

/// Checks one task's slot file against its source file and the manifest.
fn check_task(
    m: &Manifest,
    entry: &TaskEntry,
    source: PathBuf,
    source_sha: String,
    out: PathBuf,
    k: usize,
    key: &str,
) -> Result<Job> {
    let slot_file = entry.output_file.clone();
    let sp = slot_file.display().to_string();
    let srcp = source.display().to_string();
    let f = hdf5::File::open(&slot_file).with_context(|| {
        format!(
            "{sp}: cannot open (the manifest {} lists it)",
            m.path.display()
        )
    })?;
    let attr_str =
        |name: &str| read_string_attr(&f, name).with_context(|| format!("{sp}: attribute {name}"));
    let attr_int =
        |name: &str| read_int_attr(&f, name).with_context(|| format!("{sp}: attribute {name}"));
    ensure!(
        attr_str("format")? == SLOTS_FORMAT,
        "{sp}: not an ljepa slot file"
    );
    let recorded = attr_str("source_sha256")?;
    ensure!(
        recorded == source_sha,
        "{sp}: extracted from a file whose SHA-256 is {recorded}, but {srcp} has {source_sha} (the slot folder and the data do not match)"
    );
    ensure!(
        attr_int("frameskip")? as usize == k,
        "{sp}: frameskip {} but the manifest {} says {k}",
        attr_int("frameskip")?,
        m.path.display()
    );
    let o = attr_int("action_offset")? as usize;
    let (n, d) = (
        attr_int("num_slots")? as usize,
        attr_int("slot_dim")? as usize,
    );
    ensure!(
        (n, d) == (m.num_slots, m.slot_dim),
        "{sp}: holds {n} slots of {d}, the manifest {} {} of {}",
        m.path.display(),
        m.num_slots,
        m.slot_dim
    );
    let task = TaskFile::open(&source)?;
    let data = f
        .group("data")
        .with_context(|| format!("{sp}: no `data` group"))?;
    let names = data.member_names()?;
    ensure!(
        names.len() == task.demos.len() && entry.frames.len() == task.demos.len(),
        "{sp}: holds {} demos (its manifest entry {}), but {srcp} has {} (the slot folder and the data do not match)",
        names.len(),
        entry.frames.len(),
        task.demos.len()
    );
    let src = hdf5::File::open(&source).with_context(|| format!("{srcp}: cannot open"))?;
    for demo in &task.demos {
        let dk = &demo.key;
        let g = data.group(dk).with_context(|| {
            format!("{sp}: has no {dk}, but {srcp} has (the slot folder and the data do not match)")
        })?;
        let samples = read_int_attr(&g, "num_samples").with_context(|| format!("{sp}: {dk}"))?;
        ensure!(
            samples as usize == demo.len,
            "{sp}: {dk} was extracted from {samples} steps, {srcp} has {} (the slot folder and the data do not match)",
            demo.len
        );
        let kept = kept_frames(demo.len, k, o);
        ensure!(
            !kept.is_empty(),
            "{srcp}: {dk} has {} steps, fewer than frameskip {k} + action offset {o}: no kept frame, so no slots for robomimic's steps",
            demo.len
        );
        let fi: Vec<i64> = g
            .dataset("frame_index")
            .and_then(|x| x.read_raw())
            .with_context(|| format!("{sp}: {dk}/frame_index"))?;
        ensure!(
            fi.len() == kept.len() && fi.iter().zip(&kept).all(|(a, &b)| *a as usize == b),
            "{sp}: {dk} holds {} frames, but frameskip {k} keeps {} of its {} steps (frames 0, {k}, …)",
            fi.len(),
            kept.len(),
            demo.len
        );
        let shape = g
            .dataset("slots")
            .with_context(|| format!("{sp}: {dk}/slots"))?
            .shape();
        ensure!(
            shape == [kept.len(), n, d],
            "{sp}: {dk}/slots has shape {shape:?}, expected [{}, {n}, {d}]",
            kept.len()
        );
        let mf = entry
            .frames
            .iter()
            .find(|(i, _)| *i == demo.index)
            .map(|x| x.1);
        ensure!(
            mf == Some(kept.len()),
            "{}: the entry of {} lists {mf:?} frames for {dk}, the slot file holds {}",
            m.path.display(),
            entry.file,
            kept.len()
        );
        let sg = src.group(&format!("data/{dk}"))?;
        ensure!(
            !sg.link_exists(&format!("obs/{key}")),
            "{srcp}: {dk}/obs already has an observation `{key}`; choose another --key"
        );
        ensure!(
            !sg.link_exists(&format!("{key}_frame_index")),
            "{srcp}: {dk} already has a member `{key}_frame_index`; choose another --key"
        );
    }
    Ok(Job {
        rel: entry.file.clone(),
        source,
        source_sha,
        slot_file,
        out,
        task,
        frameskip: k,
        action_offset: o,
    })
}

/// Writes one sidecar (atomically: a temporary sibling renamed into place).
fn write_sidecar(m: &Manifest, j: &Job, key: &str) -> Result<Written> {
    let out_dir = j
        .out
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    fs::create_dir_all(&out_dir)
        .with_context(|| format!("{}: cannot create", out_dir.display()))?;
    let target = relative_path(&out_dir, &j.source);
    let target = target
        .to_str()
        .with_context(|| format!("{}: path is not UTF-8", j.source.display()))?
        .to_string();
    let absolute = canonical_or(&j.source);
    let slot_sha = sha256_file(&j.slot_file)?;
    let (n, d, k) = (m.num_slots, m.slot_dim, j.frameskip);
    let encoder_sha = m
        .raw
        .get("encoder_sha256")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    let mut steps = 0;
    write_atomic(&j.out, |tmp| {
        let f = hdf5::File::create(tmp)?;
        vlen_str_attr(&f, "format", ROBOMIMIC_FORMAT)?;
        scalar_attr::<i64>(&f, "format_version", ROBOMIMIC_FORMAT_VERSION)?;
        vlen_str_attr(&f, "ljepa_version", env!("CARGO_PKG_VERSION"))?;
        vlen_str_attr(&f, "obs_key", key)?;
        vlen_str_attr(&f, "alignment", ALIGNMENT)?;
        vlen_str_attr(
            &f,
            "layout",
            "[T, N*D] float32, slot n in columns n*D .. (n+1)*D - 1",
        )?;
        scalar_attr::<i64>(&f, "num_slots", n as i64)?;
        scalar_attr::<i64>(&f, "slot_dim", d as i64)?;
        scalar_attr::<i64>(&f, "frameskip", k as i64)?;
        scalar_attr::<i64>(&f, "action_offset", j.action_offset as i64)?;
        vlen_str_attr(&f, "slots_manifest_sha256", &m.sha256)?;
        vlen_str_attr(&f, "slots_file", &j.rel)?;
        vlen_str_attr(&f, "slots_file_sha256", &slot_sha)?;
        vlen_str_attr(&f, "encoder_sha256", &encoder_sha)?;
        vlen_str_attr(&f, "source_file", &target)?;
        vlen_str_attr(&f, "source_file_absolute", &absolute.to_string_lossy())?;
        vlen_str_attr(&f, "source_sha256", &j.source_sha)?;
        {
            let src = hdf5::File::open(&j.source)?;
            let slots = hdf5::File::open(&j.slot_file)?;
            // `data` and its demo groups with their attributes, no member below them
            let shallow = ObjectCopy::build().shallow_hierarchy(true).finish()?;
            src.group("data")?
                .copy_to_with_props(&f, "data", Some(&shallow), None)?;
            for name in src.member_names()? {
                if name != "data" {
                    f.link_external(&target, &format!("/{name}"), &name)?;
                }
            }
            let data = f.group("data")?;
            for demo in &j.task.demos {
                let dk = &demo.key;
                let sg = src.group(&format!("data/{dk}"))?;
                let dg = data.group(dk)?;
                for name in sg.member_names()? {
                    if name == "obs" {
                        let og = untimed_group(&dg, "obs")?;
                        for o in sg.group("obs")?.member_names()? {
                            og.link_external(&target, &format!("/data/{dk}/obs/{o}"), &o)?;
                        }
                    } else {
                        dg.link_external(&target, &format!("/data/{dk}/{name}"), &name)?;
                    }
                }
                let kept: Vec<f32> = slots.dataset(&format!("data/{dk}/slots"))?.read_raw()?;
                let row = n * d;
                let t_kept = kept.len() / row;
                let t = demo.len;
                let mut rows = Vec::with_capacity(t * row);
                let mut frame = Vec::with_capacity(t);
                for step in 0..t {
                    let f0 = hold_frame(step, k, t_kept);
                    rows.extend_from_slice(&kept[(f0 / k) * row..(f0 / k + 1) * row]);
                    frame.push(f0 as i64);
                }
                let og = dg.group("obs")?;
                let ds = og
                    .new_dataset_builder()
                    .with_data(&Array2::from_shape_vec((t, row), rows)?)
                    .create(key)?;
                scalar_attr::<i64>(&ds, "num_slots", n as i64)?;
                scalar_attr::<i64>(&ds, "slot_dim", d as i64)?;
                scalar_attr::<i64>(&ds, "frameskip", k as i64)?;
                vlen_str_attr(&ds, "alignment", ALIGNMENT)?;
                dg.new_dataset_builder()
                    .with_data(&Array1::from(frame))
                    .create(format!("{key}_frame_index").as_str())?;
                steps += t;
            }
        }
        f.flush()?;
        f.close()?;
        Ok(())
    })?;
    Ok(Written {
        path: j.out.clone(),
        source: j.source.clone(),
        demos: j.task.demos.len(),
        steps,
    })
}
