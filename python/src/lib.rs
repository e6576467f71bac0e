//! `ljepa._native`: the Python package's compiled half, a thin layer over the libero-jepa
//! library. Every method calls the same library functions the `ljepa` command calls, with the
//! same seeds, so its numbers are the CLI's to the bit; numpy arrays in, numpy arrays out.
//!
//! Three rules hold at this boundary:
//! - compute runs with the GIL released, on the package's own rayon pool ([`compute`]), so other
//!   Python threads go on meanwhile and `set_num_threads` changes the pool, never a number;
//! - the pool's threads flush subnormals as the `ljepa` binary's do (the same bits), and nothing
//!   runs on the caller's thread, whose floating-point state (MXCSR) is left as it was;
//! - every failure is a Python exception of `ljepa._errors` carrying the CLI's message, its class
//!   chosen by the library error's variant (`Error::kind`; never a panic across the boundary).

// pyo3's #[pymethods] expand to `unsafe` glue; this file writes none itself
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use candle_core::{DType, Device, Tensor};
use libero_jepa::error::{Context, Error, ErrorKind, Result};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// The library's idioms for an [`ErrorKind::InvalidInput`] error from a format string (its own
/// `err!`, `bail!` and `ensure!` are crate-internal).
macro_rules! err {
    ($($arg:tt)+) => {
        Error::invalid(format!($($arg)+))
    };
}
macro_rules! bail {
    ($($arg:tt)+) => {
        return Err(err!($($arg)+).into())
    };
}
macro_rules! ensure {
    ($cond:expr, $($arg:tt)+) => {
        if $cond {
        } else {
            bail!($($arg)+)
        }
    };
}

use libero_jepa::data::extract::{action_offset_for, kept_frames};
use libero_jepa::data::libero::{apply_flip, Flip, TaskFile, Variant};
use libero_jepa::data::preprocess::preprocess_rgb;
use libero_jepa::data::slots::{read_demo, Manifest, Stats};
use libero_jepa::data::synth::{self, Scene};
use libero_jepa::device::parse_device;
use libero_jepa::eval::horizons::Horizons;
use libero_jepa::eval::rollout::{
    required_action_rows, ActionCondition, ActionStats, RolloutOptions, ZeroMode,
};
use libero_jepa::eval::windows::{
    choose_windows, load_windows, rollout_condition, Batch, HistoryActions, Split,
};
use libero_jepa::finetune::config::{FinetuneConfig, Overrides, Preset};
use libero_jepa::finetune::loss::PredLoss;
use libero_jepa::finetune::run::{run as run_finetune, RunInputs, StepProgress};
use libero_jepa::formats::kind as file_kind;
use libero_jepa::io::LjepaFile;
use libero_jepa::models::cjepa::{Cjepa, CjepaConfig, MaskingMode};
use libero_jepa::models::ops::Precision;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::planning::closed_loop::{
    dataset_episode, distance, episode_setup, EpisodeSetup, ProtocolEpisode,
};
use libero_jepa::planning::{
    self, denormalise, CemOptions, CostFrame, CostOptions, Distance, Goal, PlanCost, PlanHistory,
};
use libero_jepa::report::action_sensitivity::{run as run_report, ReportOptions};
use libero_jepa::train::schedule::ScheduleKind;
use libero_jepa::util::{seeded_normal, Choice};

// ------------------------------------------------------------------------------------------------
// The pool, errors, arrays

/// The package's rayon pool; built on first use with rayon's default size (`RAYON_NUM_THREADS`,
/// else one thread per CPU, as the `ljepa` binary), rebuilt by `set_num_threads`.
static POOL: RwLock<Option<Arc<rayon::ThreadPool>>> = RwLock::new(None);

fn build_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("ljepa-{i}"))
        // the binary's threads flush subnormals (ljepa_kernels::prepare_process): the same
        // state on these gives the same bits, and only these threads ever compute
        .start_handler(|_| ljepa_kernels::cpu::flush_subnormals_on_this_thread())
        .build()
        .map_err(|e| err!("cannot start the thread pool: {e}"))
}

fn pool() -> Result<Arc<rayon::ThreadPool>> {
    if let Some(p) = POOL
        .read()
        .map_err(|_| err!("thread pool lock poisoned"))?
        .as_ref()
    {
        return Ok(p.clone());
    }
    let mut w = POOL
        .write()
        .map_err(|_| err!("thread pool lock poisoned"))?;
    if w.is_none() {
        *w = Some(Arc::new(build_pool(0)?));
    }
    Ok(w.as_ref().expect("just built").clone())
}

/// The Python exception for a library error: the class from its kind, the CLI's message.
fn py_err(py: Python<'_>, e: Error) -> PyErr {
    let class = match e.kind() {
        ErrorKind::NotFound => "NotFoundError",
        ErrorKind::Io => "FileAccessError",
        ErrorKind::WrongType => "DtypeError",
        ErrorKind::InvalidInput => "InputError",
    };
    let msg = format!("{e:#}");
    let make = || -> PyResult<PyErr> {
        let cls = py.import("ljepa._errors")?.getattr(class)?;
        Ok(PyErr::from_value(cls.call1((msg.clone(),))?))
    };
    make().unwrap_or_else(|import_failed| import_failed)
}

/// Runs `f` on the package's pool with the GIL released; a panic inside (a library bug) becomes
/// an exception too, never an abort of the interpreter.
fn compute<R: Send>(py: Python<'_>, f: impl FnOnce() -> Result<R> + Send) -> PyResult<R> {
    let pool = pool().map_err(|e| py_err(py, e))?;
    let out = py.detach(move || {
        pool.install(move || {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
                let what = p
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| p.downcast_ref::<&str>().copied())
                    .unwrap_or("a panic");
                Err(err!("internal error (please report it): {what}"))
            })
        })
    });
    out.map_err(|e| py_err(py, e))
}

/// An f32 numpy array as a tensor (one copy; a non-contiguous array is read in its logical
/// order). Another dtype is a `DtypeError`, NaN or ±inf an `InputError`, both naming `what`.
fn f32_tensor(obj: &Bound<'_, PyAny>, what: &str, device: &Device) -> PyResult<Tensor> {
    let py = obj.py();
    let arr = obj
        .cast::<PyArrayDyn<f32>>()
        .map_err(|_| py_err(py, wrong_type(obj, what, "float32")))?;
    let ro = arr.readonly();
    let shape = ro.shape().to_vec();
    // as_slice also takes a Fortran-ordered array (in its memory order): only C order is read
    // as it lies
    let t = match ro.as_slice().ok().filter(|_| arr.is_c_contiguous()) {
        Some(s) => {
            if let Some(i) = s.iter().position(|x| !x.is_finite()) {
                return Err(py_err(
                    py,
                    err!(
                        "{what}: holds a non-finite value ({} at flat index {i})",
                        s[i]
                    ),
                ));
            }
            Tensor::from_slice(s, shape.as_slice(), device)
        }
        None => {
            let v: Vec<f32> = ro.as_array().iter().copied().collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(py_err(
                    py,
                    err!(
                        "{what}: holds a non-finite value ({} at flat index {i})",
                        v[i]
                    ),
                ));
            }
            Tensor::from_vec(v, shape.as_slice(), device)
        }
    };
    t.map_err(|e| py_err(py, e.into()))
}

/// A uint8 numpy array's bytes and shape (one copy).
fn u8_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<u8>)> {
    let py = obj.py();
    let arr = obj
        .cast::<PyArrayDyn<u8>>()
        .map_err(|_| py_err(py, wrong_type(obj, what, "uint8")))?;
    let ro = arr.readonly();
    let shape = ro.shape().to_vec();
    let v = match ro.as_slice().ok().filter(|_| arr.is_c_contiguous()) {
        Some(s) => s.to_vec(),
        None => ro.as_array().iter().copied().collect(),
    };
    Ok((shape, v))
}

fn wrong_type(obj: &Bound<'_, PyAny>, what: &str, want: &str) -> Error {
    let got = match obj.getattr("dtype") {
        Ok(d) => format!(
            "an array of dtype {}",
            d.str().map(|s| s.to_string()).unwrap_or_default()
        ),
        Err(_) => format!(
            "a {}",
            obj.get_type()
                .name()
                .map(|s| s.to_string())
                .unwrap_or_default()
        ),
    };
    Error::wrong_type(format!(
        "{what}: got {got}, expected a numpy array of dtype {want} (convert with .astype(numpy.{want}))"
    ))
}

fn optional_f32(
    obj: Option<&Bound<'_, PyAny>>,
    what: &str,
    device: &Device,
) -> PyResult<Option<Tensor>> {
    match obj {
        Some(o) if !o.is_none() => Ok(Some(f32_tensor(o, what, device)?)),
        _ => Ok(None),
    }
}

/// A tensor's values and shape, read on the pool (the GIL released); `numpy` makes the array.
struct Host {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Host {
    fn of(t: &Tensor) -> Result<Self> {
        let t = t.to_dtype(DType::F32)?.to_device(&Device::Cpu)?;
        Ok(Self {
            shape: t.dims().to_vec(),
            data: t.flatten_all()?.to_vec1::<f32>()?,
        })
    }

    fn of_vec(data: Vec<f32>, shape: Vec<usize>) -> Self {
        Self { shape, data }
    }

    /// The array, taking the values without another copy.
    fn numpy<'py>(self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let flat = PyArray1::from_vec(py, self.data);
        Ok(flat.reshape(self.shape)?.into_any())
    }
}

fn choice<T: Choice>(name: &str, what: &str) -> Result<T> {
    T::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = T::CHOICES.iter().map(|c| c.0).collect();
        err!("{what} {name:?}: not one of {}", names.join(", "))
    })
}

fn precision(name: &str) -> Result<Precision> {
    name.parse::<Precision>().map_err(|e| err!("dtype: {e}"))
}

/// The `gemm` crate (candle's CPU matmul) panics on some CPUs; refuse them as `ljepa` does.
fn cpu_runs_models() -> Result<()> {
    ljepa_kernels::cpu::gemm_crate_runs_here().map_err(|why| err!("{why}"))
}

fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(v).map_err(|e| py_err(py, e.into()))?;
    py.import("json")?.call_method1("loads", (text,))
}

// ------------------------------------------------------------------------------------------------
// The encoder

/// A VideoSAUR encoder exported by `export/export_videosaur.py`.
#[pyclass(module = "ljepa._native", frozen)]
struct Encoder {
    model: Arc<VideoSaur>,
    path: PathBuf,
    config: serde_json::Value,
}

/// Frames [T,H,W,3] (or [B,T,H,W,3]) u8 as the model's input [B,T,3,S,S], flipped as asked.
fn frames_tensor(enc: &VideoSaur, shape: &[usize], mut rgb: Vec<u8>, flip: Flip) -> Result<Tensor> {
    let (b, t, h, w) = match shape {
        [t, h, w, 3] => (1, *t, *h, *w),
        [b, t, h, w, 3] => (*b, *t, *h, *w),
        _ => {
            bail!("frames: shape {shape:?}, expected [T,H,W,3] or [B,T,H,W,3] uint8 (RGB)")
        }
    };
    ensure!(
        b > 0 && t > 0 && h > 0 && w > 0,
        "frames: shape {shape:?} has an axis of size 0"
    );
    apply_flip(&mut rgb, (b * t, h, w), flip);
    let c = &enc.cfg;
    let f = preprocess_rgb(
        &rgb,
        (b * t, h, w),
        c.image_size,
        c.image_mean,
        c.image_std,
        enc.device(),
    )?;
    Ok(f.reshape((b, t, 3, c.image_size, c.image_size))?)
}

/// One frame [H,W,3] u8 as the frame's slot-attention features [1,P,D].
fn frame_features(
    enc: &VideoSaur,
    shape: &[usize],
    mut rgb: Vec<u8>,
    flip: Flip,
) -> Result<Tensor> {
    let (h, w) = match shape {
        [h, w, 3] if *h > 0 && *w > 0 => (*h, *w),
        _ => bail!("frame: shape {shape:?}, expected [H,W,3] uint8 (RGB)"),
    };
    apply_flip(&mut rgb, (1, h, w), flip);
    let c = &enc.cfg;
    let f = preprocess_rgb(
        &rgb,
        (1, h, w),
        c.image_size,
        c.image_mean,
        c.image_std,
        enc.device(),
    )?;
    Ok(enc.features(&enc.backbone_features(&f)?)?)
}

#[pymethods]
impl Encoder {
    /// Loads an exported encoder. dtype: "f32" or "bf16" (the matrix products' inputs); device:
    /// "cpu" or "cuda[:N]" (a build with the `cuda` feature).
    #[staticmethod]
    #[pyo3(signature = (path, dtype = "f32", device = "cpu"))]
    fn load(py: Python<'_>, path: PathBuf, dtype: &str, device: &str) -> PyResult<Self> {
        let (dtype, device) = (dtype.to_string(), device.to_string());
        compute(py, move || {
            cpu_runs_models()?;
            let device = parse_device(&device)?;
            let file = LjepaFile::open_kind(&path, file_kind::VIDEOSAUR_ENCODER, &device)?;
            let mut model = VideoSaur::from_file(&file, &device)?;
            model.set_precision(precision(&dtype)?);
            Ok(Self {
                model: Arc::new(model),
                config: file.config.clone(),
                path,
            })
        })
    }

    /// The exported configuration (a dict).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.config)
    }

    #[getter]
    fn num_slots(&self) -> usize {
        self.model.cfg.num_slots
    }

    #[getter]
    fn slot_dim(&self) -> usize {
        self.model.cfg.slot_dim
    }

    #[getter]
    fn image_size(&self) -> usize {
        self.model.cfg.image_size
    }

    #[getter]
    fn dtype(&self) -> &'static str {
        self.model.precision().name()
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    fn __repr__(&self) -> String {
        let c = &self.model.cfg;
        format!(
            "Encoder({:?}, {} slots × {}, {} px, dtype {})",
            self.path.display().to_string(),
            c.num_slots,
            c.slot_dim,
            c.image_size,
            self.model.precision().name()
        )
    }

    /// Encodes a clip as `ljepa encode` does: one slot-attention scan over its frames from the
    /// seeded initialisation. Returns the slots, or a dict with the masks when asked.
    #[pyo3(signature = (frames, seed = 0, flip = "vertical", masks = false, decoder_masks = false, frame_batch = 16))]
    #[allow(clippy::too_many_arguments)]
    fn encode<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        seed: u64,
        flip: &str,
        masks: bool,
        decoder_masks: bool,
        frame_batch: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (shape, rgb) = u8_array(frames, "frames")?;
        let flip: Flip = choice(flip, "flip").map_err(|e| py_err(py, e))?;
        let model = self.model.clone();
        let single = shape.len() == 4;
        let out = compute(py, move || {
            ensure!(frame_batch >= 1, "frame_batch must be at least 1");
            ensure!(
                !decoder_masks || model.has_decoder(),
                "decoder_masks: this encoder was exported without its decoder"
            );
            let x = frames_tensor(&model, &shape, rgb, flip)?;
            let c = &model.cfg;
            let noise = seeded_normal(seed, &[x.dim(0)?, c.num_slots, c.slot_dim], model.device())?;
            let o = model.encode(
                &x,
                &noise,
                EncodeOptions {
                    decoder: decoder_masks,
                    keep_backbone_features: false,
                    frame_batch,
                },
            )?;
            let squeeze =
                |t: Tensor| -> Result<Host> { Host::of(&if single { t.squeeze(0)? } else { t }) };
            Ok((
                squeeze(o.slots)?,
                masks.then(|| squeeze(o.masks)).transpose()?,
                o.decoder_masks.map(squeeze).transpose()?,
            ))
        })?;
        if !masks && !decoder_masks {
            return out.0.numpy(py);
        }
        let d = PyDict::new(py);
        d.set_item("slots", out.0.numpy(py)?)?;
        if let Some(m) = out.1 {
            d.set_item("masks", m.numpy(py)?)?;
        }
        if let Some(m) = out.2 {
            d.set_item("decoder_masks", m.numpy(py)?)?;
        }
        Ok(d.into_any())
    }

    /// A streaming encoder for a control loop: each `step(frame)`'s slot attention starts from
    /// the previous frame's predicted slots, exactly as `ljepa extract` scans a demo.
    #[pyo3(signature = (seed = 0, flip = "vertical"))]
    fn start(&self, py: Python<'_>, seed: u64, flip: &str) -> PyResult<EncoderStream> {
        let flip: Flip = choice(flip, "flip").map_err(|e| py_err(py, e))?;
        let model = self.model.clone();
        let init = compute(py, move || {
            let c = &model.cfg;
            Ok(model.initial_slots(&seeded_normal(
                seed,
                &[1, c.num_slots, c.slot_dim],
                model.device(),
            )?)?)
        })?;
        Ok(EncoderStream {
            model: self.model.clone(),
            flip,
            state: Mutex::new(StreamState {
                init,
                frames: 0,
                current: None,
            }),
        })
    }
}

struct StreamState {
    /// The next frame's slot-attention initialisation [1,N,D].
    init: Tensor,
    frames: usize,
    /// The last frame's slots [1,N,D].
    current: Option<Tensor>,
}

/// The state of one streamed episode (`Encoder.start`).
#[pyclass(module = "ljepa._native", frozen)]
struct EncoderStream {
    model: Arc<VideoSaur>,
    flip: Flip,
    state: Mutex<StreamState>,
}

impl EncoderStream {
    fn lock(&self) -> Result<std::sync::MutexGuard<'_, StreamState>> {
        self.state
            .lock()
            .map_err(|_| err!("the stream's state was poisoned by an earlier failure"))
    }
}

#[pymethods]
impl EncoderStream {
    /// Frames encoded so far.
    #[getter]
    fn frames(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.lock().map_err(|e| py_err(py, e))?.frames)
    }

    /// Encodes the next frame [H,W,3] u8: its slots [N,D] (and masks [N,P] when asked).
    #[pyo3(signature = (frame, masks = false))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        masks: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (shape, rgb) = u8_array(frame, "frame")?;
        let out = compute(py, || {
            let mut st = self.lock()?;
            let f = frame_features(&self.model, &shape, rgb, self.flip)?;
            let s = self.model.scan_step(&st.init, &f, st.frames == 0)?;
            let slots = Host::of(&s.slots.squeeze(0)?)?;
            let m = masks.then(|| Host::of(&s.masks.squeeze(0)?)).transpose()?;
            st.init = s.predicted_slots;
            st.current = Some(s.slots);
            st.frames += 1;
            Ok((slots, m))
        })?;
        match out.1 {
            None => out.0.numpy(py),
            Some(m) => {
                let d = PyDict::new(py);
                d.set_item("slots", out.0.numpy(py)?)?;
                d.set_item("masks", m.numpy(py)?)?;
                Ok(d.into_any())
            }
        }
    }

    /// Encodes a goal frame [H,W,3] u8 with slot attention initialised from the current slots
    /// (C-JEPA's `prev_slot`, as `ljepa plan closed-loop` encodes its goal): slots [N,D]. The
    /// stream's state is unchanged.
    fn encode_goal<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (shape, rgb) = u8_array(frame, "frame")?;
        let out = compute(py, || {
            let st = self.lock()?;
            let cur = st.current.as_ref().context(
                "encode_goal: step() the current frame first (the goal starts from its slots)",
            )?;
            let f = frame_features(&self.model, &shape, rgb, self.flip)?;
            let s = self.model.scan_step(cur, &f, true)?;
            Host::of(&s.slots.squeeze(0)?)
        })?;
        out.numpy(py)
    }
}

// ------------------------------------------------------------------------------------------------
// The predictor

/// A C-JEPA predictor: an export (`export/export_predictor.py`) or a fine-tuned checkpoint.
#[pyclass(module = "ljepa._native", frozen)]
struct Predictor {
    model: Arc<Cjepa>,
    path: PathBuf,
    config: serde_json::Value,
}

fn load_predictor(path: &Path, dtype: &str, device: &str) -> Result<Predictor> {
    cpu_runs_models()?;
    let device = parse_device(device)?;
    let file = LjepaFile::open_kind(path, file_kind::CJEPA_PREDICTOR, &device)?;
    let mut model = Cjepa::from_file(&file, &device)?;
    model.set_precision(precision(dtype)?);
    Ok(Predictor {
        model: Arc::new(model),
        config: file.config.clone(),
        path: path.to_path_buf(),
    })
}

/// `t` with a batch axis when it is missing (rank `rank - 1`).
fn batched(t: Tensor, rank: usize) -> Result<Tensor> {
    Ok(if t.rank() + 1 == rank {
        t.unsqueeze(0)?
    } else {
        t
    })
}

fn stats_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<ActionStats>> {
    let Some(o) = obj.filter(|o| !o.is_none()) else {
        return Ok(None);
    };
    if let Ok(f) = o.cast::<SlotFolder>() {
        let s = &f.get().m.action_stats;
        return Ok(Some(ActionStats {
            mean: s.mean.clone(),
            std: s.std.clone(),
        }));
    }
    let (mean, std): (Vec<f32>, Vec<f32>) = o.extract().map_err(|_| {
        py_err(
            o.py(),
            Error::wrong_type(
                "action_stats: expected a SlotFolder or a (mean, std) pair of float sequences",
            ),
        )
    })?;
    Ok(Some(ActionStats { mean, std }))
}

#[pymethods]
impl Predictor {
    /// Loads a predictor. dtype: "f32" or "bf16"; device: "cpu" or "cuda[:N]".
    #[staticmethod]
    #[pyo3(signature = (path, dtype = "f32", device = "cpu"))]
    fn load(py: Python<'_>, path: PathBuf, dtype: &str, device: &str) -> PyResult<Self> {
        let (dtype, device) = (dtype.to_string(), device.to_string());
        compute(py, move || load_predictor(&path, &dtype, &device))
    }

    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.config)
    }

    /// History frames T_h of a window.
    #[getter]
    fn history(&self) -> usize {
        self.model.cfg.history
    }

    /// Frames T_p predicted per call.
    #[getter]
    fn num_preds(&self) -> usize {
        self.model.cfg.num_preds
    }

    #[getter]
    fn num_slots(&self) -> usize {
        self.model.cfg.num_slots
    }

    #[getter]
    fn slot_dim(&self) -> usize {
        self.model.cfg.slot_dim
    }

    /// The stacked action width A = action_dim × action_block (0 without actions).
    #[getter]
    fn action_width(&self) -> usize {
        if self.model.cfg.has_action() {
            self.model.cfg.action_width()
        } else {
            0
        }
    }

    /// The proprio width P (0 without a proprio token).
    #[getter]
    fn proprio_dim(&self) -> usize {
        if self.model.cfg.proprio {
            self.model.cfg.proprio_dim
        } else {
            0
        }
    }

    #[getter]
    fn dtype(&self) -> &'static str {
        self.model.precision().name()
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    fn __repr__(&self) -> String {
        let c: &CjepaConfig = &self.model.cfg;
        format!(
            "Predictor({:?}, T_h {}, T_p {}, {} slots × {}, dtype {})",
            self.path.display().to_string(),
            c.history,
            c.num_preds,
            c.num_slots,
            c.slot_dim,
            self.model.precision().name()
        )
    }

    /// One predictor call as `ljepa predict`: slots [B,T,N,D], normalised actions [B,T,A] and
    /// proprio [B,T,P] when the model has those tokens (the batch axis may be left out) ->
    /// the predicted token grid [B,T_p,S,D].
    #[pyo3(signature = (slots, actions = None, proprio = None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        slots: &Bound<'py, PyAny>,
        actions: Option<&Bound<'py, PyAny>>,
        proprio: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let dev = self.model.device().clone();
        let slots = f32_tensor(slots, "slots", &dev)?;
        let actions = optional_f32(actions, "actions", &dev)?;
        let proprio = optional_f32(proprio, "proprio", &dev)?;
        let model = self.model.clone();
        let out = compute(py, move || {
            let unbatched = slots.rank() == 3;
            let slots = batched(slots, 4)?;
            let fix = |t: Option<Tensor>| -> Result<Option<Tensor>> {
                t.map(|t| if unbatched { batched(t, 3) } else { Ok(t) })
                    .transpose()
            };
            let (actions, proprio) = (fix(actions)?, fix(proprio)?);
            let pred = model.predict(&slots, actions.as_ref(), proprio.as_ref())?;
            Host::of(&if unbatched { pred.squeeze(0)? } else { pred })
        })?;
        out.numpy(py)
    }

    /// Rolls the predictor out `steps` frames as `ljepa rollout` does. history: slots
    /// [B,T_h,N,D]; actions: normalised stacked actions [B,rows,A] from the first history frame
    /// (at least `required_action_rows(steps)`; the extra rows are ignored); proprio: normalised
    /// [B,T_h,P]. condition: "gt", "zero", "random" (seeded) or "shuffled" (a seeded
    /// derangement of the batch); the seeds are the CLI's (`--seed`). action_stats (a SlotFolder
    /// or (mean, std)) is needed by "zero" (raw) and "random". -> [B,steps,N,D].
    #[pyo3(signature = (history, actions = None, proprio = None, steps = 10, condition = "gt", seed = 0, action_stats = None, stride = None, reorder = true, zero_mode = "raw", keep_history_actions = false, batch = 100))]
    #[allow(clippy::too_many_arguments)]
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        actions: Option<&Bound<'py, PyAny>>,
        proprio: Option<&Bound<'py, PyAny>>,
        steps: usize,
        condition: &str,
        seed: u64,
        action_stats: Option<&Bound<'py, PyAny>>,
        stride: Option<usize>,
        reorder: bool,
        zero_mode: &str,
        keep_history_actions: bool,
        batch: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let dev = self.model.device().clone();
        let history = f32_tensor(history, "history", &dev)?;
        let actions = optional_f32(actions, "actions", &dev)?;
        let proprio = optional_f32(proprio, "proprio", &dev)?;
        let stats = stats_arg(action_stats)?;
        let zero_mode: ZeroMode = choice(zero_mode, "zero_mode").map_err(|e| py_err(py, e))?;
        let cond = ActionCondition::named(condition, zero_mode, seed).ok_or_else(|| {
            py_err(
                py,
                err!(
                    "condition {condition:?}: not one of {}",
                    ActionCondition::NAMES.join(", ")
                ),
            )
        })?;
        let model = self.model.clone();
        let out = compute(py, move || {
            let c = &model.cfg;
            ensure!(steps >= 1, "steps must be at least 1");
            ensure!(batch >= 1, "batch must be at least 1");
            ensure!(stride != Some(0), "stride must be at least 1");
            let stride = stride.unwrap_or(c.num_preds);
            ensure!(
                stride <= c.num_preds,
                "stride {stride} exceeds the {} frames the predictor predicts per call (T_p)",
                c.num_preds
            );
            let hd = history.dims().to_vec();
            ensure!(
                hd.len() == 4
                    && hd[2] == c.num_slots
                    && hd[3] == c.slot_dim
                    && hd[1] >= 1
                    && hd[0] >= 1,
                "history: shape {hd:?}, expected [B,T_h,{},{}] (the predictor's slots)",
                c.num_slots,
                c.slot_dim
            );
            let (b, t_h) = (hd[0], hd[1]);
            let ro = RolloutOptions {
                steps,
                stride,
                reorder,
            };
            let rows = required_action_rows(&model, t_h, &ro).max(t_h);
            let actions = match (c.has_action(), actions) {
                (true, Some(a)) => {
                    let ad = a.dims().to_vec();
                    ensure!(
                        ad.len() == 3 && ad[0] == b && ad[1] >= rows && ad[2] == c.action_width(),
                        "actions: shape {ad:?}, expected [{b},≥{rows},{}] (normalised stacked actions from the first history frame)",
                        c.action_width()
                    );
                    a.narrow(1, 0, rows)?.contiguous()?
                }
                (true, None) => bail!(
                    "actions: this predictor takes actions; give [B,{rows},{}]",
                    c.action_width()
                ),
                (false, _) => Tensor::zeros((b, rows, 0), DType::F32, &dev)?,
            };
            let proprio = match (c.proprio, proprio) {
                (true, Some(p)) => {
                    let pd = p.dims().to_vec();
                    ensure!(
                        pd.len() == 3 && pd[0] == b && pd[1] == t_h && pd[2] == c.proprio_dim,
                        "proprio: shape {pd:?}, expected [{b},{t_h},{}] (normalised)",
                        c.proprio_dim
                    );
                    p
                }
                (true, None) => bail!(
                    "proprio: this predictor takes proprio; give [B,{t_h},{}]",
                    c.proprio_dim
                ),
                (false, _) => Tensor::zeros((b, t_h, 0), DType::F32, &dev)?,
            };
            let needs_stats = matches!(
                cond,
                ActionCondition::Zero(ZeroMode::Raw) | ActionCondition::Random { .. }
            );
            let width = if c.has_action() { c.action_width() } else { 0 };
            let action_stats = match stats {
                Some(s) => s,
                None if needs_stats && c.has_action() => bail!(
                    "action_stats: the {condition:?} condition draws raw actions and needs the training actions' statistics (a SlotFolder or (mean, std))"
                ),
                // unused by these conditions: statistics that normalise to the identity
                None => ActionStats {
                    mean: vec![0.0; width],
                    std: vec![1.0; width],
                },
            };
            let targets = Tensor::zeros((b, 0, c.num_slots, c.slot_dim), DType::F32, &dev)?;
            let win = Batch {
                history,
                actions,
                proprio,
                targets,
                action_stats,
            };
            let scope = HistoryActions::keeping(keep_history_actions);
            Host::of(&rollout_condition(
                &model, &win, t_h, cond, scope, &ro, batch,
            )?)
        })?;
        out.numpy(py)
    }

    /// The action rows `rollout` reads for `steps` frames from `history` frames:
    /// max(T_h, the rows its calls consume).
    #[pyo3(signature = (steps, history = None, stride = None))]
    fn required_action_rows(
        &self,
        steps: usize,
        history: Option<usize>,
        stride: Option<usize>,
    ) -> usize {
        let t_h = history.unwrap_or(self.model.cfg.history);
        let ro = RolloutOptions {
            steps,
            stride: stride.unwrap_or(self.model.cfg.num_preds),
            reorder: true,
        };
        required_action_rows(&self.model, t_h, &ro).max(t_h)
    }
}

// ------------------------------------------------------------------------------------------------
// Planning

/// CEM in slot space with the public planning cost (`ljepa plan`, `ljepa plan score`).
#[pyclass(module = "ljepa._native", frozen)]
struct Planner {
    model: Arc<Cjepa>,
    cem: CemOptions,
    cost: CostOptions,
    batch: usize,
    stats: Option<Stats>,
}

struct PlanInputs {
    history: PlanHistory,
    goal: Goal,
}

fn plan_inputs(
    dev: &Device,
    history: &Bound<'_, PyAny>,
    goal: &Bound<'_, PyAny>,
    history_actions: Option<&Bound<'_, PyAny>>,
    history_proprio: Option<&Bound<'_, PyAny>>,
    goal_proprio: Option<&Bound<'_, PyAny>>,
) -> PyResult<PlanInputs> {
    Ok(PlanInputs {
        history: PlanHistory {
            slots: f32_tensor(history, "history", dev)?,
            actions: optional_f32(history_actions, "history_actions", dev)?,
            proprio: optional_f32(history_proprio, "history_proprio", dev)?,
        },
        goal: Goal {
            slots: f32_tensor(goal, "goal", dev)?,
            proprio: optional_f32(goal_proprio, "goal_proprio", dev)?,
        },
    })
}

#[pymethods]
impl Planner {
    /// A planner over `predictor`. samples × iterations with `elites` kept (public: 300 × 30,
    /// 30), `horizon` blocks; the cost's options as `ljepa plan`'s flags. action_stats (a
    /// SlotFolder, or (mean, std) of the stacked actions) gives the plan in raw units too.
    #[new]
    #[pyo3(signature = (predictor, samples = 300, iterations = 30, elites = 30, horizon = 5, init_std = 1.0, seed = 0, distance = "mse", cost_frame = "extra", proprio_weight = 1.0, keep_history_actions = false, reorder = true, batch = 300, action_stats = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        predictor: &Predictor,
        samples: usize,
        iterations: usize,
        elites: usize,
        horizon: usize,
        init_std: f64,
        seed: u64,
        distance: &str,
        cost_frame: &str,
        proprio_weight: f64,
        keep_history_actions: bool,
        reorder: bool,
        batch: usize,
        action_stats: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let e = |e| py_err(py, e);
        let c = &predictor.model.cfg;
        if !c.has_action() {
            return Err(e(err!(
                "{}: this predictor takes no actions; there is nothing to plan",
                predictor.path.display()
            )));
        }
        let cem = CemOptions {
            samples,
            iterations,
            elites,
            horizon,
            width: c.action_width(),
            init_std,
            seed,
        };
        cem.check().map_err(e)?;
        if batch == 0 {
            return Err(e(err!("batch must be at least 1")));
        }
        let cost = CostOptions {
            history_actions: HistoryActions::keeping(keep_history_actions),
            cost_frame: choice::<CostFrame>(cost_frame, "cost_frame").map_err(e)?,
            distance: choice::<Distance>(distance, "distance").map_err(e)?,
            proprio_weight,
            reorder,
        };
        let stats = stats_arg(action_stats)?.map(|s| Stats {
            mean: s.mean,
            std: s.std,
        });
        if let Some(s) = &stats {
            if s.mean.len() != c.action_width() || s.std.len() != c.action_width() {
                return Err(e(err!(
                    "action_stats: {} / {} dims, the predictor's stacked actions {}",
                    s.mean.len(),
                    s.std.len(),
                    c.action_width()
                )));
            }
        }
        Ok(Self {
            model: predictor.model.clone(),
            cem,
            cost,
            batch,
            stats,
        })
    }

    /// Plans from a history toward a goal as `ljepa plan`: history slots [T_h,N,D] (with
    /// normalised `history_actions` [T_h,A] and `history_proprio` [T_h,P] as the model needs),
    /// goal slots [N,D] (and `goal_proprio` [P]). Returns a dict: `plan` [H,A] (normalised),
    /// `plan_raw` [H,A] (raw units, with action_stats), `std` [H,A], `cost`, `slot_cost`,
    /// `proprio_cost` (of the plan), and the per-iteration mean / best / elite costs.
    #[pyo3(signature = (history, goal, history_actions = None, history_proprio = None, goal_proprio = None, init_mean = None, seed = None))]
    #[allow(clippy::too_many_arguments)]
    fn plan<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        goal: &Bound<'py, PyAny>,
        history_actions: Option<&Bound<'py, PyAny>>,
        history_proprio: Option<&Bound<'py, PyAny>>,
        goal_proprio: Option<&Bound<'py, PyAny>>,
        init_mean: Option<Vec<f32>>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let dev = self.model.device().clone();
        let inp = plan_inputs(
            &dev,
            history,
            goal,
            history_actions,
            history_proprio,
            goal_proprio,
        )?;
        let p = compute(py, || {
            let cost = PlanCost::new(
                &self.model,
                &inp.history,
                &inp.goal,
                self.cem.horizon,
                self.cost,
            )?;
            if let Some(m) = &init_mean {
                ensure!(
                    m.len() == self.cem.horizon * self.cem.width,
                    "init_mean: {} values, the plan has {} × {}",
                    m.len(),
                    self.cem.horizon,
                    self.cem.width
                );
            }
            let cem = CemOptions {
                seed: seed.unwrap_or(self.cem.seed),
                ..self.cem.clone()
            };
            let p = planning::plan(&cost, &cem, init_mean.as_deref(), self.batch, false)?;
            let raw = self
                .stats
                .as_ref()
                .map(|s| denormalise(&p.cem.mean, s))
                .transpose()?;
            Ok((p, raw))
        })?;
        let (plan, raw) = p;
        let (h, w) = (self.cem.horizon, self.cem.width);
        let d = PyDict::new(py);
        d.set_item(
            "plan",
            Host::of_vec(plan.cem.mean.clone(), vec![h, w]).numpy(py)?,
        )?;
        if let Some(r) = raw {
            d.set_item("plan_raw", Host::of_vec(r, vec![h, w]).numpy(py)?)?;
        }
        d.set_item(
            "std",
            Host::of_vec(plan.cem.std.clone(), vec![h, w]).numpy(py)?,
        )?;
        d.set_item("cost", plan.cost)?;
        d.set_item("slot_cost", plan.slot_term)?;
        d.set_item("proprio_cost", plan.proprio_term)?;
        let it = &plan.cem.iterations;
        let col =
            |f: fn(&planning::CemIteration) -> f64| -> Vec<f64> { it.iter().map(f).collect() };
        d.set_item("iteration_mean_cost", col(|i| i.mean_cost))?;
        d.set_item("iteration_best_cost", col(|i| i.best_cost))?;
        d.set_item("iteration_elite_cost", col(|i| i.elite_cost))?;
        Ok(d.into_any())
    }

    /// The planning cost of candidates [K,H,A] (normalised) as `ljepa plan score`: a dict of
    /// `cost`, `slot_cost`, `proprio_cost` [K] (float64) and, when asked, `predicted`
    /// [K,frames,S,D].
    #[pyo3(signature = (history, goal, candidates, history_actions = None, history_proprio = None, goal_proprio = None, predicted = false))]
    #[allow(clippy::too_many_arguments)]
    fn cost<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        goal: &Bound<'py, PyAny>,
        candidates: &Bound<'py, PyAny>,
        history_actions: Option<&Bound<'py, PyAny>>,
        history_proprio: Option<&Bound<'py, PyAny>>,
        goal_proprio: Option<&Bound<'py, PyAny>>,
        predicted: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let dev = self.model.device().clone();
        let inp = plan_inputs(
            &dev,
            history,
            goal,
            history_actions,
            history_proprio,
            goal_proprio,
        )?;
        let cands = f32_tensor(candidates, "candidates", &dev)?;
        let s = compute(py, || {
            let cd = cands.dims();
            ensure!(
                cd.len() == 3 && cd[0] >= 1 && cd[1] >= 1,
                "candidates: shape {cd:?}, expected [K,H,{}] with K, H ≥ 1",
                self.cem.width
            );
            let cost = PlanCost::new(&self.model, &inp.history, &inp.goal, cd[1], self.cost)?;
            let s = cost.score(&cands, self.batch, predicted)?;
            let pred = s.predicted.as_ref().map(Host::of).transpose()?;
            Ok((s, pred))
        })?;
        let (s, pred) = s;
        let d = PyDict::new(py);
        let f64s = |v: &[f64]| PyArray1::from_vec(py, v.to_vec());
        d.set_item("cost", f64s(&s.cost))?;
        d.set_item("slot_cost", f64s(&s.slot_term))?;
        d.set_item("proprio_cost", f64s(&s.proprio_term))?;
        if let Some(p) = pred {
            d.set_item("predicted", p.numpy(py)?)?;
        }
        Ok(d.into_any())
    }
}

// ------------------------------------------------------------------------------------------------
// Data

/// The output folder of `ljepa extract`: its manifest, split and statistics, and each demo's
/// slots, actions and proprio.
#[pyclass(module = "ljepa._native", frozen)]
struct SlotFolder {
    m: Manifest,
    /// (task index, demo index, split) of every demo, task by task.
    demos: Vec<(usize, usize, &'static str)>,
}

#[pymethods]
impl SlotFolder {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        compute(py, move || {
            let m = Manifest::open(&path)?;
            let mut demos = vec![];
            for (ti, t) in m.tasks.iter().enumerate() {
                let mut ds: Vec<(usize, &'static str)> = t
                    .train
                    .iter()
                    .map(|&d| (d, "train"))
                    .chain(t.test.iter().map(|&d| (d, "test")))
                    .collect();
                ds.sort();
                demos.extend(ds.into_iter().map(|(d, s)| (ti, d, s)));
            }
            Ok(Self { m, demos })
        })
    }

    fn __len__(&self) -> usize {
        self.demos.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "SlotFolder({:?}, {} tasks, {} demos, {} slots × {})",
            self.m.dir.display().to_string(),
            self.m.tasks.len(),
            self.demos.len(),
            self.m.num_slots,
            self.m.slot_dim
        )
    }

    /// Demo `i` (task by task, demos in index order): a dict of `slots` [T,N,D], raw stacked
    /// `actions` [T,A] and raw `proprio` [T,P] as extracted, and its `task`, `file`, `demo`,
    /// `split`.
    fn __getitem__<'py>(&self, py: Python<'py>, i: isize) -> PyResult<Bound<'py, PyAny>> {
        let n = self.demos.len() as isize;
        let j = if i < 0 { i + n } else { i };
        if !(0..n).contains(&j) {
            return Err(pyo3::exceptions::PyIndexError::new_err(format!(
                "demo index {i} out of range for {n} demos"
            )));
        }
        let (ti, demo, split) = self.demos[j as usize];
        let task = &self.m.tasks[ti];
        let arrays = compute(py, || {
            let d = read_demo(&self.m, task, demo, &Device::Cpu)?;
            Ok((
                Host::of(&d.slots)?,
                Host::of(&d.actions)?,
                Host::of(&d.proprio)?,
            ))
        })?;
        let d = PyDict::new(py);
        d.set_item("slots", arrays.0.numpy(py)?)?;
        d.set_item("actions", arrays.1.numpy(py)?)?;
        d.set_item("proprio", arrays.2.numpy(py)?)?;
        d.set_item("task", &task.task)?;
        d.set_item("file", &task.file)?;
        d.set_item("language", &task.language)?;
        d.set_item("demo", demo)?;
        d.set_item("split", split)?;
        Ok(d.into_any())
    }

    /// The demos of a split ("train", "test" or None for all) as indices into this folder.
    #[pyo3(signature = (split = None))]
    fn indices(&self, split: Option<&str>) -> Vec<usize> {
        (0..self.demos.len())
            .filter(|&i| split.is_none_or(|s| self.demos[i].2 == s))
            .collect()
    }

    /// The training split's action statistics (mean, std) of the stacked actions.
    #[getter]
    fn action_stats<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let s = &self.m.action_stats;
        Ok((
            Host::of_vec(s.mean.clone(), vec![s.mean.len()]).numpy(py)?,
            Host::of_vec(s.std.clone(), vec![s.std.len()]).numpy(py)?,
        ))
    }

    /// The training split's proprio statistics (mean, std).
    #[getter]
    fn proprio_stats<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let s = &self.m.proprio_stats;
        Ok((
            Host::of_vec(s.mean.clone(), vec![s.mean.len()]).numpy(py)?,
            Host::of_vec(s.std.clone(), vec![s.std.len()]).numpy(py)?,
        ))
    }

    #[getter]
    fn manifest<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.m.raw)
    }

    /// Seeded windows as `ljepa rollout` / `report` draw them: up to `n` demos of `split` with
    /// at least history + future frames, each at a seeded start. A dict of `history`
    /// [B,history,N,D], `targets` [B,future,N,D], normalised `actions` [B,history+future,A] and
    /// `proprio` [B,history,P], and `windows` (a list of {file, task, demo, start}).
    #[pyo3(signature = (history, future, split = "test", n = None, seed = 0))]
    fn windows<'py>(
        &self,
        py: Python<'py>,
        history: usize,
        future: usize,
        split: &str,
        n: Option<usize>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyAny>> {
        let split: Split = choice(split, "split").map_err(|e| py_err(py, e))?;
        let out = compute(py, || {
            ensure!(
                history >= 1 && future >= 1,
                "history and future must be at least 1"
            );
            let need = history + future;
            let ws = choose_windows(&self.m, split, need, n.unwrap_or(usize::MAX), seed);
            ensure!(
                !ws.is_empty(),
                "{}: no {split:?} demo has the {need} frames these windows need",
                self.m.path.display()
            );
            let b = load_windows(&self.m, &ws, history, future, need, &Device::Cpu)?;
            Ok((
                Host::of(&b.history)?,
                Host::of(&b.targets)?,
                Host::of(&b.actions)?,
                Host::of(&b.proprio)?,
                ws,
            ))
        })?;
        let d = PyDict::new(py);
        d.set_item("history", out.0.numpy(py)?)?;
        d.set_item("targets", out.1.numpy(py)?)?;
        d.set_item("actions", out.2.numpy(py)?)?;
        d.set_item("proprio", out.3.numpy(py)?)?;
        let ws = PyList::empty(py);
        for w in &out.4 {
            let e = PyDict::new(py);
            e.set_item("file", &w.file)?;
            e.set_item("task", &w.task)?;
            e.set_item("demo", w.demo)?;
            e.set_item("start", w.start)?;
            ws.append(e)?;
        }
        d.set_item("windows", ws)?;
        Ok(d.into_any())
    }
}

/// A LIBERO task file (the released HDF5, OpenVLA's no-noops files, or `ljepa synth`'s), opened
/// and checked as `ljepa extract` opens it.
#[pyclass(module = "ljepa._native", frozen)]
struct LiberoFile {
    f: TaskFile,
}

#[pymethods]
impl LiberoFile {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        compute(py, move || {
            Ok(Self {
                f: TaskFile::open(&path)?,
            })
        })
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.f.path.clone()
    }

    #[getter]
    fn task(&self) -> &str {
        &self.f.task_name
    }

    /// The instruction as LIBERO derives it from the file name.
    #[getter]
    fn language(&self) -> &str {
        &self.f.language
    }

    /// "released" (LIBERO's files) or "derived" (OpenVLA-style regenerated files).
    #[getter]
    fn variant(&self) -> &'static str {
        match self.f.variant {
            Variant::Released => "released",
            Variant::Derived => "derived",
        }
    }

    /// (H, W) of `obs/agentview_rgb`.
    #[getter]
    fn image_hw(&self) -> (usize, usize) {
        self.f.image_hw
    }

    /// The demos in number order: [{index, key, steps}].
    #[getter]
    fn demos<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let l = PyList::empty(py);
        for d in &self.f.demos {
            let e = PyDict::new(py);
            e.set_item("index", d.index)?;
            e.set_item("key", &d.key)?;
            e.set_item("steps", d.len)?;
            l.append(e)?;
        }
        Ok(l)
    }

    fn __len__(&self) -> usize {
        self.f.demos.len()
    }

    /// Demo `demo` (its number, `demo_<n>`) with `ljepa extract`'s alignment: the kept frames
    /// (every `frameskip`-th that has a full block of actions after it, `action_offset` steps
    /// of lag: 1 for the released files, 0 for derived ones, unless given), their `rgb`
    /// [T',H,W,3] u8 flipped as asked ("none": as stored, upside down, which `Encoder`'s default
    /// flip expects), their raw `frames` indices, and every step's raw `actions` [T,7] and
    /// `proprio` [T,8] (float64).
    #[pyo3(signature = (demo, frameskip = 4, flip = "none", action_offset = None))]
    fn read<'py>(
        &self,
        py: Python<'py>,
        demo: usize,
        frameskip: usize,
        flip: &str,
        action_offset: Option<usize>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let flip: Flip = choice(flip, "flip").map_err(|e| py_err(py, e))?;
        let d = compute(py, || {
            ensure!(frameskip >= 1, "frameskip must be at least 1");
            let info = self
                .f
                .demos
                .iter()
                .find(|d| d.index == demo)
                .with_context(|| format!("{}: no demo_{demo}", self.f.path.display()))?;
            let o = action_offset_for(action_offset, self.f.variant);
            let frames = kept_frames(info.len, frameskip, o);
            ensure!(
                !frames.is_empty(),
                "{}: demo_{demo}: {} steps is too short for frameskip {frameskip} (action offset {o})",
                self.f.path.display(),
                info.len
            );
            self.f.read_demo(info, &frames, flip)
        })?;
        let (h, w) = d.hw;
        let dict = PyDict::new(py);
        let rgb = PyArray1::from_vec(py, d.rgb).reshape(vec![d.frames.len(), h, w, 3])?;
        dict.set_item("rgb", rgb)?;
        dict.set_item("frames", d.frames.clone())?;
        let rows = |v: Vec<f64>, width: usize| -> PyResult<Bound<'py, PyAny>> {
            let n = v.len() / width.max(1);
            Ok(PyArray1::from_vec(py, v)
                .reshape(vec![n, width])?
                .into_any())
        };
        dict.set_item("actions", rows(d.actions, 7)?)?;
        dict.set_item("proprio", rows(d.proprio, 8)?)?;
        dict.set_item("steps", d.len)?;
        Ok(dict.into_any())
    }
}

/// The slot-initialisation seed `ljepa extract --seed seed` gives demo `demo` of the task file
/// named `file_name` (so a stream started with it reproduces the extracted slots).
#[pyfunction]
fn demo_seed(seed: u64, file_name: &str, demo: usize) -> u64 {
    libero_jepa::data::extract::demo_seed(seed, file_name, demo)
}

/// Writes the slots of the extraction folder `slots` as `data/demo_<i>/obs/<key>` of a sidecar
/// of each LIBERO task file under `data` (or of the one task file `data`), in `out` — what
/// `ljepa robomimic` writes: datasets linked to the task file's (HDF5 external links), slots
/// float32 [T, N*D] with one row per raw step (step t holds kept frame K*floor(t/K)'s slots).
/// Returns the written paths.
#[pyfunction]
#[pyo3(signature = (slots, data, out, key = "slots", force = false))]
fn write_robomimic(
    py: Python<'_>,
    slots: PathBuf,
    data: PathBuf,
    out: PathBuf,
    key: &str,
    force: bool,
) -> PyResult<Vec<String>> {
    let opts = libero_jepa::data::robomimic::RobomimicOptions {
        slots,
        data,
        out,
        key: key.to_string(),
        force,
    };
    compute(py, move || {
        Ok(libero_jepa::data::robomimic::write_robomimic(&opts)?
            .into_iter()
            .map(|w| w.path.to_string_lossy().into_owned())
            .collect())
    })
}

// ------------------------------------------------------------------------------------------------
// The synthetic world

/// One episode of `ljepa synth`'s tabletop world, drawn as `ljepa plan closed-loop --protocol
/// expert-final --seeds seed` draws its episode `episode` (task `episode mod tasks`, its initial scene, and the goal the
/// scripted expert reaches in `demo_steps` steps), or with `SynthEpisode.dataset` as the public
/// protocol (`--protocol dataset`, the CLI's default) draws it. The gymnasium environment
/// `ljepa/Tabletop-v0` (ljepa.env) is built on it.
#[pyclass(module = "ljepa._native")]
struct SynthEpisode {
    setup: EpisodeSetup,
    scene: Scene,
    image_size: usize,
    steps: usize,
    /// The public protocol's draw: the held-out demo, its start step, the redraws, the demo's
    /// own actions from the start (None for an expert-final episode).
    drawn: Option<ProtocolEpisode>,
}

fn upright_to_stored(mut rgb: Vec<u8>, size: usize) -> Vec<u8> {
    // LIBERO's files and environments give images in OpenGL row order (upside down)
    apply_flip(&mut rgb, (1, size, size), Flip::Vertical);
    rgb
}

/// The synthetic world renders square images of `MIN_IMAGE_SIZE..=MAX_IMAGE_SIZE` pixels.
fn image_size_in_range(image_size: usize) -> Result<()> {
    if !(synth::MIN_IMAGE_SIZE..=synth::MAX_IMAGE_SIZE).contains(&image_size) {
        return Err(err!(
            "image_size must be in {}..={}",
            synth::MIN_IMAGE_SIZE,
            synth::MAX_IMAGE_SIZE
        ));
    }
    Ok(())
}

fn image<'py>(py: Python<'py>, rgb: Vec<u8>, size: usize) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, rgb)
        .reshape(vec![size, size, 3])?
        .into_any())
}

#[pymethods]
impl SynthEpisode {
    #[new]
    #[pyo3(signature = (seed = 0, episode = 0, tasks = 5, demo_steps = 80, image_size = 128))]
    fn new(
        py: Python<'_>,
        seed: u64,
        episode: usize,
        tasks: usize,
        demo_steps: usize,
        image_size: usize,
    ) -> PyResult<Self> {
        let e = |e| py_err(py, e);
        if tasks == 0 || demo_steps == 0 {
            return Err(e(err!("tasks and demo_steps must be at least 1")));
        }
        image_size_in_range(image_size).map_err(e)?;
        let setup = compute(py, move || {
            Ok(episode_setup(
                seed, episode, tasks, demo_steps, image_size, false,
            ))
        })?;
        Ok(Self {
            scene: setup.scene.clone(),
            setup,
            image_size,
            steps: 0,
            drawn: None,
        })
    }

    /// Episode `episode` of seed `seed` as `ljepa plan closed-loop` (`--protocol dataset`, with
    /// these settings) draws it: a held-out demo of `demo_min_steps..=demo_max_steps` steps, a
    /// start at least `goal_offset` steps before its end, the goal the demo's state and frame
    /// `goal_offset` steps on; a draw that starts within `tolerance` of its goal is drawn again.
    #[staticmethod]
    #[pyo3(signature = (seed = 0, episode = 0, tasks = 5, goal_offset = 25, demo_min_steps = 64, demo_max_steps = 88, tolerance = 0.03, image_size = 128, budget = 50))]
    #[allow(clippy::too_many_arguments)]
    fn dataset(
        py: Python<'_>,
        seed: u64,
        episode: usize,
        tasks: usize,
        goal_offset: usize,
        demo_min_steps: usize,
        demo_max_steps: usize,
        tolerance: f64,
        image_size: usize,
        budget: usize,
    ) -> PyResult<Self> {
        let e = |e| py_err(py, e);
        if tasks == 0 || goal_offset == 0 || budget == 0 {
            return Err(e(err!("tasks, goal_offset and budget must be at least 1")));
        }
        if !(tolerance.is_finite() && tolerance > 0.0) {
            return Err(e(err!("tolerance must be positive, not {tolerance}")));
        }
        image_size_in_range(image_size).map_err(e)?;
        let drawn = compute(py, move || {
            dataset_episode(
                seed,
                episode,
                tasks,
                goal_offset,
                demo_min_steps,
                demo_max_steps,
                tolerance,
                image_size,
                budget,
            )
        })?;
        Ok(Self {
            scene: drawn.setup.scene.clone(),
            setup: drawn.setup.clone(),
            image_size,
            steps: 0,
            drawn: Some(drawn),
        })
    }

    /// The public protocol's episode: the held-out demo's length in steps (None otherwise).
    #[getter]
    fn demo_steps(&self) -> Option<usize> {
        self.drawn.as_ref().map(|d| d.demo_steps)
    }

    /// The public protocol's episode: the start step in the held-out demo (None otherwise).
    #[getter]
    fn start_step(&self) -> Option<usize> {
        self.drawn.as_ref().map(|d| d.start_step)
    }

    /// The public protocol's episode: the draws rejected for starting solved (None otherwise).
    #[getter]
    fn redraws(&self) -> Option<usize> {
        self.drawn.as_ref().map(|d| d.redraws)
    }

    /// The public protocol's episode: the demo's own raw actions from the start, one per step
    /// of the budget (still, gripper held, past the demo's end) — the expert-replay row's
    /// policy (None otherwise).
    #[getter]
    fn expert_actions(&self) -> Option<Vec<Vec<f64>>> {
        self.drawn
            .as_ref()
            .map(|d| d.replay.iter().map(|a| a.to_vec()).collect())
    }

    /// `synth`'s task index of this episode.
    #[getter]
    fn task(&self) -> usize {
        self.setup.task
    }

    /// Steps taken since the start.
    #[getter]
    fn steps(&self) -> usize {
        self.steps
    }

    /// Applies one raw action [7]: Δx, Δy, Δz, rotation (3), gripper; each clamped to [-1, 1]
    /// by the world, as `plan closed-loop` executes a plan's rows.
    fn step(&mut self, py: Python<'_>, action: Vec<f64>) -> PyResult<()> {
        if action.len() != 7 {
            return Err(py_err(
                py,
                err!("action: {} values, the world takes 7", action.len()),
            ));
        }
        if let Some(i) = action.iter().position(|x| !x.is_finite()) {
            return Err(py_err(
                py,
                err!(
                    "action: holds a non-finite value ({} at index {i})",
                    action[i]
                ),
            ));
        }
        let a: [f64; 7] = std::array::from_fn(|i| action[i]);
        self.scene.step(&a);
        self.steps += 1;
        Ok(())
    }

    /// The distance (m) of the task's object to its goal position.
    fn distance(&self) -> f64 {
        distance(&self.scene, &self.setup)
    }

    /// The initial distance (m).
    #[getter]
    fn initial_distance(&self) -> f64 {
        distance(&self.setup.scene, &self.setup)
    }

    /// The agent view [S,S,3] u8: upright, or (stored=True) in LIBERO's stored row order.
    #[pyo3(signature = (stored = false))]
    fn render<'py>(&self, py: Python<'py>, stored: bool) -> PyResult<Bound<'py, PyAny>> {
        let rgb = self.scene.render_agentview(self.image_size);
        let rgb = if stored {
            upright_to_stored(rgb, self.image_size)
        } else {
            rgb
        };
        image(py, rgb, self.image_size)
    }

    /// The goal frame [S,S,3] u8 (the expert demo's last; in the public protocol the held-out
    /// demo's `goal_offset` steps after the start), upright or stored.
    #[pyo3(signature = (stored = false))]
    fn goal_image<'py>(&self, py: Python<'py>, stored: bool) -> PyResult<Bound<'py, PyAny>> {
        let rgb = self.setup.goal_image.clone();
        let rgb = if stored {
            upright_to_stored(rgb, self.image_size)
        } else {
            rgb
        };
        image(py, rgb, self.image_size)
    }

    /// The robot's proprio [8]: end-effector position (3), orientation (3), gripper (2), raw.
    fn proprio(&self) -> Vec<f64> {
        synth::proprio(&self.scene).to_vec()
    }

    /// The goal state's proprio [8], raw.
    #[getter]
    fn goal_proprio(&self) -> Vec<f64> {
        self.setup.goal_proprio.to_vec()
    }
}

// ------------------------------------------------------------------------------------------------
// The report and fine-tuning

/// The action-sensitivity report as `ljepa report` computes it, returned as report.json's dict;
/// with `out`, the same files are written there too.
#[pyfunction]
#[pyo3(signature = (slots, predictors, horizons = vec![1, 3, 5, 10], trajectories = 100, seed = 0, out = None, stride = None, keep_history_actions = false, reorder = true, zero_mode = "raw", bootstrap = 1000, batch = 100, dump_rollouts = false, dtype = "f32", device = "cpu", progress = true))]
#[allow(clippy::too_many_arguments)]
fn report<'py>(
    py: Python<'py>,
    slots: PathBuf,
    predictors: Vec<PathBuf>,
    horizons: Vec<usize>,
    trajectories: usize,
    seed: u64,
    out: Option<PathBuf>,
    stride: Option<usize>,
    keep_history_actions: bool,
    reorder: bool,
    zero_mode: &str,
    bootstrap: usize,
    batch: usize,
    dump_rollouts: bool,
    dtype: &str,
    device: &str,
    progress: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let e = |e| py_err(py, e);
    // checked here, once, as the CLI checks --horizons where it parses it
    let horizons = Horizons::new(horizons).map_err(|h| e(h.into()))?;
    let opts = ReportOptions {
        slots,
        predictors,
        horizons,
        trajectories,
        seed,
        out,
        stride,
        history_actions: HistoryActions::keeping(keep_history_actions),
        reorder,
        zero_mode: choice(zero_mode, "zero_mode").map_err(e)?,
        bootstrap,
        batch,
        dump_rollouts,
        progress,
        precision: precision(dtype).map_err(e)?,
    };
    let device = device.to_string();
    let json = compute(py, move || {
        cpu_runs_models()?;
        Ok(run_report(&opts, &parse_device(&device)?)?.json)
    })?;
    json_to_py(py, &json)
}

fn parse_mask_mode(name: &str) -> Result<MaskingMode> {
    match name {
        "random" => Ok(MaskingMode::Random),
        "fixed" => Ok(MaskingMode::Fixed),
        other => bail!("mask_mode {other:?}: not one of random, fixed"),
    }
}

/// Fine-tunes a predictor as `ljepa finetune` (the same options, resolved over the preset), in
/// this process. `callback(progress)` is called after every step with a dict {step, steps,
/// eval}; an exception it raises stops the run (resume=True continues it later). Returns the
/// run's evaluations, [{step, horizon, trajectories, gt_cos, zero_cos, delta: {mean, lo, hi}}].
#[pyfunction]
#[pyo3(signature = (init, slots, out, preset = None, *, resume = false, callback = None, progress = true, device = "cpu", dtype = None, pred_loss = None, contrastive = None, margin = None, inverse_dynamics = None, inv_hidden = None, fac = false, mask = None, mask_mode = None, lr = None, action_lr = None, weight_decay = None, steps = None, batch = None, seed = None, ema = None, schedule = None, warmup = None, clip = None, eval_every = None, eval_horizon = None, eval_trajectories = None, eval_seed = None, eval_ema = false, eval_zero_mode = None, eval_stride = None, eval_keep_history_actions = false, keep_every = None))]
#[allow(clippy::too_many_arguments)]
fn finetune<'py>(
    py: Python<'py>,
    init: PathBuf,
    slots: PathBuf,
    out: PathBuf,
    preset: Option<&str>,
    resume: bool,
    callback: Option<Py<PyAny>>,
    progress: bool,
    device: &str,
    dtype: Option<&str>,
    pred_loss: Option<&str>,
    contrastive: Option<f64>,
    margin: Option<f64>,
    inverse_dynamics: Option<f64>,
    inv_hidden: Option<usize>,
    fac: bool,
    mask: Option<usize>,
    mask_mode: Option<&str>,
    lr: Option<f64>,
    action_lr: Option<f64>,
    weight_decay: Option<f64>,
    steps: Option<u64>,
    batch: Option<usize>,
    seed: Option<u64>,
    ema: Option<f64>,
    schedule: Option<&str>,
    warmup: Option<u64>,
    clip: Option<f64>,
    eval_every: Option<u64>,
    eval_horizon: Option<usize>,
    eval_trajectories: Option<usize>,
    eval_seed: Option<u64>,
    eval_ema: bool,
    eval_zero_mode: Option<&str>,
    eval_stride: Option<usize>,
    eval_keep_history_actions: bool,
    keep_every: Option<u64>,
) -> PyResult<Bound<'py, PyAny>> {
    let e = |e| py_err(py, e);
    let overrides = Overrides {
        preset: preset
            .map(|p| choice::<Preset>(p, "preset"))
            .transpose()
            .map_err(e)?,
        pred_loss: pred_loss
            .map(|p| choice::<PredLoss>(p, "pred_loss"))
            .transpose()
            .map_err(e)?,
        contrastive,
        margin,
        inverse_dynamics,
        inv_hidden,
        fac,
        mask,
        mask_mode: mask_mode.map(parse_mask_mode).transpose().map_err(e)?,
        lr,
        action_lr,
        weight_decay,
        steps,
        batch,
        seed,
        ema,
        schedule: schedule
            .map(|s| choice::<ScheduleKind>(s, "schedule"))
            .transpose()
            .map_err(e)?,
        warmup,
        clip,
        eval_every,
        eval_horizon,
        eval_trajectories,
        eval_seed,
        eval_ema,
        eval_zero_mode: eval_zero_mode
            .map(|z| choice::<ZeroMode>(z, "eval_zero_mode"))
            .transpose()
            .map_err(e)?,
        keep_every,
        eval_stride,
        eval_keep_history_actions,
        dtype: dtype.map(precision).transpose().map_err(e)?,
    };
    // an exception raised by the callback, handed back to the caller as it was raised
    let raised: Arc<Mutex<Option<PyErr>>> = Arc::new(Mutex::new(None));
    let on_step = callback.map(|cb| {
        let raised = raised.clone();
        let f: libero_jepa::finetune::run::StepObserver = Arc::new(move |p: &StepProgress| {
            Python::attach(|py| -> Result<()> {
                let call = || -> PyResult<()> {
                    let d = PyDict::new(py);
                    d.set_item("step", p.step)?;
                    d.set_item("steps", p.steps)?;
                    match &p.eval {
                        Some(r) => {
                            let v = serde_json::to_value(r).map_err(|e| py_err(py, e.into()))?;
                            d.set_item("eval", json_to_py(py, &v)?)?
                        }
                        None => d.set_item("eval", py.None())?,
                    }
                    cb.call1(py, (d,))?;
                    Ok(())
                };
                call().map_err(|err| {
                    if let Ok(mut r) = raised.lock() {
                        *r = Some(err);
                    }
                    err!("stopped by the callback at step {}", p.step)
                })
            })
        });
        f
    });
    let device = device.to_string();
    let result = compute(py, move || {
        cpu_runs_models()?;
        let device = parse_device(&device)?;
        let file = LjepaFile::open_kind(&init, file_kind::CJEPA_PREDICTOR, &device)?;
        let base: CjepaConfig = file.parse_config()?;
        drop(file);
        let cfg =
            FinetuneConfig::resolve(&overrides, (base.masking.k, base.masking.mode), base.fac);
        libero_jepa::finetune::run::check_settings(&cfg)?;
        let evals = run_finetune(
            &RunInputs {
                init,
                slots,
                out,
                resume,
                wait_at_step: None,
                progress,
                on_step,
            },
            &cfg,
            &device,
        )?;
        Ok(evals
            .into_iter()
            .map(|(step, r)| {
                let mut v = serde_json::to_value(&r).unwrap_or_default();
                v["step"] = step.into();
                v
            })
            .collect::<Vec<_>>())
    });
    if let Some(err) = raised.lock().ok().and_then(|mut r| r.take()) {
        return Err(err);
    }
    json_to_py(py, &serde_json::Value::Array(result?))
}

// ------------------------------------------------------------------------------------------------
// The module

/// Sets the package's thread count (0: rayon's default, one per CPU). No number depends on it.
#[pyfunction]
fn set_num_threads(py: Python<'_>, threads: usize) -> PyResult<()> {
    let p = build_pool(threads).map_err(|e| py_err(py, e))?;
    let mut w = POOL
        .write()
        .map_err(|_| py_err(py, err!("thread pool lock poisoned")))?;
    *w = Some(Arc::new(p));
    Ok(())
}

/// The package's thread count.
#[pyfunction]
fn get_num_threads(py: Python<'_>) -> PyResult<usize> {
    Ok(pool().map_err(|e| py_err(py, e))?.current_num_threads())
}

/// The matrix-product kernel a dtype runs on this CPU (what outputs record as `matmul_kernel`).
#[pyfunction]
#[pyo3(signature = (dtype = "f32"))]
fn kernel_name(py: Python<'_>, dtype: &str) -> PyResult<String> {
    Ok(precision(dtype)
        .map_err(|e| py_err(py, e))?
        .kernel_name(&Device::Cpu))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // as the binary: glibc keeps freed memory instead of returning it page by page (candle
    // allocates a buffer per op; benches/README.md), unless LJEPA_NO_MALLOPT is set
    if std::env::var_os("LJEPA_NO_MALLOPT").is_none() {
        ljepa_kernels::keep_freed_memory();
    }
    m.add_class::<Encoder>()?;
    m.add_class::<EncoderStream>()?;
    m.add_class::<Predictor>()?;
    m.add_class::<Planner>()?;
    m.add_class::<SlotFolder>()?;
    m.add_class::<LiberoFile>()?;
    m.add_class::<SynthEpisode>()?;
    m.add_function(wrap_pyfunction!(demo_seed, m)?)?;
    m.add_function(wrap_pyfunction!(write_robomimic, m)?)?;
    m.add_function(wrap_pyfunction!(report, m)?)?;
    m.add_function(wrap_pyfunction!(finetune, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(kernel_name, m)?)?;
    Ok(())
}
