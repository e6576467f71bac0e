//! Small helpers shared by every module: hashing, atomic writes, seeded randomness.

use std::collections::HashMap;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sha2::{Digest, Sha256};

/// An option whose value is one of a fixed set of names (a preset, a loss, a schedule …). The
/// library parses the names; the `ljepa` binary lists them in its help and errors.
pub trait Choice: Sized + Copy + PartialEq + 'static {
    const CHOICES: &'static [(&'static str, Self)];

    fn from_name(name: &str) -> Option<Self> {
        Self::CHOICES.iter().find(|c| c.0 == name).map(|c| c.1)
    }

    fn name(self) -> &'static str {
        Self::CHOICES
            .iter()
            .find(|c| c.1 == self)
            .map_or("?", |c| c.0)
    }
}

/// The armed crash points (`LJEPA_CRASH_AT`, `LJEPA_CRASH_LOG`), read once; None when neither
/// variable is set.
#[cfg(feature = "crash-points")]
struct CrashPoints {
    at: Option<(String, usize)>,
    log: Option<PathBuf>,
    seen: std::sync::Mutex<HashMap<String, usize>>,
}

#[cfg(feature = "crash-points")]
fn crash_points() -> Option<&'static CrashPoints> {
    static ARMED: std::sync::OnceLock<Option<CrashPoints>> = std::sync::OnceLock::new();
    ARMED
        .get_or_init(|| {
            let at = std::env::var("LJEPA_CRASH_AT").ok().and_then(|v| {
                let (n, k) = v.rsplit_once('#')?;
                Some((n.to_string(), k.parse().ok()?))
            });
            let log = std::env::var_os("LJEPA_CRASH_LOG").map(PathBuf::from);
            (at.is_some() || log.is_some()).then(|| CrashPoints {
                at,
                log,
                seen: std::sync::Mutex::new(HashMap::new()),
            })
        })
        .as_ref()
}

/// Fault injection for the resume tests (tests/finetune_resume.rs, tests/libero_extract.rs,
/// tests/task_match.rs, tests/plan_cli.rs), compiled only with the `crash-points` feature, which
/// only test builds turn on (Cargo.toml: the package's dev-dependency on itself); the product's
/// `cargo build --release` has none and reads neither variable. Every place where a resumable
/// job makes progress durable calls this with a stable name (`write:<file>` before a temporary
/// is renamed into place, `renamed:<file>` after, …). With `LJEPA_CRASH_AT=<name>#<n>` the
/// process aborts the n-th time it reaches `<name>` — no destructors, no flushing, as under
/// `kill -9`; with `LJEPA_CRASH_LOG=<file>` every point reached is appended to that file, so a
/// test can enumerate them and crash at each. Without either variable it costs one cached
/// environment lookup.
#[cfg(feature = "crash-points")]
pub(crate) fn crash_point(name: &str) {
    let Some(a) = crash_points() else { return };
    let Ok(mut seen) = a.seen.lock() else { return };
    let n = seen.entry(name.to_string()).or_insert(0);
    *n += 1;
    if let Some(log) = &a.log {
        if let Ok(mut f) = fs::OpenOptions::new().create(true).append(true).open(log) {
            let _ = writeln!(f, "{name}#{n}");
        }
    }
    if a.at.as_ref().is_some_and(|(at, k)| at == name && k == n) {
        std::process::abort();
    }
}

/// Without the `crash-points` feature (the product's build): nothing.
#[cfg(not(feature = "crash-points"))]
#[inline(always)]
pub(crate) fn crash_point(_name: &str) {}

/// Whether a crash point is armed: writers that could leave a torn record split their write in
/// two only then.
#[cfg(feature = "crash-points")]
pub(crate) fn crash_points_armed() -> bool {
    crash_points().is_some()
}

/// Without the `crash-points` feature: never.
#[cfg(not(feature = "crash-points"))]
#[inline(always)]
pub(crate) fn crash_points_armed() -> bool {
    false
}

pub(crate) fn file_label(path: &Path) -> String {
    path.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// This machine's name (temporaries and locks of shards on several machines carry it).
pub(crate) fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "host".into())
}

/// SHA-256 of a file's bytes, hex encoded (recorded in every report and checkpoint).
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("{}: read failed", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A temporary sibling of `path` (same folder, so the final rename is atomic), unique to this
/// machine, process and call: `.<name>.<pid>@<host>.<n>.tmp` (the pid alone let two threads
/// writing the same file share one temporary name; the host tells apart the shards of one
/// extraction on several machines, which write into one folder). [`remove_dead_temps`] reads
/// the name back.
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(
        ".{name}.{}@{}.{n}.tmp",
        std::process::id(),
        hostname()
    ))
}

/// Writes through `write` into a temporary file, fsyncs it, then renames it over `path`:
/// a reader never sees a half-written file, and a failed or killed writer leaves nothing at
/// `path` (a killed one, only a `.tmp`). Errors name `path`, not the hidden temporary.
pub(crate) fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let p = path.display();
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            fs::create_dir_all(dir)
                .with_context(|| format!("{p}: cannot create its folder {}", dir.display()))?;
        }
    }
    let tmp = temp_path(path);
    let label = file_label(path);
    let result = write(&tmp)
        .and_then(|_| Ok(fs::File::open(&tmp)?.sync_all()?))
        .map_err(|e| anyhow::anyhow!("{p}: cannot write ({e:#})"))
        .and_then(|_| {
            crash_point(&format!("write:{label}"));
            fs::rename(&tmp, path).with_context(|| format!("{p}: cannot rename into place"))
        });
    match result {
        Ok(()) => {
            crash_point(&format!("renamed:{label}"));
            // make the rename itself durable
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                if let Ok(d) = fs::File::open(dir) {
                    let _ = d.sync_all();
                }
            }
            Ok(())
        }
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Removes the temporaries that dead writers left in `dir` ([`temp_path`] names): on this
/// machine, those whose process no longer exists; from another machine, those older than an
/// hour. Live writers' files stay, so two jobs writing into one folder (shards building the
/// manifest at the same moment, say) never delete each other's.
pub(crate) fn remove_dead_temps(dir: &Path) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    let host = hostname();
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        // .<file name>.<pid>@<host>.<counter>.tmp
        let Some((writer, _counter)) = name
            .strip_prefix('.')
            .and_then(|n| n.strip_suffix(".tmp"))
            .and_then(|n| n.rsplit_once('.'))
        else {
            continue;
        };
        let Some((pid, writer_host)) = writer
            .rsplit_once('@')
            .and_then(|(a, h)| Some((a.rsplit_once('.')?.1, h)))
        else {
            continue;
        };
        let dead = if writer_host == host {
            pid != std::process::id().to_string() && !Path::new(&format!("/proc/{pid}")).exists()
        } else {
            e.metadata()
                .and_then(|m| m.modified())
                .is_ok_and(|t| t.elapsed().is_ok_and(|a| a.as_secs() > 3600))
        };
        if dead {
            tracing::info!(file = %e.path().display(), "removing a temporary left by a killed run");
            let _ = fs::remove_file(e.path());
        }
    }
}

pub(crate) fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |tmp| {
        let mut f = fs::File::create(tmp)?;
        f.write_all(bytes)?;
        Ok(())
    })
}

/// Saves named tensors (any dtype) and string metadata as one safetensors file, atomically.
/// The bytes are a function of the contents alone: the safetensors crate writes the metadata
/// map in hash order (two runs of the same job gave files with different sha256), so the header
/// is written again here with every map in sorted key order.
pub fn save_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let contiguous: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(contiguous.iter().map(|(k, t)| (k.as_str(), t)), metadata)
        .with_context(|| format!("{}: cannot serialise tensors", path.display()))?;
    let bytes = with_sorted_header(bytes)
        .with_context(|| format!("{}: cannot serialise tensors", path.display()))?;
    write_bytes_atomic(path, &bytes)
}

/// Rewrites a serialised safetensors file's JSON header with sorted keys (same entries, so the
/// same length once padded; the data offsets do not move).
fn with_sorted_header(mut bytes: Vec<u8>) -> Result<Vec<u8>> {
    use std::collections::BTreeMap;
    let n = u64::from_le_bytes(bytes[..8].try_into()?) as usize;
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n])?;
    let sorted: BTreeMap<&str, serde_json::Value> = header
        .iter()
        .map(|(k, v)| {
            let v = match v.as_object() {
                // every object in the header, `__metadata__` included, in key order
                Some(o) => serde_json::to_value(o.iter().collect::<BTreeMap<_, _>>())?,
                None => v.clone(),
            };
            Ok((k.as_str(), v))
        })
        .collect::<Result<_>>()?;
    let mut text = serde_json::to_vec(&sorted)?;
    anyhow::ensure!(text.len() <= n, "the sorted header grew");
    text.resize(n, b' ');
    bytes[8..8 + n].copy_from_slice(&text);
    Ok(bytes)
}

/// Reads the tensors `names` of a safetensors input file as F32 on `device` (F32 or F64
/// stored), each checked finite; other tensors are skipped with a warning. Errors name the file
/// and the tensor.
pub fn read_input_tensors(
    path: &Path,
    names: &[&str],
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    use candle_core::DType;
    let p = path.display();
    let bytes = fs::read(path).with_context(|| format!("{p}: cannot read"))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{p}: not a valid safetensors file ({e})"))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if !names.contains(&name.as_str()) {
            tracing::warn!(
                tensor = name,
                "{p}: ignoring an input tensor that is not used"
            );
            continue;
        }
        let dtype = match view.dtype() {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::F64 => DType::F64,
            d => anyhow::bail!("{p}: tensor `{name}` has dtype {d:?}, expected F32"),
        };
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?
            .to_dtype(DType::F32)?;
        check_finite(&t, &format!("{p}: tensor `{name}`"))?;
        out.insert(name, t.to_device(device)?);
    }
    Ok(out)
}

/// Standard-normal values from a seeded ChaCha8 stream. candle's CPU RNG cannot be seeded
/// (docs/candle.md §0.5), so every random tensor of the toolkit comes from here.
pub fn seeded_normal(seed: u64, shape: &[usize], device: &Device) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

/// Fails when a tensor holds NaN or infinite values; `what` names it in the message.
pub(crate) fn check_finite(t: &Tensor, what: &str) -> Result<()> {
    let v = t
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        anyhow::bail!(
            "{what}: holds a non-finite value ({} at flat index {i})",
            v[i]
        );
    }
    Ok(())
}

/// Runs `f` on a thread of rayon's global pool (directly, if this is one already).
///
/// Why: the CPU kernels split their work with rayon. Called from a thread outside the pool (a
/// binary's main thread), every parallel op hands its work to the pool and the caller sleeps on
/// a futex until it is done, then has to be woken: tens of µs on a VM, for each of the ~40
/// parallel ops of a batch-1 predictor forward. On a worker the same ops are work-stealing
/// joins: the calling worker takes a share itself and nobody sleeps between ops.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    rayon::scope(|_| f())
}

/// [`on_pool`] for a caller outside the pool, with up to `awake - 1` of the pool's other threads
/// kept awake until `f` returns: each runs a task that takes pending work (`rayon::yield_now`)
/// or spins, instead of going to sleep between `f`'s parallel ops. `awake` is the parallelism
/// `f`'s ops can use (a pool of 16 has no use for 15 spinners when an op has 8 tasks). Inside
/// the pool, just `f()`.
///
/// Why: a rayon worker that finds no work sleeps after a few µs, and on a VM a sleeping vCPU
/// halts and is given back to the host; waking it takes the host's scheduler, up to a
/// millisecond when the host is busy. A batch-1 predictor forward has ~20 parallel ops 0.1 ms
/// apart, so most of them waited for a wake-up (measured, 2 threads: best-of-30 forward 3.65 →
/// 3.12 ms, median of those 4.11 → 3.42 ms, for 8.0 → 11.8 CPU-ms of which the rest is
/// spinning). PyTorch's OpenMP threads spin between ops the same way.
pub(crate) fn on_pool_hot<R: Send>(awake: usize, f: impl FnOnce() -> R + Send) -> R {
    use std::sync::atomic::{AtomicBool, Ordering};
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let done = AtomicBool::new(false);
    rayon::scope(|s| {
        let home = rayon::current_thread_index();
        for _ in 1..rayon::current_num_threads().min(awake) {
            let done = &done;
            s.spawn(move |_| {
                // the thread running `f` may pick this task up while it waits inside one of
                // f's joins: spinning there would wait for itself
                if rayon::current_thread_index() == home {
                    return;
                }
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let r = f();
        done.store(true, Ordering::Release);
        r
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// From outside the pool (the keepers run on the global pool's other threads while `f`'s
    /// parallel ops run, and stop when it returns), nested, and from inside a pool of one.
    #[test]
    fn on_pool_hot_returns_what_f_returns_and_ends() {
        use rayon::prelude::*;
        let sums = || -> u64 {
            (0..50u64)
                .map(|i| (0..10_000u64).into_par_iter().map(|x| x ^ i).sum::<u64>())
                .sum()
        };
        let want: u64 = (0..50u64)
            .map(|i| (0..10_000u64).map(|x| x ^ i).sum::<u64>())
            .sum();
        for _ in 0..20 {
            assert_eq!(on_pool_hot(8, sums), want);
            assert_eq!(on_pool_hot(2, || on_pool_hot(8, sums) + 1), want + 1);
        }
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert_eq!(one.install(|| on_pool_hot(8, sums)), want);
    }

    #[test]
    fn concurrent_atomic_writes_of_one_file_do_not_share_a_temporary() {
        let dir = std::env::temp_dir().join(format!("ljepa-util-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("out.json");
        let (a, b) = (temp_path(&path), temp_path(&path));
        assert_ne!(a, b);
        assert_eq!(a.parent(), path.parent());
        // eight writers of one path at once: each rename must find its own temporary file
        let texts: Vec<String> = (0..8).map(|i| format!("{i}").repeat(100_000)).collect();
        std::thread::scope(|s| {
            for t in &texts {
                let path = &path;
                s.spawn(move || write_bytes_atomic(path, t.as_bytes()).unwrap());
            }
        });
        let got = fs::read_to_string(&path).unwrap();
        assert!(texts.contains(&got), "a mix of writes: {} bytes", got.len());
        let left: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "temporary files left behind");
        fs::remove_dir_all(&dir).unwrap();
    }
}
