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
/// process and this call: the pid alone let two threads writing the same file share one
/// temporary name. (Extraction, whose output folder may be shared by several machines, names
/// its own with the host as well: data/extract.rs.)
pub fn temp_path(path: &Path) -> PathBuf {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.{n}.tmp", std::process::id()))
}

/// Writes through `write` into a temporary file, fsyncs it, then renames it over `path`:
/// a reader never sees a half-written file, and a killed writer leaves only a `.tmp` behind.
pub fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create folder", dir.display()))?;
        }
    }
    let tmp = temp_path(path);
    let result = write(&tmp).and_then(|_| {
        fs::File::open(&tmp)?.sync_all()?;
        fs::rename(&tmp, path)
            .with_context(|| format!("{}: cannot rename into place", path.display()))
    });
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |tmp| {
        let mut f =
            fs::File::create(tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
        f.write_all(bytes)?;
        Ok(())
    })
}

/// Saves named tensors (any dtype) and string metadata as one safetensors file, atomically.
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
    write_bytes_atomic(path, &bytes)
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
pub fn check_finite(t: &Tensor, what: &str) -> Result<()> {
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

/// `weights/<file>` of this checkout (the demo weights the benchmarks run on), after
/// `keep_freed_memory` (as the `ljepa` binary does); panics with the recipe that makes it when
/// the file is missing.
pub fn demo_weights(file: &str) -> std::path::PathBuf {
    crate::models::ops::keep_freed_memory();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(file);
    assert!(
        path.exists(),
        "{} is missing: run `just demo-weights`",
        path.display()
    );
    path
}

/// Runs `f` on a thread of rayon's global pool (directly, if this is one already).
///
/// Why: the CPU kernels split their work with rayon. Called from a thread outside the pool (a
/// binary's main thread), every parallel op hands its work to the pool and the caller sleeps on
/// a futex until it is done, then has to be woken: tens of µs on a VM, for each of the ~40
/// parallel ops of a batch-1 predictor forward. On a worker the same ops are work-stealing
/// joins: the calling worker takes a share itself and nobody sleeps between ops.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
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
pub fn on_pool_hot<R: Send>(awake: usize, f: impl FnOnce() -> R + Send) -> R {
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
