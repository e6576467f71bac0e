//! Advisory per-task locks for the extraction job, so that two runs over one output folder (a
//! second `ljepa extract` started by hand, or Slurm shards whose task lists overlap) never touch
//! each other's temporaries or per-demo caches.
//!
//! The lock is `flock(2)` on a small file (through `std::fs::File::try_lock`): the kernel drops
//! it when its holder exits, however it exits, so the lock of a killed run is simply taken over
//! by the next one — there is no stale-lock clean-up to get wrong. The file holds the holder's
//! pid and host for the message a second run prints. The holder removes the file after the
//! task's output is in place; a run that took the lock on a file removed meanwhile (it opened
//! it just before the removal) sees that the path no longer names its file and tries again.

use std::fs;
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use crate::error::{Context, Result};

/// An advisory `flock` on one task's lock file, held while alive (see the module docs).
pub struct TaskLock {
    file: fs::File,
    path: PathBuf,
}

/// What [`TaskLock::try_acquire`] found.
pub enum Acquired {
    /// The lock is ours until the value is dropped.
    Mine(TaskLock),
    /// Another live process holds the lock; the text names it (from the lock file).
    HeldBy(String),
}

impl TaskLock {
    /// Takes the lock at `path` (creating the file and its folders) without waiting.
    pub fn try_acquire(path: &Path) -> Result<Acquired> {
        let mut attempts = 0;
        loop {
            if let Some(dir) = path.parent() {
                fs::create_dir_all(dir)
                    .with_context(|| format!("{}: cannot create", dir.display()))?;
            }
            let opened = fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path);
            let mut file = match opened {
                // another run pruned the empty folder between our create and our open
                Err(e) if e.kind() == std::io::ErrorKind::NotFound && attempts < 3 => {
                    attempts += 1;
                    continue;
                }
                r => r.with_context(|| format!("{}: cannot open the lock file", path.display()))?,
            };
            match file.try_lock() {
                Ok(()) => {}
                Err(fs::TryLockError::WouldBlock) => {
                    let mut holder = String::new();
                    let _ = file.read_to_string(&mut holder);
                    let holder = holder.trim();
                    return Ok(Acquired::HeldBy(if holder.is_empty() {
                        "another process (it has not written its name yet)".into()
                    } else {
                        holder.to_string()
                    }));
                }
                Err(fs::TryLockError::Error(e)) => {
                    return Err(e).with_context(|| format!("{}: cannot lock", path.display()))
                }
            }
            // the holder before us may have removed the file between our open and our lock
            let same = match fs::metadata(path) {
                Ok(m) => {
                    let mine = file.metadata()?;
                    m.ino() == mine.ino() && m.dev() == mine.dev()
                }
                Err(_) => false,
            };
            if !same {
                continue;
            }
            file.set_len(0)?;
            file.seek(SeekFrom::Start(0))?;
            write!(
                file,
                "pid {} on host {}",
                std::process::id(),
                crate::io::hostname()
            )?;
            file.flush()?;
            return Ok(Acquired::Mine(TaskLock {
                file,
                path: path.to_path_buf(),
            }));
        }
    }

    /// Removes the lock file, then releases the lock (the task is finished: nobody needs it).
    pub fn release_and_remove(self) {
        let _ = fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}
