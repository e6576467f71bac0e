//! Reader for LIBERO demonstration files exactly as released (docs/libero.md), plus the
//! derived variants users meet in practice (OpenVLA "no_noops" re-renders: demo-number gaps,
//! 256-px images, no attributes; fixed-length string attributes).
//!
//! Opening a file validates the whole schema up front (every demo's datasets, shapes, dtypes and
//! lengths) so that a broken file is rejected before any expensive encoding starts, with a
//! message naming the file and the demo.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, err, Context, Result};
use hdf5::types::{
    FixedAscii, FixedUnicode, FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode,
};
use ndarray::s;
use rayon::prelude::*;

/// The 100 LIBERO-100 tasks (the table of docs/libero.md §9).
pub const TASKS_TSV: &str = include_str!("libero_tasks.tsv");

/// One row of the task table.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInfo {
    /// `libero_10` or `libero_90`.
    pub suite: String,
    /// The task's index within its suite (`libero_task_map` order, docs/libero.md §9).
    pub idx: usize,
    /// The task's file-name stem (`<TASK_NAME>` of `<TASK_NAME>_demo.hdf5`).
    pub task_name: String,
    /// Width S of `states` / `init_state` for this task's scene.
    pub state_dim: usize,
    /// The language instruction derived from the task name.
    pub language: String,
}

/// The task table in benchmark order (LIBERO-10 first, then LIBERO-90).
pub fn task_table() -> Vec<TaskInfo> {
    TASKS_TSV
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let c: Vec<&str> = l.split('\t').collect();
            TaskInfo {
                suite: c[0].to_string(),
                idx: c[1].parse().expect("libero_tasks.tsv: idx"),
                task_name: c[2].to_string(),
                state_dim: c[4].parse().expect("libero_tasks.tsv: S"),
                language: c[5].to_string(),
            }
        })
        .collect()
}

/// How stored frames are turned upright. Released frames are in OpenGL row order (bottom row
/// first); `vertical` is the correct fix, `rotate180` is what OpenVLA-trained models expect
/// (upright but mirrored left–right), `none` keeps the stored bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Flip {
    /// Reverse the rows (`img[::-1]`): upright, the correct fix (the default).
    #[default]
    Vertical,
    /// Rotate by 180° (`img[::-1, ::-1]`): upright but mirrored left–right, what OpenVLA-trained
    /// models expect.
    Rotate180,
    /// Keep the stored bytes (upside down).
    None,
}

impl crate::util::Choice for Flip {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("vertical", Self::Vertical),
        ("rotate180", Self::Rotate180),
        ("none", Self::None),
    ];
}

impl fmt::Display for Flip {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Flip::Vertical => "vertical",
            Flip::Rotate180 => "rotate180",
            Flip::None => "none",
        })
    }
}

/// Applies `flip` in place to frames [T,H,W,3] u8, frames in parallel.
pub fn apply_flip(rgb: &mut [u8], (t, h, w): (usize, usize, usize), flip: Flip) {
    let frame = h * w * 3;
    debug_assert_eq!(rgb.len(), t * frame);
    if flip == Flip::None || frame == 0 {
        return;
    }
    rgb.par_chunks_mut(frame).for_each(|f| {
        let row = w * 3;
        for y in 0..h / 2 {
            let (a, b) = f.split_at_mut((h - 1 - y) * row);
            a[y * row..(y + 1) * row].swap_with_slice(&mut b[..row]);
        }
        if flip == Flip::Rotate180 {
            for r in f.chunks_mut(row) {
                // reverse pixel order but keep each pixel's RGB order
                for x in 0..w / 2 {
                    for c in 0..3 {
                        r.swap(x * 3 + c, (w - 1 - x) * 3 + c);
                    }
                }
            }
        }
    });
}

/// The task name from a file name: `<TASK>_demo.hdf5` → `<TASK>`.
pub fn task_name_from_path(path: &Path) -> Result<String> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| err!("{}: file name is not UTF-8", path.display()))?;
    let stem = name
        .strip_suffix(".hdf5")
        .ok_or_else(|| err!("{}: expected a .hdf5 file", path.display()))?;
    // Released names end with `_demo`; keep other stems (third-party re-saves) as they are.
    Ok(stem.strip_suffix("_demo").unwrap_or(stem).to_string())
}

/// Scene and language from a task name, as LIBERO's `grab_language_from_filename` derives them:
/// everything up to and including the word containing `SCENE` is the scene; the rest, with `_`
/// turned into spaces, is the instruction.
pub fn split_task_name(task: &str) -> Option<(String, String)> {
    let words: Vec<&str> = task.split('_').collect();
    let pos = words.iter().position(|w| w.contains("SCENE"))?;
    if pos + 1 >= words.len() {
        return None;
    }
    Some((words[..=pos].join("_"), words[pos + 1..].join(" ")))
}

/// Which family a file belongs to (docs/libero.md §6.10).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// `data` carries `num_demos` and the other released attributes.
    Released,
    /// No `data` attributes: OpenVLA-style regenerated files (may have demo gaps, 256 px).
    Derived,
}

/// One demo of a task file, as listed under `data`.
#[derive(Debug, Clone)]
pub struct DemoInfo {
    /// The integer suffix of `demo_<i>`.
    pub index: usize,
    /// Its group name under `data` (`demo_<i>`).
    pub key: String,
    /// Number of raw steps T.
    pub len: usize,
}

/// An opened and validated task file.
#[derive(Debug, Clone)]
pub struct TaskFile {
    /// Where the file was opened from.
    pub path: PathBuf,
    /// The task name from the file name (without `_demo.hdf5`).
    pub task_name: String,
    /// The scene part of the task name (up to the word containing `SCENE`).
    pub scene: String,
    /// Language derived from the file name (what LIBERO's `task.language` uses).
    pub language: String,
    /// `problem_info.language_instruction`, when the file carries it (may differ, docs/libero.md §4).
    pub language_stored: Option<String>,
    /// `libero_10`, `libero_90`, … from the parent folder, when it names a suite.
    pub suite: Option<String>,
    /// Released or derived (regenerated) file family.
    pub variant: Variant,
    /// Sorted by demo number.
    pub demos: Vec<DemoInfo>,
    /// Image size (H, W) of `obs/agentview_rgb`.
    pub image_hw: (usize, usize),
}

/// One demo's arrays, as the extractor needs them.
#[derive(Debug, Clone)]
pub struct Demo {
    /// The integer suffix of `demo_<i>`.
    pub index: usize,
    /// Raw indices of the frames held in `rgb`.
    pub frames: Vec<usize>,
    /// [frames.len(), H, W, 3] u8, already flipped.
    pub rgb: Vec<u8>,
    /// (H, W) of each frame in `rgb`.
    pub hw: (usize, usize),
    /// [T, 7] raw actions.
    pub actions: Vec<f64>,
    /// [T, 8] = ee_pos | ee_ori | gripper_states.
    pub proprio: Vec<f64>,
    /// Number of raw steps T.
    pub len: usize,
}

fn is_float(d: &TypeDescriptor) -> bool {
    matches!(
        d,
        TypeDescriptor::Float(FloatSize::U4) | TypeDescriptor::Float(FloatSize::U8)
    )
}

/// Reads a string attribute of either kind (scalar vlen UTF-8/ASCII, or fixed-length).
pub fn read_string_attr(loc: &hdf5::Location, name: &str) -> Result<String> {
    let attr = loc.attr(name)?;
    let desc = attr.dtype()?.to_descriptor()?;
    ensure!(attr.is_scalar(), "attribute {name} is not a scalar");
    let s = match desc {
        TypeDescriptor::VarLenUnicode => attr.read_scalar::<VarLenUnicode>()?.as_str().to_string(),
        TypeDescriptor::VarLenAscii => attr.read_scalar::<VarLenAscii>()?.as_str().to_string(),
        // HDF5 converts between fixed-length strings of any size, so read into a bucket at least
        // as large as the stored size.
        TypeDescriptor::FixedAscii(n) | TypeDescriptor::FixedUnicode(n) => {
            let utf8 = matches!(desc, TypeDescriptor::FixedUnicode(_));
            macro_rules! bucket {
                ($n:literal) => {
                    if utf8 {
                        attr.read_scalar::<FixedUnicode<$n>>()?.as_str().to_string()
                    } else {
                        attr.read_scalar::<FixedAscii<$n>>()?.as_str().to_string()
                    }
                };
            }
            if n <= 256 {
                bucket!(256)
            } else if n <= 4096 {
                bucket!(4096)
            } else if n <= 262144 {
                // model_file can reach ~91 KB; 256 KiB on the stack is fine on any of our threads
                bucket!(262144)
            } else {
                bail!("attribute {name}: fixed-length string of {n} bytes is too long")
            }
        }
        other => bail!("attribute {name}: expected a string, found {other:?}"),
    };
    Ok(s.trim_end_matches('\0').to_string())
}

/// Reads an integer scalar attribute (int64 in released files; any integer accepted).
pub fn read_int_attr(loc: &hdf5::Location, name: &str) -> Result<i64> {
    let attr = loc.attr(name)?;
    ensure!(
        attr.is_scalar() || attr.size() == 1,
        "attribute {name} is not a scalar"
    );
    match attr.dtype()?.to_descriptor()? {
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            Ok(attr.as_reader().read_raw::<i64>()?[0])
        }
        other => bail!("attribute {name}: expected an integer, found {other:?}"),
    }
}

impl TaskFile {
    /// Opens and validates `path`. Every problem is reported as `<file>: <demo>: <problem>`.
    pub fn open(path: &Path) -> Result<Self> {
        let p = path.display().to_string();
        let task_name = task_name_from_path(path)?;
        let file = hdf5::File::open(path).map_err(|e| {
            err!("{p}: cannot open as HDF5 ({e}); is the file truncated or still downloading?")
        })?;
        let data = file
            .group("data")
            .map_err(|_| err!("{p}: no `data` group (not a LIBERO demo file)"))?;
        let variant = if data.attr("num_demos").is_ok() {
            Variant::Released
        } else {
            Variant::Derived
        };
        let language_stored = match data.attr("problem_info") {
            Ok(_) => {
                let raw = read_string_attr(&data, "problem_info")
                    .with_context(|| format!("{p}: data.attrs"))?;
                let v: serde_json::Value = serde_json::from_str(&raw)
                    .with_context(|| format!("{p}: data.attrs[problem_info] is not JSON"))?;
                v.get("language_instruction")
                    .and_then(|x| x.as_str())
                    .map(|s| s.replace('"', "").trim().to_string())
            }
            Err(_) => None,
        };
        let (scene, language) = match split_task_name(&task_name) {
            Some(x) => x,
            None => match &language_stored {
                // a renamed file still identifies its task by name; take the language from the file
                Some(l) => (String::new(), l.clone()),
                None => bail!("{p}: cannot derive the task language: the file name has no `<SCENE>_` prefix and the file has no problem_info"),
            },
        };

        let mut demos = vec![];
        for key in data.member_names()? {
            let index = key
                .strip_prefix("demo_")
                .and_then(|n| n.parse::<usize>().ok())
                .ok_or_else(|| {
                    err!("{p}: data/{key}: unexpected member (expected demo_<number>)")
                })?;
            demos.push((index, key));
        }
        ensure!(!demos.is_empty(), "{p}: `data` holds no demo_<i> groups");
        // HDF5 lists names in byte order (demo_10 before demo_2): sort by number.
        demos.sort();
        let mut infos = vec![];
        let mut image_hw = None;
        for (index, key) in demos {
            let (len, hw) =
                validate_demo(&data, &key).with_context(|| format!("{p}: data/{key}"))?;
            if let Some(prev) = image_hw {
                ensure!(
                    prev == hw,
                    "{p}: data/{key}: images are {hw:?}, other demos {prev:?}"
                );
            }
            image_hw = Some(hw);
            infos.push(DemoInfo { index, key, len });
        }
        if variant == Variant::Released {
            let n =
                read_int_attr(&data, "num_demos").with_context(|| format!("{p}: data.attrs"))?;
            if n as usize != infos.len() {
                tracing::warn!(file = %p, num_demos = n, found = infos.len(), "num_demos does not match the demo groups");
            }
        }
        let suite = path
            .parent()
            .and_then(|d| d.file_name())
            .and_then(|n| n.to_str())
            .filter(|n| n.starts_with("libero_"))
            .map(str::to_string);
        Ok(Self {
            path: path.to_path_buf(),
            task_name,
            scene,
            language,
            language_stored,
            suite,
            variant,
            demos: infos,
            image_hw: image_hw.expect("at least one demo"),
        })
    }

    /// Reads one demo: every raw action and proprio row, and the frames at `frames` (raw
    /// indices, strictly increasing and evenly spaced), flipped as asked.
    pub fn read_demo(&self, demo: &DemoInfo, frames: &[usize], flip: Flip) -> Result<Demo> {
        let ctx = || format!("{}: data/{}", self.path.display(), demo.key);
        let file = hdf5::File::open(&self.path).with_context(ctx)?;
        let g = file
            .group(&format!("data/{}", demo.key))
            .with_context(ctx)?;
        let t = demo.len;
        let actions: Vec<f64> = g.dataset("actions")?.read_raw().with_context(ctx)?;
        let proprio = read_proprio(&g, t).with_context(ctx)?;
        if let Some(i) = actions.iter().position(|x| !x.is_finite()) {
            bail!(
                "{}: actions hold a non-finite value at step {}",
                ctx(),
                i / 7
            );
        }
        if let Some(i) = proprio.iter().position(|x| !x.is_finite()) {
            bail!(
                "{}: proprio holds a non-finite value at step {}",
                ctx(),
                i / 8
            );
        }
        let (h, w) = self.image_hw;
        let img = g.dataset("obs/agentview_rgb").with_context(ctx)?;
        let mut rgb: Vec<u8> = if frames.is_empty() {
            vec![]
        } else {
            ensure!(
                *frames.last().unwrap() < t,
                "{}: frame {} asked for, demo has {t}",
                ctx(),
                frames.last().unwrap()
            );
            let step = if frames.len() > 1 {
                frames[1] - frames[0]
            } else {
                1
            };
            ensure!(
                frames.windows(2).all(|f| f[1] - f[0] == step) && step > 0,
                "frames must be evenly spaced"
            );
            // A strided hyperslab reads only the kept frames (a quarter of the bytes at frameskip 4).
            let sel = s![frames[0]..=*frames.last().unwrap();step, .., .., ..];
            let arr = img
                .read_slice::<u8, _, ndarray::Ix4>(sel)
                .with_context(ctx)?;
            arr.into_raw_vec_and_offset().0
        };
        apply_flip(&mut rgb, (frames.len(), h, w), flip);
        Ok(Demo {
            index: demo.index,
            frames: frames.to_vec(),
            rgb,
            hw: (h, w),
            actions,
            proprio,
            len: t,
        })
    }
}

/// ee_pos | ee_ori | gripper_states, [T,8]. Falls back to `ee_states` (= ee_pos | ee_ori) when
/// the separate keys are missing, as in some re-saves.
fn read_proprio(g: &hdf5::Group, t: usize) -> Result<Vec<f64>> {
    let obs = g.group("obs")?;
    let ee: Vec<f64> = if obs.link_exists("ee_pos") && obs.link_exists("ee_ori") {
        let pos: Vec<f64> = obs.dataset("ee_pos")?.read_raw()?;
        let ori: Vec<f64> = obs.dataset("ee_ori")?.read_raw()?;
        (0..t)
            .flat_map(|i| {
                pos[i * 3..i * 3 + 3]
                    .iter()
                    .chain(&ori[i * 3..i * 3 + 3])
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect()
    } else {
        obs.dataset("ee_states")?.read_raw()?
    };
    let grip: Vec<f64> = obs.dataset("gripper_states")?.read_raw()?;
    Ok((0..t)
        .flat_map(|i| {
            ee[i * 6..i * 6 + 6]
                .iter()
                .chain(&grip[i * 2..i * 2 + 2])
                .copied()
                .collect::<Vec<_>>()
        })
        .collect())
}

/// Checks one demo group; returns (T, (H, W)).
fn validate_demo(data: &hdf5::Group, key: &str) -> Result<(usize, (usize, usize))> {
    let g = data.group(key).map_err(|_| err!("is not a group"))?;
    let dataset = |name: &str| -> Result<hdf5::Dataset> {
        if !g.link_exists(name.split('/').next().unwrap()) || !g.link_exists(name) {
            bail!("missing dataset `{name}`");
        }
        g.dataset(name)
            .map_err(|e| err!("`{name}` cannot be opened ({e})"))
    };
    let actions = dataset("actions")?;
    let ashape = actions.shape();
    ensure!(
        ashape.len() == 2 && ashape[1] == 7,
        "`actions` has shape {ashape:?}, expected [T, 7]"
    );
    ensure!(
        is_float(&actions.dtype()?.to_descriptor()?),
        "`actions` is not a float dataset"
    );
    let t = ashape[0];
    ensure!(t > 0, "has no steps (actions is empty)");
    let img = dataset("obs/agentview_rgb")?;
    let ishape = img.shape();
    ensure!(
        ishape.len() == 4 && ishape[3] == 3 && ishape[1] > 0 && ishape[2] > 0,
        "`obs/agentview_rgb` has shape {ishape:?}, expected [T, H, W, 3]"
    );
    ensure!(
        img.dtype()?.to_descriptor()? == TypeDescriptor::Unsigned(IntSize::U1),
        "`obs/agentview_rgb` is not uint8"
    );
    ensure!(
        ishape[0] == t,
        "`obs/agentview_rgb` has {} frames but `actions` has {t} steps",
        ishape[0]
    );
    let check_2d = |name: &str, width: usize| -> Result<()> {
        let d = dataset(name)?;
        let sh = d.shape();
        ensure!(
            sh.len() == 2 && sh[1] == width,
            "`{name}` has shape {sh:?}, expected [T, {width}]"
        );
        ensure!(
            sh[0] == t,
            "`{name}` has {} rows but `actions` has {t} steps",
            sh[0]
        );
        ensure!(
            is_float(&d.dtype()?.to_descriptor()?),
            "`{name}` is not a float dataset"
        );
        Ok(())
    };
    let obs = g.group("obs").map_err(|_| err!("missing group `obs`"))?;
    if obs.link_exists("ee_pos") || !obs.link_exists("ee_states") {
        check_2d("obs/ee_pos", 3)?;
        check_2d("obs/ee_ori", 3)?;
    } else {
        check_2d("obs/ee_states", 6)?;
    }
    check_2d("obs/gripper_states", 2)?;
    if g.attr("num_samples").is_ok() {
        let n = read_int_attr(&g, "num_samples")?;
        ensure!(
            n as usize == t,
            "attribute num_samples = {n} but the datasets have {t} steps"
        );
    }
    Ok((t, (ishape[1], ishape[2])))
}

/// Every task file under `dir`: `*.hdf5` in it and in its immediate subfolders (the released
/// layout is `libero_10/…` and `libero_90/…`), sorted by relative path.
pub fn list_task_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = vec![];
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))?;
    for e in entries {
        let e = e?;
        let path = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        if path.is_dir() {
            for e2 in std::fs::read_dir(&path)? {
                let p2 = e2?.path();
                let n2 = p2
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned();
                if p2.is_file() && n2.ends_with(".hdf5") && !n2.starts_with('.') {
                    out.push(p2);
                }
            }
        } else if name.ends_with(".hdf5") {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}
