//! Ground truth of the synthetic tabletop (`ljepa synth`), in a side file beside each task file:
//! `<TASK>_demo.hdf5` → `<TASK>_demo.truth.h5` (docs/formats.md §8). It is ours, not LIBERO's,
//! and kept out of the task file so that the task file stays exactly the released schema
//! (docs/libero.md §2). Its `.h5` extension keeps it out of every `*.hdf5` listing: our reader's
//! (`libero::list_task_files`), so `extract` never sees it, and LIBERO's own scripts' (their
//! completeness check globs `*.hdf5` and `*hdf5`, docs/libero.md §1 and §11).
//!
//! Per demo and frame it holds the agent view's per-pixel owner ids, taken from the renderer
//! itself (`Scene::render_agentview_labelled`: the id is set where the colour is, so occlusion is
//! the image's own), stored in the same row order as `obs/agentview_rgb` (upside down), and the
//! object and gripper states the frame was drawn from.

use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, err, Context, Result};
use hdf5::types::{IntSize, TypeDescriptor};
use ndarray::{s, Array1, Array2, Array3};

use super::libero::{read_int_attr, read_string_attr, Flip};
use crate::formats::{TRUTH_FORMAT, TRUTH_FORMAT_VERSION, TRUTH_SUFFIX};
use crate::io::h5::{scalar_attr, untimed_group, vlen_str_attr};
use crate::io::{sha256_file, write_atomic};

/// Ground-truth mask ids (docs/formats.md §8): what is not an object or the gripper, …
pub const BACKGROUND_ID: u8 = 0;
/// … and the gripper. Objects are 1..=K in `Scene::objects` order; the gripper's id is fixed
/// rather than K + 1 so that it means the same in every task, whatever its object count.
pub const GRIPPER_ID: u8 = 255;

/// The row order of the stored masks: robosuite's `opengl` convention, bottom image row first,
/// as `data.attrs["macros_image_convention"]` of the task file says of its images.
pub const MASK_IMAGE_CONVENTION: &str = "opengl";
/// The camera the masks belong to (the one the slot encoder sees).
pub const MASK_CAMERA: &str = "agentview";

/// An object's footprint shape in the synthetic world, as `objects/shape` codes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectShape {
    /// Drawn as a disc of `radius` on the table.
    Disc,
    /// Drawn as an axis-aligned square of half-side 0.9 · `radius`.
    Square,
}

impl ObjectShape {
    /// The code stored in `objects/shape`.
    pub fn code(self) -> u8 {
        match self {
            ObjectShape::Disc => 0,
            ObjectShape::Square => 1,
        }
    }

    /// The shape of an `objects/shape` code; None for an unknown code.
    pub fn from_code(c: u8) -> Option<Self> {
        match c {
            0 => Some(ObjectShape::Disc),
            1 => Some(ObjectShape::Square),
            _ => None,
        }
    }
}

/// One row of a demo's id → object table (fixed for the whole demo).
#[derive(Debug, Clone, PartialEq)]
pub struct TruthObject {
    /// The object's id in the masks (1..=K, in the scene's drawing order).
    pub id: u8,
    /// Footprint radius on the table (m).
    pub radius: f64,
    /// Base colour; the renderer shades it by 0.7 … 1.0 (light from the top left).
    pub color: [u8; 3],
    /// Its footprint shape.
    pub shape: ObjectShape,
}

/// The ground truth of one demo. Row t of every array describes the scene shown in the task
/// file's `obs/*[t]` (after `actions[t]` in released-schema files, before it in OpenVLA-style
/// ones, docs/libero.md §2.4).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TruthDemo {
    /// The `demo_<i>` number, as in the task file.
    pub index: usize,
    /// [T, H, W] owner ids: [`BACKGROUND_ID`] (table, wall, window, floor, shadows), the objects'
    /// ids, [`GRIPPER_ID`] (fingers and palm). Stored orientation: upside down like
    /// `obs/agentview_rgb`; [`TruthDemo::mask_flipped`] turns it the way the extractor turns images.
    pub mask: Array3<u8>,
    /// The id → object table, in id order.
    pub objects: Vec<TruthObject>,
    /// [T, K, 3] object centres in the world frame (m): table-frame x, y and z = table height +
    /// radius (what `states` holds for them).
    pub object_pos: Array3<f64>,
    /// [T, 3] fingertip position in the world frame (m), equal to `obs/ee_pos`.
    pub gripper_pos: Array2<f64>,
    /// [T] rotation about the vertical axis (rad).
    pub gripper_yaw: Array1<f64>,
    /// [T] one finger's joint position, 0 closed … 0.04 open (`obs/gripper_states[:, 0]`).
    pub gripper_finger: Array1<f64>,
}

impl TruthDemo {
    /// Frames T (rows of the mask).
    pub fn len(&self) -> usize {
        self.mask.shape()[0]
    }

    /// Whether the demo has no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The masks turned as `flip` turns the stored images (`Flip::Vertical`, the extractor's
    /// default, gives upright masks that line up with the slots' frames).
    pub fn mask_flipped(&self, flip: Flip) -> Array3<u8> {
        match flip {
            Flip::None => self.mask.clone(),
            Flip::Vertical => self.mask.slice(s![.., ..;-1, ..]).to_owned(),
            Flip::Rotate180 => self.mask.slice(s![.., ..;-1, ..;-1]).to_owned(),
        }
    }
}

/// The side file of a task file: `<TASK>_demo.hdf5` → `<TASK>_demo.truth.h5`, same folder.
pub fn truth_path(task_file: &Path) -> Result<PathBuf> {
    let name = task_file
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| err!("{}: file name is not UTF-8", task_file.display()))?;
    let stem = name
        .strip_suffix(".hdf5")
        .ok_or_else(|| err!("{}: expected a .hdf5 task file", task_file.display()))?;
    Ok(task_file.with_file_name(format!("{stem}{TRUTH_SUFFIX}")))
}

/// Writes the side file `path` for the task file `task_file` (already in place: its name and
/// SHA-256 are recorded, so a side file can be checked against the task file it describes).
/// Atomic, and byte-identical for identical inputs (no timestamps anywhere).
pub fn write_truth_file(path: &Path, task_file: &Path, demos: &[&TruthDemo]) -> Result<()> {
    let task_name = task_file
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| err!("{}: file name is not UTF-8", task_file.display()))?;
    let task_sha = sha256_file(task_file)?;
    write_atomic(path, |tmp| {
        let f =
            hdf5::File::create(tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
        vlen_str_attr(&f, "format", TRUTH_FORMAT)?;
        scalar_attr::<i64>(&f, "format_version", TRUTH_FORMAT_VERSION as i64)?;
        vlen_str_attr(&f, "task_file", task_name)?;
        vlen_str_attr(&f, "task_file_sha256", &task_sha)?;
        vlen_str_attr(&f, "camera", MASK_CAMERA)?;
        vlen_str_attr(&f, "image_convention", MASK_IMAGE_CONVENTION)?;
        scalar_attr::<i64>(&f, "background_id", BACKGROUND_ID as i64)?;
        scalar_attr::<i64>(&f, "gripper_id", GRIPPER_ID as i64)?;
        vlen_str_attr(&f, "shape_codes", "0 disc, 1 square")?;
        let data = untimed_group(&f, "data")?;
        for d in demos {
            write_demo(&data, d).with_context(|| format!("demo_{}", d.index))?;
        }
        f.close()?;
        Ok(())
    })
}

fn write_demo(data: &hdf5::Group, d: &TruthDemo) -> Result<()> {
    let t = d.len();
    let k = d.objects.len();
    ensure!(
        d.object_pos.shape() == [t, k, 3]
            && d.gripper_pos.shape() == [t, 3]
            && d.gripper_yaw.len() == t
            && d.gripper_finger.len() == t,
        "ground-truth arrays of unequal lengths"
    );
    let g = untimed_group(data, &format!("demo_{}", d.index))?;
    scalar_attr::<i64>(&g, "num_samples", t as i64)?;
    g.new_dataset_builder()
        .with_data(&d.mask)
        .create("agentview_mask")?;
    let objects = untimed_group(&g, "objects")?;
    let ids: Array1<u8> = d.objects.iter().map(|o| o.id).collect();
    let radius: Array1<f64> = d.objects.iter().map(|o| o.radius).collect();
    let color = Array2::from_shape_vec((k, 3), d.objects.iter().flat_map(|o| o.color).collect())?;
    let shape: Array1<u8> = d.objects.iter().map(|o| o.shape.code()).collect();
    objects.new_dataset_builder().with_data(&ids).create("id")?;
    objects
        .new_dataset_builder()
        .with_data(&radius)
        .create("radius")?;
    objects
        .new_dataset_builder()
        .with_data(&color)
        .create("color")?;
    objects
        .new_dataset_builder()
        .with_data(&shape)
        .create("shape")?;
    objects
        .new_dataset_builder()
        .with_data(&d.object_pos)
        .create("pos")?;
    let gripper = untimed_group(&g, "gripper")?;
    gripper
        .new_dataset_builder()
        .with_data(&d.gripper_pos)
        .create("pos")?;
    gripper
        .new_dataset_builder()
        .with_data(&d.gripper_yaw)
        .create("yaw")?;
    gripper
        .new_dataset_builder()
        .with_data(&d.gripper_finger)
        .create("finger")?;
    Ok(())
}

/// An opened side file: its header, checked; demos are read one at a time.
#[derive(Debug, Clone)]
pub struct TruthFile {
    /// Where the side file was opened from.
    pub path: PathBuf,
    /// File name of the task file it describes, and that file's SHA-256 when this was written.
    pub task_file: String,
    /// SHA-256 of that task file when this side file was written.
    pub task_file_sha256: String,
    /// Mask id of the background (table, wall, window, floor, shadows), as the file's header
    /// records it.
    pub background_id: u8,
    /// Mask id of the gripper (fingers and palm), as the file's header records it.
    pub gripper_id: u8,
    /// Demo numbers, sorted.
    pub demos: Vec<usize>,
}

impl TruthFile {
    /// Opens `path` and checks that it is a side file of a version this build reads. Errors
    /// name the file.
    pub fn open(path: &Path) -> Result<Self> {
        let p = path.display().to_string();
        ensure!(
            path.is_file(),
            "{p}: no such ground-truth side file (`ljepa synth` writes one beside each task file unless --no-truth)"
        );
        let f = hdf5::File::open(path)
            .map_err(|e| err!("{p}: cannot open as HDF5 ({e}); is the file truncated?"))?;
        let format = read_string_attr(&f, "format").map_err(|_| {
            err!("{p}: not a ground-truth side file (no `format` attribute; a LIBERO task file?)")
        })?;
        ensure!(
            format == TRUTH_FORMAT,
            "{p}: not a ground-truth side file (format {format:?}, expected {TRUTH_FORMAT:?})"
        );
        let version = read_int_attr(&f, "format_version").with_context(|| p.clone())?;
        ensure!(
            (1..=TRUTH_FORMAT_VERSION as i64).contains(&version),
            "{p}: format_version {version}; this build reads up to {TRUTH_FORMAT_VERSION}"
        );
        let attr = |name: &str| read_string_attr(&f, name).with_context(|| p.clone());
        let (camera, convention) = (attr("camera")?, attr("image_convention")?);
        ensure!(
            camera == MASK_CAMERA && convention == MASK_IMAGE_CONVENTION,
            "{p}: masks of camera {camera:?} in convention {convention:?}; this build reads \
             {MASK_CAMERA:?} masks in {MASK_IMAGE_CONVENTION:?} row order"
        );
        let id = |name: &str| -> Result<u8> {
            let v = read_int_attr(&f, name).with_context(|| p.clone())?;
            u8::try_from(v).map_err(|_| err!("{p}: attribute {name} = {v} is not a u8 id"))
        };
        let (background_id, gripper_id) = (id("background_id")?, id("gripper_id")?);
        let data = f.group("data").map_err(|_| err!("{p}: no `data` group"))?;
        let mut demos = data
            .member_names()?
            .iter()
            .map(|k| {
                k.strip_prefix("demo_")
                    .and_then(|n| n.parse::<usize>().ok())
                    .ok_or_else(|| err!("{p}: data/{k}: expected demo_<number>"))
            })
            .collect::<Result<Vec<_>>>()?;
        // HDF5 lists demo_10 before demo_2
        demos.sort_unstable();
        Ok(Self {
            path: path.to_path_buf(),
            task_file: attr("task_file")?,
            task_file_sha256: attr("task_file_sha256")?,
            background_id,
            gripper_id,
            demos,
        })
    }

    /// Fails unless `task_file` is the task file this side file was written for (same name,
    /// same bytes): a side file left beside a task file that a later run replaced says so.
    pub fn check_task_file(&self, task_file: &Path) -> Result<()> {
        let name = task_file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        ensure!(
            name == self.task_file,
            "{}: describes {}, not {}",
            self.path.display(),
            self.task_file,
            task_file.display()
        );
        let sha = sha256_file(task_file)?;
        ensure!(
            sha == self.task_file_sha256,
            "{}: written for another version of {} (sha256 {} recorded, {} now): rerun `ljepa synth`",
            self.path.display(),
            task_file.display(),
            self.task_file_sha256,
            sha
        );
        Ok(())
    }

    /// Reads demo `demo_<index>`, checking every shape against the mask's T and the object
    /// table's K, and every mask id against the table.
    pub fn read_demo(&self, index: usize) -> Result<TruthDemo> {
        let p = self.path.display();
        let ctx = || format!("{p}: data/demo_{index}");
        ensure!(
            self.demos.contains(&index),
            "{p}: no data/demo_{index} (the file holds demos {:?})",
            self.demos
        );
        let f = hdf5::File::open(&self.path).with_context(ctx)?;
        let g = f.group(&format!("data/demo_{index}")).with_context(ctx)?;
        read_demo_group(&g, index, self.background_id, self.gripper_id).with_context(ctx)
    }
}

fn read_demo_group(g: &hdf5::Group, index: usize, bg: u8, gripper: u8) -> Result<TruthDemo> {
    let dataset = |name: &str| -> Result<hdf5::Dataset> {
        let parent = name.split('/').next().unwrap_or(name);
        ensure!(
            g.link_exists(parent) && g.link_exists(name),
            "missing dataset `{name}`"
        );
        g.dataset(name)
            .map_err(|e| err!("`{name}` cannot be opened ({e})"))
    };
    let u8_dataset = |name: &str| -> Result<hdf5::Dataset> {
        let d = dataset(name)?;
        ensure!(
            d.dtype()?.to_descriptor()? == TypeDescriptor::Unsigned(IntSize::U1),
            "`{name}` is not uint8"
        );
        Ok(d)
    };
    let shaped = |name: &str, d: &hdf5::Dataset, want: &[usize]| -> Result<()> {
        ensure!(
            d.shape() == want,
            "`{name}` has shape {:?}, expected {want:?}",
            d.shape()
        );
        Ok(())
    };
    let mask_ds = u8_dataset("agentview_mask")?;
    ensure!(
        mask_ds.ndim() == 3,
        "`agentview_mask` has shape {:?}, expected [T, H, W]",
        mask_ds.shape()
    );
    let mask: Array3<u8> = mask_ds.read()?;
    let t = mask.shape()[0];
    let ids_ds = u8_dataset("objects/id")?;
    ensure!(
        ids_ds.ndim() == 1,
        "`objects/id` has shape {:?}, expected [K]",
        ids_ds.shape()
    );
    let ids: Vec<u8> = ids_ds.read_raw()?;
    let k = ids.len();
    let radius_ds = dataset("objects/radius")?;
    shaped("objects/radius", &radius_ds, &[k])?;
    let color_ds = u8_dataset("objects/color")?;
    shaped("objects/color", &color_ds, &[k, 3])?;
    let shape_ds = u8_dataset("objects/shape")?;
    shaped("objects/shape", &shape_ds, &[k])?;
    let pos_ds = dataset("objects/pos")?;
    shaped("objects/pos", &pos_ds, &[t, k, 3])?;
    let gpos_ds = dataset("gripper/pos")?;
    shaped("gripper/pos", &gpos_ds, &[t, 3])?;
    let yaw_ds = dataset("gripper/yaw")?;
    shaped("gripper/yaw", &yaw_ds, &[t])?;
    let finger_ds = dataset("gripper/finger")?;
    shaped("gripper/finger", &finger_ds, &[t])?;

    let radius: Vec<f64> = radius_ds.read_raw()?;
    let color: Vec<u8> = color_ds.read_raw()?;
    let shapes: Vec<u8> = shape_ds.read_raw()?;
    let objects = (0..k)
        .map(|i| {
            let shape = ObjectShape::from_code(shapes[i])
                .ok_or_else(|| err!("objects/shape[{i}] = {}: unknown code", shapes[i]))?;
            ensure!(
                ids[i] != bg && ids[i] != gripper,
                "objects/id[{i}] = {} is the background's or the gripper's id",
                ids[i]
            );
            Ok(TruthObject {
                id: ids[i],
                radius: radius[i],
                color: [color[3 * i], color[3 * i + 1], color[3 * i + 2]],
                shape,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let mut known = [false; 256];
    for id in ids.iter().copied().chain([bg, gripper]) {
        known[id as usize] = true;
    }
    if let Some((flat, v)) = mask.iter().enumerate().find(|(_, v)| !known[**v as usize]) {
        let (h, w) = (mask.shape()[1], mask.shape()[2]);
        bail!(
            "`agentview_mask` holds id {v} at frame {}, row {}, column {}, which is neither an object's, the background's nor the gripper's",
            flat / (h * w),
            flat / w % h,
            flat % w
        );
    }
    Ok(TruthDemo {
        index,
        mask,
        objects,
        object_pos: pos_ds.read()?,
        gripper_pos: gpos_ds.read()?,
        gripper_yaw: yaw_ds.read()?,
        gripper_finger: finger_ds.read()?,
    })
}

/// Reads demo `demo_<demo>` of the side file `path` (masks in the stored orientation, states).
pub fn read_truth(path: &Path, demo: usize) -> Result<TruthDemo> {
    TruthFile::open(path)?.read_demo(demo)
}
