//! Atomic writes: every file the toolkit writes goes to a temporary sibling first and is renamed
//! into place, so a reader never sees a half-written file and a killed writer leaves none.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Context, Result};

use super::crash::crash_point;
use super::hash::file_label;

/// This machine's name (temporaries and locks of shards on several machines carry it).
pub(crate) fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "host".into())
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
        .map_err(|e| crate::error::err!("{p}: cannot write ({e:#})"))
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

/// `value` as pretty-printed JSON with a trailing newline, written atomically
/// ([`write_bytes_atomic`]): the form of every JSON report, manifest and record the toolkit writes.
pub(crate) fn write_json_atomic(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value)
        .with_context(|| format!("{}: cannot serialise", path.display()))?;
    text.push('\n');
    write_bytes_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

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
