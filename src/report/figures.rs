//! The paper's Figure 2, qualitative rollouts (docs/figures.md): for one test trajectory, the
//! frames at the chosen horizons, the ground-truth slots' SlotMixer masks over them, each
//! predictor's rolled-out slots decoded the same way, and the persistence baseline, drawn as one
//! PNG grid (rows: frame, ground truth, checkpoints, persistence; columns: horizons), with
//! `figures.json` (settings, inputs and their hashes, the trajectory, each cell's matched cosine)
//! and the masks themselves in a safetensors file, so the picture can be redrawn.
//!
//! The trajectory is entry N of the same seeded window list `report` scores (eval::windows), so
//! "trajectory N" here is `trajectories[N]` of a report.json made with the same slots,
//! predictors, horizons, seed and `--trajectories`; its rollout is the report's, cell for cell.
//!
//! Colours: slot i of every cell is the slot Hungarian-matched (on 1 − cos) to slot i of the last
//! history frame, ground truth and predictions alike, so one colour is one object across rows.

use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, err, Context, Result};
use candle_core::{DType, Device, Tensor, D};
use plotters::prelude::*;
use serde_json::{json, Value};

use crate::data::libero::{read_string_attr, Flip, TaskFile};
use crate::data::preprocess::preprocess_rgb_frame;
use crate::data::slots::Manifest;
use crate::eval::ari::bilinear_taps;
use crate::eval::horizons::Horizons;
use crate::eval::hungarian::{match_slots, permute_slots, SlotCost};
use crate::eval::rollout::{required_action_rows, ActionCondition, RolloutOptions, ZeroMode};
use crate::eval::windows::{
    choose_windows, load_checkpoints, load_windows, matched_cosine, rollout_condition, Checkpoint,
    HistoryActions, Split, Window,
};
use crate::formats::{kind, metadata};
use crate::io::LjepaFile;
use crate::io::{save_safetensors, sha256_file, write_bytes_atomic, write_json_atomic};
use crate::models::ops::Precision;
use crate::models::videosaur::VideoSaur;
use crate::util::Choice;

/// `report` field of figures.json.
pub(crate) const REPORT_FIGURES: &str = "qualitative_rollouts";
/// `ljepa.kind` of the masks file.
pub(crate) const MASKS_KIND: &str = "figure2_masks";
pub(crate) const PNG_FILE: &str = "figure2.png";
pub(crate) const JSON_FILE: &str = "figures.json";
pub(crate) const MASKS_FILE: &str = "figure2_masks.safetensors";

/// Slot colours (matplotlib's tab10), slot i taking colour i mod 10.
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// Weight of a slot's colour over the frame in a mask cell.
const MASK_ALPHA: f32 = 0.5;
/// The line drawn where two slots' regions meet.
const BOUNDARY: [u8; 3] = [20, 20, 20];

/// The grid's geometry in pixels (docs/figures.md §3). The image is
/// `2·MARGIN + LABEL_WIDTH + C·cell + (C−1)·GAP` wide and
/// `2·MARGIN + lines·LINE_HEIGHT + HEADER_HEIGHT + R·cell + (R−1)·GAP` high, for C horizons, R
/// rows (frame, ground truth, one per checkpoint, persistence) and the caption's wrapped lines.
pub mod layout {
    /// Blank border around the whole image, px.
    pub const MARGIN: usize = 8;
    /// Width of the row-label column at the left, px.
    pub const LABEL_WIDTH: usize = 150;
    /// Space between neighbouring cells, px.
    pub const GAP: usize = 4;
    /// Two text lines above each column: the horizon, then the frame it shows.
    pub const HEADER_HEIGHT: usize = 36;
    /// Height of one wrapped caption line, px.
    pub const LINE_HEIGHT: usize = 17;
    pub(crate) const FONT_PX: f64 = 13.0;
    /// The row labels' text, larger than the caption's: they name what each row shows.
    pub(crate) const ROW_FONT_PX: f64 = 16.0;
    pub(crate) const ROW_LINE_HEIGHT: usize = 20;
    /// Each column's `k = …` header, the largest text: the first line of the header.
    pub(crate) const HEADER_FONT_PX: f64 = 19.0;
    pub(crate) const HEADER_LINE_HEIGHT: usize = 20;

    /// (width, height) of the PNG.
    pub fn image_size(
        columns: usize,
        rows: usize,
        cell: usize,
        caption_lines: usize,
    ) -> (usize, usize) {
        (
            2 * MARGIN + LABEL_WIDTH + columns * cell + columns.saturating_sub(1) * GAP,
            2 * MARGIN
                + caption_lines * LINE_HEIGHT
                + HEADER_HEIGHT
                + rows * cell
                + rows.saturating_sub(1) * GAP,
        )
    }
}

/// The action sequence the predictors are rolled out under (docs/protocol.md §3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Condition {
    /// The demo's own actions.
    Gt,
    /// No action (what is zeroed: `FiguresOptions::zero_mode`).
    Zero,
    /// Seeded random actions (the report's seed + 1).
    Random,
    /// Another trajectory's actions: the report's seeded derangement (seed + 2).
    Shuffled,
}

impl Choice for Condition {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("gt", Self::Gt),
        ("zero", Self::Zero),
        ("random", Self::Random),
        ("shuffled", Self::Shuffled),
    ];
}

impl Condition {
    /// The same seeds as `report`'s conditions, so a cell's rollout is the report's.
    fn action_condition(self, seed: u64, zero_mode: ZeroMode) -> ActionCondition {
        match self {
            Self::Gt => ActionCondition::Gt,
            Self::Zero => ActionCondition::Zero(zero_mode),
            Self::Random => ActionCondition::Random {
                seed: seed.wrapping_add(1),
            },
            Self::Shuffled => ActionCondition::Shuffled {
                seed: seed.wrapping_add(2),
            },
        }
    }

    fn words(self) -> &'static str {
        match self {
            Self::Gt => "ground-truth actions",
            Self::Zero => "zero actions",
            Self::Random => "random actions",
            Self::Shuffled => "another trajectory's actions (shuffled)",
        }
    }
}

/// The inputs and settings of Figure 2 (`ljepa figures`); the window settings must be the report's
/// for the trajectory to be the report's.
#[derive(Debug, Clone)]
pub struct FiguresOptions {
    /// The slots folder `extract` wrote (its manifest, ground-truth slots and statistics).
    pub slots: PathBuf,
    /// The `videosaur_encoder` file with a SlotMixer decoder: it decodes every cell's slots into
    /// masks.
    pub encoder: PathBuf,
    /// The predictors whose rollouts make one row each.
    pub predictors: Vec<PathBuf>,
    /// The LIBERO folder `extract` read (the manifest names each task's file relative to it).
    pub data: PathBuf,
    /// Index into the seeded window list (`report`'s `trajectories`).
    pub trajectory: usize,
    /// Size of that list (`report --trajectories`).
    pub trajectories: usize,
    /// Which split the window list is drawn from (`report` scores the test split).
    pub split: Split,
    /// The columns: predicted frames k shown, in order.
    pub horizons: Horizons,
    /// Seed of the window choice and of the conditions' draws, as `report --seed`.
    pub seed: u64,
    /// None: each predictor's T_p, as `report`.
    pub stride: Option<usize>,
    /// Which action tokens the condition replaces, as in `report`.
    pub history_actions: HistoryActions,
    /// Hungarian-reorder the appended frames before feeding them back, as in `report`.
    pub reorder: bool,
    /// The actions the rollouts run under.
    pub condition: Condition,
    /// What the Zero condition zeroes.
    pub zero_mode: ZeroMode,
    /// Side of a grid cell in pixels; None: the encoder's input size.
    pub cell_size: Option<usize>,
    /// Output folder: `figure2.png`, `figures.json` and the masks' safetensors file.
    pub out: PathBuf,
    /// Precision of the predictors' matrix products (`--dtype`). The encoder runs only its
    /// SlotMixer decoder here, which stays f32 at either precision (docs/kernels.md §8).
    pub precision: Precision,
    /// Show a progress bar over the rollouts and the decoding.
    pub progress: bool,
}

/// What `run` wrote, returned too.
pub struct FiguresOutput {
    /// The `figures.json` document: settings, inputs and hashes, the trajectory, each cell's
    /// matched cosine.
    pub json: Value,
    /// Path of the written `figure2.png`.
    pub png: PathBuf,
    /// (width, height) of the PNG in pixels.
    pub size: (usize, usize),
}

/// The trajectory's place in the source files and in the slot file.
struct Source {
    /// The hash of the task's slot file.
    slot_sha256: String,
    /// The LIBERO file the slots came from (under `--data`), its manifest name and hash.
    file: PathBuf,
    rel: String,
    sha256: String,
    /// The demo's group name in the source file (`demo_<i>`).
    demo_key: String,
    /// Raw frame index of every kept frame of the demo.
    frame_index: Vec<usize>,
    noise_seed: u64,
    flip: Flip,
}

/// One grid cell's slots, in the reference order (slot i matched to slot i of the last history
/// frame).
struct Cell {
    slots: Tensor,
    /// `perm[i] = j`: the cell's slot i is slot j of the set as it came (the extracted slots, the
    /// rollout's output).
    perm: Vec<usize>,
    cosine: Option<f64>,
    norm_restored: bool,
}

/// The inputs, opened and checked: nothing is written before all of them are.
struct Loaded {
    m: Manifest,
    encoder: VideoSaur,
    /// The encoder's file name and hash.
    encoder_file: String,
    encoder_sha256: String,
    cks: Vec<Checkpoint>,
    ros: Vec<RolloutOptions>,
    /// The longest history and horizon, and the action rows the rollouts read.
    t_h: usize,
    k_max: usize,
    rows: usize,
    /// `report`'s window list, and the chosen window in it.
    windows: Vec<Window>,
    w: Window,
    src: Source,
    /// Side of a grid cell in pixels.
    cell: usize,
    /// Kept frame index (in the demo) of each column.
    kept: Vec<usize>,
}

/// The chosen window's ground truth and rollouts.
struct Rolled {
    /// [T_h,N,D] and [k_max,N,D]
    history: Tensor,
    targets: Tensor,
    /// Per checkpoint, [k_max,N,D].
    preds: Vec<Tensor>,
}

/// Draws Figure 2 for `opts` and writes it to `opts.out`; the PNG, its JSON and the masks.
pub fn run(opts: &FiguresOptions, device: &Device) -> Result<FiguresOutput> {
    check_options(opts)?;
    let l = load(opts, device)?;
    // one step per checkpoint's rollout, then the decoding, then the drawing
    let (bar, _shown) = crate::progress::bar(
        (l.cks.len() + 2) as u64,
        "{bar:40} {pos}/{len} {msg} {elapsed}",
        opts.progress,
    );
    let r = roll_out(opts, &l, device, &bar)?;
    let grid = cells(opts, &l.cks, &r)?;
    let flat: Vec<Tensor> = grid.iter().flatten().map(|c| c.slots.clone()).collect();
    let slots = Tensor::stack(&flat, 0)?;
    bar.set_message(format!("decoding {} cells", flat.len()));
    let masks = l
        .encoder
        .decoder_masks(&slots)
        .with_context(|| format!("{}: decoding failed", opts.encoder.display()))?
        .to_dtype(DType::F32)?;
    bar.inc(1);
    tracing::info!(cells = flat.len(), "slots decoded");
    bar.set_message("drawing");
    let (n, p) = (masks.dim(1)?, masks.dim(2)?);
    let g = l.encoder.cfg.grid();
    ensure!(
        g * g == p,
        "the decoder gave {p} mask values per slot, the encoder's grid is {g} × {g}"
    );
    let labels: Vec<Vec<u8>> = masks
        .to_vec3::<f32>()?
        .iter()
        .map(|m| hard_labels(m, g, l.cell))
        .collect();
    let frames = read_frames(&l.src, &l.kept, l.cell)?;
    let row_names: Vec<String> = std::iter::once("ground truth".to_string())
        .chain(l.cks.iter().map(|c| c.name.clone()))
        .chain(std::iter::once("persistence".to_string()))
        .collect();
    let drawn = draw(opts, &l, &frames, &labels, &grid, &row_names)?;
    bar.inc(1);
    bar.finish_and_clear();
    let json = figures_json(opts, &l, &grid, &row_names, &drawn, device);

    // the masks file: everything the picture is drawn from, in the grid's order
    let (rows, cols, cell) = (grid.len(), opts.horizons.len(), l.cell);
    let cfg = json!({"trajectory": json["trajectory"], "rows": row_names, "horizons": opts.horizons,
                     "slot_order": "slot i of every cell is matched to slot i of the last history frame"});
    let tensors = vec![
        ("masks".to_string(), masks.reshape((rows, cols, n, p))?),
        (
            "labels".to_string(),
            Tensor::from_vec(labels.concat(), (rows, cols, cell, cell), &Device::Cpu)?,
        ),
        ("slots".to_string(), slots.reshape((rows, cols, n, ()))?),
        (
            "frames".to_string(),
            Tensor::from_vec(frames.concat(), (cols, cell, cell, 3), &Device::Cpu)?,
        ),
        ("history".to_string(), r.history.clone()),
    ];
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("{}: cannot create", opts.out.display()))?;
    crate::io::remove_dead_temps(&opts.out);
    save_safetensors(
        &opts.out.join(MASKS_FILE),
        &tensors,
        Some(metadata(MASKS_KIND, &cfg)),
    )?;
    write_json_atomic(&opts.out.join(JSON_FILE), &json)?;
    let png_path = opts.out.join(PNG_FILE);
    write_bytes_atomic(&png_path, &drawn.png)?;
    tracing::info!(file = %png_path.display(), width = drawn.size.0, height = drawn.size.1, "figure written");
    Ok(FiguresOutput {
        json,
        png: png_path,
        size: drawn.size,
    })
}

/// Opens and checks every input, and chooses the window exactly as `report` does.
fn load(opts: &FiguresOptions, device: &Device) -> Result<Loaded> {
    let m = Manifest::open(&opts.slots)?;
    let (encoder, encoder_file, encoder_sha256) = open_encoder(opts, &m, device)?;
    let cks = load_checkpoints(&opts.predictors, &m, device, opts.precision)?;
    let ros = rollout_options(opts, &cks)?;
    let t_h = cks.iter().map(|c| c.model.cfg.history).max().unwrap_or(1);
    let k_max = opts.horizons.max();
    // the window length exactly as `report` computes it, so the window list is the report's
    let rows = cks
        .iter()
        .zip(&ros)
        .map(|(c, ro)| required_action_rows(&c.model, t_h, ro))
        .max()
        .unwrap_or(t_h)
        .max(t_h);
    let need = (t_h + k_max).max(rows);
    let windows = choose_windows(&m, opts.split, need, opts.trajectories, opts.seed);
    let w = pick_window(opts, &m, &windows, need, t_h, k_max)?;
    let src = locate_source(opts, &m, &w, need)?;
    tracing::info!(trajectory = opts.trajectory, of = windows.len(), file = %w.file, demo = w.demo, start = w.start, "trajectory chosen");
    Ok(Loaded {
        cell: opts.cell_size.unwrap_or(encoder.cfg.image_size),
        kept: opts
            .horizons
            .iter()
            .map(|k| w.start + t_h + k - 1)
            .collect(),
        m,
        encoder,
        encoder_file,
        encoder_sha256,
        cks,
        ros,
        t_h,
        k_max,
        rows,
        windows,
        w,
        src,
    })
}

/// Rolls every checkpoint out from the window's history (the rollout engine of
/// docs/protocol.md §3.1 through `report`'s own `rollout_condition`).
fn roll_out(
    opts: &FiguresOptions,
    l: &Loaded,
    device: &Device,
    bar: &indicatif::ProgressBar,
) -> Result<Rolled> {
    // Only the random and shuffled conditions depend on the other windows (draws in set order,
    // partners); ground truth and zero actions are a function of this window alone.
    let (set, idx) = match opts.condition {
        Condition::Gt | Condition::Zero => (vec![l.w.clone()], 0),
        _ => (l.windows.clone(), opts.trajectory),
    };
    let batch = load_windows(&l.m, &set, l.t_h, l.k_max, l.rows, device)?;
    let cond = opts.condition.action_condition(opts.seed, opts.zero_mode);
    let mut preds = vec![];
    for (ck, ro) in l.cks.iter().zip(&l.ros) {
        bar.set_message(format!("rolling out {}", ck.name));
        let p = rollout_condition(
            &ck.model,
            &batch,
            l.t_h,
            cond,
            opts.history_actions,
            ro,
            set.len(),
        )
        .with_context(|| format!("{}: rollout failed", ck.path.display()))?;
        preds.push(p.get(idx)?);
        bar.inc(1);
        tracing::info!(checkpoint = %ck.name, steps = l.k_max, stride = ro.stride, "rolled out");
    }
    Ok(Rolled {
        history: batch.history.get(idx)?,
        targets: batch.targets.get(idx)?,
        preds,
    })
}

/// A hash's first 16 characters, for messages (a hand-edited manifest may hold anything).
fn short(hash: &str) -> String {
    hash.chars().take(16).collect()
}

/// The options that need no input to be checked.
fn check_options(opts: &FiguresOptions) -> Result<()> {
    ensure!(!opts.predictors.is_empty(), "give at least one --predictor");
    ensure!(opts.trajectories >= 1, "--trajectories must be at least 1");
    ensure!(opts.stride != Some(0), "--stride must be at least 1");
    ensure!(
        opts.condition != Condition::Shuffled || opts.trajectories >= 2,
        "--condition shuffled needs --trajectories of at least 2 (it pairs every trajectory with another)"
    );
    if let Some(c) = opts.cell_size {
        ensure!(
            (16..=1024).contains(&c),
            "--cell-size {c} must be between 16 and 1024 pixels"
        );
    }
    Ok(())
}

/// The encoder, which must carry its decoder and be the one the slots were extracted with.
fn open_encoder(
    opts: &FiguresOptions,
    m: &Manifest,
    device: &Device,
) -> Result<(VideoSaur, String, String)> {
    let e = opts.encoder.display();
    let file = LjepaFile::open_kind(&opts.encoder, kind::VIDEOSAUR_ENCODER, device)?;
    let enc = VideoSaur::from_file(&file, device)?;
    ensure!(
        enc.has_decoder(),
        "{e}: this encoder has no SlotMixer decoder (exported with --no-decoder?); the figure's masks need it"
    );
    ensure!(
        enc.cfg.num_slots == m.num_slots && enc.cfg.slot_dim == m.slot_dim,
        "{e}: the encoder makes {} slots of {}, but {} holds {} slots of {}",
        enc.cfg.num_slots,
        enc.cfg.slot_dim,
        m.path.display(),
        m.num_slots,
        m.slot_dim
    );
    ensure!(
        enc.cfg.num_slots <= 256,
        "{e}: {} slots; the figure labels at most 256",
        enc.cfg.num_slots
    );
    let sha = sha256_file(&opts.encoder)?;
    // another encoder's decoder would draw masks for slots it never made
    if let Some(want) = m.raw.get("encoder_sha256").and_then(Value::as_str) {
        ensure!(
            want == sha,
            "{e}: sha256 {} differs from the encoder the slots in {} were extracted with ({}); give that encoder",
            short(&sha),
            m.path.display(),
            short(want)
        );
    }
    let label = crate::io::file_label(&opts.encoder);
    Ok((enc, label, sha))
}

fn rollout_options(opts: &FiguresOptions, cks: &[Checkpoint]) -> Result<Vec<RolloutOptions>> {
    let k_max = opts.horizons.max();
    cks.iter()
        .map(|c| {
            let stride = opts.stride.unwrap_or(c.model.cfg.num_preds);
            c.check_stride(stride)?;
            Ok(RolloutOptions {
                steps: k_max,
                stride,
                reorder: opts.reorder,
            })
        })
        .collect()
}

/// Window `--trajectory` of the list, or an error saying why there is none.
fn pick_window(
    opts: &FiguresOptions,
    m: &Manifest,
    windows: &[Window],
    need: usize,
    t_h: usize,
    k_max: usize,
) -> Result<Window> {
    let split = opts.split.name();
    if windows.is_empty() {
        let longest = m
            .tasks
            .iter()
            .flat_map(|t| {
                let ids = match opts.split {
                    Split::Train => &t.train,
                    Split::Test => &t.test,
                };
                t.frames
                    .iter()
                    .filter(|(d, _)| ids.contains(d))
                    .map(|&(_, f)| f)
            })
            .max()
            .unwrap_or(0);
        bail!(
            "--horizons up to {k_max} from {t_h} history frames need {need} kept frames, but the longest {split} demo in {} has {longest}",
            m.path.display()
        );
    }
    if opts.condition == Condition::Shuffled {
        ensure!(
            windows.len() >= 2,
            "--condition shuffled needs at least two {split} trajectories; {} has one long enough",
            m.path.display()
        );
    }
    windows.get(opts.trajectory).cloned().with_context(|| {
        format!(
            "--trajectory {} is out of range: {} has {} {split} trajectories with the {need} kept frames these horizons need (0 … {})",
            opts.trajectory,
            m.path.display(),
            windows.len(),
            windows.len() - 1
        )
    })
}

/// Finds the window's source file under `--data` (checked against the hash the manifest
/// recorded) and its demo's raw frame indices in the slot file.
fn locate_source(opts: &FiguresOptions, m: &Manifest, w: &Window, need: usize) -> Result<Source> {
    let mp = m.path.display();
    let entry = m
        .raw
        .get("tasks")
        .and_then(Value::as_array)
        .and_then(|ts| {
            ts.iter()
                .find(|t| t.get("output_file").and_then(Value::as_str) == Some(&w.file))
        })
        .with_context(|| format!("{mp}: no task with output_file {}", w.file))?;
    let field = |k: &str| -> Result<String> {
        entry
            .get(k)
            .and_then(Value::as_str)
            .map(str::to_string)
            .with_context(|| format!("{mp}: task {}: `{k}` is missing", w.file))
    };
    let (rel, want_sha) = (field("source_file")?, field("source_sha256")?);
    ensure!(
        !Path::new(&rel).is_absolute() && !rel.split('/').any(|c| c == ".."),
        "{mp}: source_file {rel:?} is not a path inside the data folder"
    );
    let flip_name = m.raw.get("flip").and_then(Value::as_str).unwrap_or("");
    let flip = Flip::from_name(flip_name)
        .with_context(|| format!("{mp}: flip {flip_name:?} is not vertical, rotate180 or none"))?;
    let file = opts.data.join(&rel);
    ensure!(
        file.is_file(),
        "--data {}: {rel} is missing (the file the slots of task {} were extracted from)",
        opts.data.display(),
        w.file
    );
    let sha = sha256_file(&file)?;
    ensure!(
        sha == want_sha,
        "{}: sha256 {} differs from the file the slots were extracted from ({}); is --data the folder given to extract?",
        file.display(),
        short(&sha),
        short(&want_sha)
    );
    let task = m.task(&w.file)?;
    let sp = task.output_file.display();
    let f = hdf5::File::open(&task.output_file).with_context(|| format!("{sp}: cannot open"))?;
    let g = f
        .group(&format!("data/demo_{}", w.demo))
        .with_context(|| format!("{sp}: demo_{} is missing", w.demo))?;
    let demo_key = read_string_attr(&g, "source_demo")
        .with_context(|| format!("{sp}: demo_{}: attribute source_demo", w.demo))?;
    let idx: Vec<i64> = g
        .dataset("frame_index")
        .and_then(|d| d.read_raw())
        .with_context(|| format!("{sp}: demo_{}/frame_index cannot be read", w.demo))?;
    ensure!(
        idx.len() >= w.start + need && idx.iter().all(|&i| i >= 0),
        "{sp}: demo_{}/frame_index has {} entries, the window needs {}",
        w.demo,
        idx.len(),
        w.start + need
    );
    let noise_seed = g
        .attr("noise_seed")
        .and_then(|a| a.read_scalar::<u64>())
        .with_context(|| format!("{sp}: demo_{}: attribute noise_seed", w.demo))?;
    Ok(Source {
        slot_sha256: sha256_file(&task.output_file)?,
        file,
        rel,
        sha256: sha,
        demo_key,
        frame_index: idx.into_iter().map(|i| i as usize).collect(),
        noise_seed,
        flip,
    })
}

/// Reorders `set` [N,D] so that its slot i is the one matched (Hungarian, 1 − cos) to slot i
/// of `reference` [N,D]. Cosine, not the rollout's squared L2: an L2-normalised predictor's
/// slots and the raw extracted slots differ in norm.
fn align(reference: &Tensor, set: &Tensor) -> Result<(Tensor, Vec<usize>)> {
    let mut perms = match_slots(
        &reference.unsqueeze(0)?,
        &set.unsqueeze(0)?,
        SlotCost::Cosine,
    )?;
    let out = permute_slots(&set.unsqueeze(0)?.unsqueeze(0)?, &perms)?
        .squeeze(0)?
        .squeeze(0)?;
    Ok((out, perms.remove(0)))
}

/// Each slot of `pred` [N,D] rescaled to the norm of the same-index slot of `reference` [N,D]
/// (its match): a predictor on L2-normalised slots predicts directions, and the decoder was
/// trained on slots of the encoder's own norms.
fn restore_norms(pred: &Tensor, reference: &Tensor) -> Result<Tensor> {
    let norm = |x: &Tensor| -> Result<Tensor> { Ok(x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?) };
    let scale = norm(reference)?.broadcast_div(&norm(pred)?.maximum(1e-12)?)?;
    Ok(pred.broadcast_mul(&scale)?)
}

/// The grid's slot sets: [row][column], rows ground truth, each checkpoint, persistence.
fn cells(opts: &FiguresOptions, cks: &[Checkpoint], r: &Rolled) -> Result<Vec<Vec<Cell>>> {
    let reference = &r.history.get(r.history.dim(0)? - 1)?;
    let (targets, preds) = (&r.targets, &r.preds);
    let cos = |gt: &Tensor, p: &Tensor| -> Result<f64> {
        Ok(matched_cosine(&gt.unsqueeze(0)?, &p.unsqueeze(0)?)?[0])
    };
    let mut gt_row = vec![];
    let mut ck_rows: Vec<Vec<Cell>> = cks.iter().map(|_| vec![]).collect();
    let mut pers_row = vec![];
    for &k in &opts.horizons {
        let gt = targets.get(k - 1)?;
        let (slots, perm) = align(reference, &gt)?;
        gt_row.push(Cell {
            slots,
            perm,
            cosine: None,
            norm_restored: false,
        });
        for ((ck, pred), row) in cks.iter().zip(preds).zip(&mut ck_rows) {
            let p = pred.get(k - 1)?;
            let c = cos(&gt, &p)?;
            let (slots, perm) = align(reference, &p)?;
            let l2 = ck.model.cfg.slot_l2norm;
            let slots = if l2 {
                restore_norms(&slots, reference)?
            } else {
                slots
            };
            row.push(Cell {
                slots,
                perm,
                cosine: Some(c),
                norm_restored: l2,
            });
        }
        pers_row.push(Cell {
            slots: reference.clone(),
            perm: (0..reference.dim(0)?).collect(),
            cosine: Some(cos(&gt, reference)?),
            norm_restored: false,
        });
    }
    let mut grid = vec![gt_row];
    grid.extend(ck_rows);
    grid.push(pers_row);
    Ok(grid)
}

/// Hard masks at `cell` × `cell`: each slot's g × g mask upsampled bilinearly, then the argmax
/// over slots (the first slot on ties).
fn hard_labels(masks: &[Vec<f32>], g: usize, cell: usize) -> Vec<u8> {
    let taps = bilinear_taps(g, cell);
    let mut best = vec![f32::NEG_INFINITY; cell * cell];
    let mut label = vec![0u8; cell * cell];
    for (s, m) in masks.iter().enumerate() {
        for (y, &(y0, y1, wy)) in taps.iter().enumerate() {
            for (x, &(x0, x1, wx)) in taps.iter().enumerate() {
                let at = |r: usize, c: usize| m[r * g + c];
                let top = at(y0, x0) * (1.0 - wx) + at(y0, x1) * wx;
                let bottom = at(y1, x0) * (1.0 - wx) + at(y1, x1) * wx;
                let v = top * (1.0 - wy) + bottom * wy;
                if v > best[y * cell + x] {
                    best[y * cell + x] = v;
                    label[y * cell + x] = s as u8;
                }
            }
        }
    }
    label
}

/// The frames at the kept indices `kept`, from the source file, flipped as extraction did and
/// resized to `cell` with the extraction's antialiased bilinear filter: [cell, cell, 3] each.
fn read_frames(src: &Source, kept: &[usize], cell: usize) -> Result<Vec<Vec<u8>>> {
    let task = TaskFile::open(&src.file)?;
    let demo = task
        .demos
        .iter()
        .find(|d| d.key == src.demo_key)
        .with_context(|| {
            format!(
                "{}: data/{} is missing (the demo the slots came from)",
                src.file.display(),
                src.demo_key
            )
        })?;
    kept.iter()
        .map(|&f| {
            let raw = src.frame_index[f];
            let d = task.read_demo(demo, &[raw], src.flip)?;
            let chw = preprocess_rgb_frame(&d.rgb, d.hw, cell, [0.0; 3], [1.0; 3]);
            let mut hwc = vec![0u8; cell * cell * 3];
            for c in 0..3 {
                for i in 0..cell * cell {
                    hwc[i * 3 + c] =
                        (chw[c * cell * cell + i] * 255.0).round().clamp(0.0, 255.0) as u8;
                }
            }
            Ok(hwc)
        })
        .collect()
}

/// The caption's sentences (wrapped to the image's width when drawn).
fn caption_text(opts: &FiguresOptions, l: &Loaded) -> Vec<String> {
    let (w, src, cks, t_h, encoder_file) = (&l.w, &l.src, &l.cks, l.t_h, &l.encoder_file);
    let split = opts.split.name();
    let hist_raw = (src.frame_index[w.start], src.frame_index[w.start + t_h - 1]);
    let ks: Vec<String> = opts.horizons.iter().map(|k| k.to_string()).collect();
    let names: Vec<&str> = cks.iter().map(|c| c.name.as_str()).collect();
    let restored: Vec<&str> = cks
        .iter()
        .filter(|c| c.model.cfg.slot_l2norm)
        .map(|c| c.name.as_str())
        .collect();
    let norm = if restored.is_empty() {
        "No norm restoration: every predictor works on raw (unnormalised) slots.".to_string()
    } else {
        format!(
            "Norm restoration: {} work{} on L2-normalised slots; each predicted slot is rescaled to the norm of its Hungarian-matched slot in the last observed frame before decoding.",
            restored.join(", "),
            if restored.len() == 1 { "s" } else { "" }
        )
    };
    vec![
        format!(
            "Figure 2: {split} trajectory {} of {} (seed {}): {}, {}, history kept frames {}-{} (raw {}-{}).",
            opts.trajectory,
            l.windows.len(),
            opts.seed,
            w.file,
            src.demo_key,
            w.start,
            w.start + t_h - 1,
            hist_raw.0,
            hist_raw.1
        ),
        format!(
            "Columns: horizons k = {} predicted frames after the history. Rows: the frame (RGB after the {} flip, as the encoder saw it), ground-truth slots, {} rolled out under {} (stride {}), persistence (the last history frame's slots).",
            ks.join(", "),
            src.flip,
            names.join(", "),
            opts.condition.words(),
            opts.stride.map_or("T_p".to_string(), |s| s.to_string())
        ),
        format!(
            "Masks: {encoder_file}'s SlotMixer decoder, argmax over slots, over the frame at k. Colours follow the last history frame's slots: ground-truth and predicted slots are Hungarian-matched (1 - cos) to them. Row labels give cos@k to the ground truth."
        ),
        norm,
    ]
}

/// Splits `text` into lines no wider than `width` pixels in `font`, breaking words only when a
/// word alone is wider (file names are).
fn wrap(text: &str, font: &FontDesc, width: usize) -> Vec<String> {
    let fits = |s: &str| font.box_size(s).map_or(true, |(w, _)| w as usize <= width);
    let mut pieces = vec![];
    for word in text.split_whitespace() {
        let mut rest = word;
        while !fits(rest) {
            // the longest prefix that fits, at least one character
            let cut = rest
                .char_indices()
                .map(|(i, c)| i + c.len_utf8())
                .take_while(|&i| fits(&rest[..i]))
                .last()
                .unwrap_or_else(|| rest.chars().next().map_or(rest.len(), char::len_utf8));
            pieces.push(&rest[..cut]);
            rest = &rest[cut..];
        }
        if !rest.is_empty() {
            pieces.push(rest);
        }
    }
    let mut lines = vec![];
    let mut line = String::new();
    for piece in pieces {
        let candidate = if line.is_empty() {
            piece.to_string()
        } else {
            format!("{line} {piece}")
        };
        if line.is_empty() || fits(&candidate) {
            line = candidate;
        } else {
            lines.push(std::mem::replace(&mut line, piece.to_string()));
        }
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// The encoded picture.
struct Drawn {
    png: Vec<u8>,
    /// (width, height) in pixels.
    size: (usize, usize),
    /// The caption as drawn, wrapped to the image's width.
    caption: Vec<String>,
}

/// Composes the grid (`frames` [cell, cell, 3] per column, `labels` [cell, cell] per cell in
/// row-major grid order) and encodes it as PNG.
fn draw(
    opts: &FiguresOptions,
    l: &Loaded,
    frames: &[Vec<u8>],
    labels: &[Vec<u8>],
    grid: &[Vec<Cell>],
    row_names: &[String],
) -> Result<Drawn> {
    use layout::*;
    let (src, kept, cell) = (&l.src, &l.kept, l.cell);
    let caption = caption_text(opts, l);
    super::plot::register_font();
    let font = FontDesc::new(FontFamily::SansSerif, FONT_PX, FontStyle::Normal);
    let cols = opts.horizons.len();
    let rows = grid.len() + 1; // the frame row first
    let (width, _) = image_size(cols, rows, cell, 0);
    let lines: Vec<String> = caption
        .iter()
        .flat_map(|s| wrap(s, &font, width - 2 * MARGIN))
        .collect();
    let (width, height) = image_size(cols, rows, cell, lines.len());
    let mut buf = vec![255u8; width * height * 3];
    let grid_top = MARGIN + lines.len() * LINE_HEIGHT + HEADER_HEIGHT;
    let cell_origin = |r: usize, c: usize| {
        (
            MARGIN + LABEL_WIDTH + c * (cell + GAP),
            grid_top + r * (cell + GAP),
        )
    };
    let mut put = |x0: usize, y0: usize, px: &[u8]| {
        for y in 0..cell {
            let d = ((y0 + y) * width + x0) * 3;
            buf[d..d + cell * 3].copy_from_slice(&px[y * cell * 3..(y + 1) * cell * 3]);
        }
    };
    for (c, frame) in frames.iter().enumerate() {
        let (x, y) = cell_origin(0, c);
        put(x, y, frame);
        for r in 0..grid.len() {
            let (x, y) = cell_origin(r + 1, c);
            put(x, y, &overlay(frame, &labels[r * cols + c], cell));
        }
    }
    {
        let root =
            BitMapBackend::with_buffer(&mut buf, (width as u32, height as u32)).into_drawing_area();
        let err = |e: &dyn std::fmt::Display| err!("{PNG_FILE}: cannot draw text ({e})");
        let style = TextStyle::from(font.clone()).color(&BLACK);
        let text = |s: &str, x: usize, y: usize| {
            root.draw_text(s, &style, (x as i32, y as i32))
                .map_err(|e| err(&e))
        };
        for (i, l) in lines.iter().enumerate() {
            text(l, MARGIN, MARGIN + i * LINE_HEIGHT)?;
        }
        let header_top = MARGIN + lines.len() * LINE_HEIGHT;
        let big = |px: f64| {
            TextStyle::from(FontDesc::new(FontFamily::SansSerif, px, FontStyle::Normal))
                .color(&BLACK)
        };
        let (header_style, row_style) = (big(HEADER_FONT_PX), big(ROW_FONT_PX));
        for (c, (&k, &f)) in opts.horizons.iter().zip(kept).enumerate() {
            let (x, _) = cell_origin(0, c);
            root.draw_text(
                &format!("k = {k}"),
                &header_style,
                (x as i32, header_top as i32),
            )
            .map_err(|e| err(&e))?;
            text(
                &format!("frame {f} (raw {})", src.frame_index[f]),
                x,
                header_top + HEADER_LINE_HEIGHT,
            )?;
        }
        let row_font = FontDesc::new(FontFamily::SansSerif, ROW_FONT_PX, FontStyle::Normal);
        // each row's label: its name in the row font, then its cosines per column in the
        // caption's (a line as wide as four columns' values), as many lines as fit in a cell
        let name_lines = |n: &str| -> Vec<(String, bool)> {
            wrap(n, &row_font, LABEL_WIDTH - 6)
                .into_iter()
                .map(|l| (l, true))
                .collect()
        };
        let mut labels_of_rows = vec![name_lines(&format!("frame ({})", src.flip))];
        for (name, row) in row_names.iter().zip(grid) {
            let mut l = name_lines(name);
            if row.iter().any(|c| c.cosine.is_some()) {
                let v: Vec<String> = row
                    .iter()
                    .map(|c| c.cosine.map_or("-".into(), |x| format!("{x:.2}")))
                    .collect();
                l.extend(
                    wrap(&format!("cos {}", v.join(" ")), &font, LABEL_WIDTH - 6)
                        .into_iter()
                        .map(|l| (l, false)),
                );
            }
            labels_of_rows.push(l);
        }
        let line_h = |big: bool| if big { ROW_LINE_HEIGHT } else { LINE_HEIGHT };
        for (r, l) in labels_of_rows.iter().enumerate() {
            let (_, y) = cell_origin(r, 0);
            let mut shown = 0;
            let mut used = 0;
            for (_, big) in l {
                if used + line_h(*big) > cell && shown > 0 {
                    break;
                }
                used += line_h(*big);
                shown += 1;
            }
            let mut top = y + cell.saturating_sub(used) / 2;
            for (s, big) in &l[..shown] {
                if *big {
                    root.draw_text(s, &row_style, (MARGIN as i32, top as i32))
                        .map_err(|e| err(&e))?;
                } else {
                    text(s, MARGIN, top)?;
                }
                top += line_h(*big);
            }
        }
        root.present().map_err(|e| err(&e))?;
    }
    let mut png = vec![];
    {
        let mut enc = png::Encoder::new(&mut png, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc
            .write_header()
            .map_err(|e| err!("{PNG_FILE}: cannot encode ({e})"))?;
        wr.write_image_data(&buf)
            .map_err(|e| err!("{PNG_FILE}: cannot encode ({e})"))?;
        wr.finish()
            .map_err(|e| err!("{PNG_FILE}: cannot encode ({e})"))?;
    }
    Ok(Drawn {
        png,
        size: (width, height),
        caption: lines,
    })
}

/// A mask cell: each slot's colour blended over the frame, and a dark line where two slots'
/// regions meet.
fn overlay(frame: &[u8], labels: &[u8], cell: usize) -> Vec<u8> {
    let mut out = vec![0u8; cell * cell * 3];
    for y in 0..cell {
        for x in 0..cell {
            let i = y * cell + x;
            let l = labels[i];
            let edge =
                (x + 1 < cell && labels[i + 1] != l) || (y + 1 < cell && labels[i + cell] != l);
            let col = PALETTE[l as usize % PALETTE.len()];
            for c in 0..3 {
                out[i * 3 + c] = if edge {
                    BOUNDARY[c]
                } else {
                    ((1.0 - MASK_ALPHA) * frame[i * 3 + c] as f32 + MASK_ALPHA * col[c] as f32)
                        .round() as u8
                };
            }
        }
    }
    out
}

/// figures.json: the settings, the inputs and their hashes, the trajectory, every cell.
fn figures_json(
    opts: &FiguresOptions,
    l: &Loaded,
    grid: &[Vec<Cell>],
    row_names: &[String],
    drawn: &Drawn,
    device: &Device,
) -> Value {
    let (m, cks, ros, w, src, t_h) = (&l.m, &l.cks, &l.ros, &l.w, &l.src, l.t_h);
    let history: Vec<usize> = (w.start..w.start + t_h).collect();
    let cells: Vec<Value> = grid
        .iter()
        .zip(row_names)
        .flat_map(|(row, name)| {
            row.iter().zip(&opts.horizons).map(move |(c, k)| {
                json!({"row": name, "horizon": k, "matched_cosine_to_gt": c.cosine,
                       "permutation": c.perm, "norm_restored": c.norm_restored})
            })
        })
        .collect();
    json!({
        "report": REPORT_FIGURES,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "trajectory": opts.trajectory, "trajectories_requested": opts.trajectories,
            "trajectories": l.windows.len(), "split": opts.split, "horizons": opts.horizons,
            "seed": opts.seed, "stride": opts.stride.map_or(json!("t_p"), |s| json!(s)),
            "reorder": opts.reorder, "history_actions": opts.history_actions,
            "condition": opts.condition, "zero_mode": opts.zero_mode,
            "condition_seeds": {"random": opts.seed.wrapping_add(1), "shuffled": opts.seed.wrapping_add(2)},
            "history_frames": t_h, "cell_size": l.cell,
            "dtype": opts.precision.name(), "matmul_kernel": opts.precision.kernel_name(device),
            "slot_order": "slot i of every cell is the slot Hungarian-matched (1 - cos) to slot i of the last history frame; permutation[i] is its index in the set as extracted or predicted",
            "norm_restoration": "predictors with slot_l2norm: each predicted slot rescaled to the norm of its matched slot in the last history frame before decoding",
            "masks": "SlotMixer decoder masks [N, grid*grid], bilinear (align_corners=False) to the cell, argmax over slots",
            "metric": "cos@k, mean over slots after Hungarian matching on 1 - cos (as report)",
            "palette": PALETTE,
        },
        "inputs": {
            "slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256,
            "encoder": opts.encoder.display().to_string(), "encoder_file": l.encoder_file, "encoder_sha256": l.encoder_sha256,
            "data_dir": opts.data.display().to_string(),
            "source_file": src.rel, "source_sha256": src.sha256,
            "slot_file": w.file, "slot_file_sha256": src.slot_sha256,
            "flip": src.flip.to_string(),
        },
        "checkpoints": cks.iter().zip(ros).map(|(c, ro)| json!({
            "name": c.name, "run": c.run, "file": c.path.display().to_string(), "sha256": c.sha256,
            "step": c.step, "stride": ro.stride, "history": c.model.cfg.history,
            "slot_l2norm": c.model.cfg.slot_l2norm,
        })).collect::<Vec<_>>(),
        "trajectory": {
            "index": opts.trajectory, "file": w.file, "task": w.task, "demo": w.demo,
            "source_demo": src.demo_key, "start": w.start, "noise_seed": src.noise_seed,
            "history_frames": history, "history_raw_frames": history.iter().map(|&f| src.frame_index[f]).collect::<Vec<_>>(),
        },
        "columns": opts.horizons.iter().zip(&l.kept).map(|(k, &f)| json!({"horizon": k, "frame": f, "raw_frame": src.frame_index[f]})).collect::<Vec<_>>(),
        "rows": std::iter::once("frame").chain(row_names.iter().map(String::as_str)).collect::<Vec<_>>(),
        "cells": cells,
        "caption": drawn.caption,
        "image": {"file": PNG_FILE, "width": drawn.size.0, "height": drawn.size.1},
        "masks_file": MASKS_FILE,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_taps_follow_align_corners_false() {
        // 2 → 4: sources at x = max((i + ½)/2 − ½, 0) = 0, 0.25, 0.75, 1.25 → clamped taps
        let t = bilinear_taps(2, 4);
        assert_eq!(t[0], (0, 1, 0.0));
        assert_eq!(t[1], (0, 1, 0.25));
        assert_eq!(t[2], (0, 1, 0.75));
        assert_eq!(t[3], (1, 1, 0.25));
        // same size: the identity
        assert!(bilinear_taps(5, 5)
            .iter()
            .enumerate()
            .all(|(i, &(a, _, w))| a == i && w == 0.0));
    }

    #[test]
    fn hard_labels_take_the_argmax_slot() {
        // two slots on a 2 × 2 grid: slot 1 owns the right column
        let m = vec![vec![0.9, 0.2, 0.8, 0.1], vec![0.1, 0.8, 0.2, 0.9]];
        let l = hard_labels(&m, 2, 4);
        for y in 0..4 {
            assert_eq!(&l[y * 4..y * 4 + 4], &[0, 0, 1, 1], "row {y}");
        }
    }

    #[test]
    fn wrap_breaks_only_words_too_long_for_a_line() {
        register();
        let font = FontDesc::new(FontFamily::SansSerif, layout::FONT_PX, FontStyle::Normal);
        let width = |s: &str| font.box_size(s).unwrap().0 as usize;
        let long = "libero_10/KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_demo.hdf5";
        let text = format!("a short start, then {long} and an end");
        let max = width("a short start, then");
        let lines = wrap(&text, &font, max);
        assert!(lines.iter().all(|l| width(l) <= max), "{lines:?}");
        assert_eq!(lines[0], "a short start, then");
        // nothing lost: the words and the broken file name read back in order
        assert_eq!(lines.concat().replace(' ', ""), text.replace(' ', ""));
        assert!(
            lines.len() >= 4,
            "the file name is wider than a line: {lines:?}"
        );
    }

    fn register() {
        super::super::plot::register_font();
    }

    #[test]
    fn align_and_restore_norms() {
        let dev = Device::Cpu;
        let r = Tensor::new(&[[2.0f32, 0.0], [0.0, 3.0]], &dev).unwrap();
        // the set holds the reference's directions in the other order, at unit norm
        let s = Tensor::new(&[[0.0f32, 1.0], [1.0, 0.0]], &dev).unwrap();
        let (a, perm) = align(&r, &s).unwrap();
        assert_eq!(perm, vec![1, 0]);
        let back = restore_norms(&a, &r).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(back, vec![vec![2.0, 0.0], vec![0.0, 3.0]]);
    }
}
