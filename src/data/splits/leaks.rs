//! The leak check of a split manifest: every test demo's stored agent-view frames and action
//! sequence, hashed, looked for in every training set's files ([`SplitManifest::find_leaks`]).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use serde::Serialize;

use super::{write_set, DemoSet, Role, SplitManifest};
use crate::data::libero::{list_task_files, Flip, TaskFile};
use crate::error::{bail, ensure, Context, Result};
use crate::io::sha256_bytes;

/// One demo of a set: the set, its task file (relative to the set's folder) and the demo number.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct DemoRef {
    /// The set's name (its folder under the study root).
    pub set: String,
    /// The task file, relative to the set's folder, with `/` separators.
    pub file: String,
    /// The demo's number: `demo_<demo>` in the task file.
    pub demo: usize,
}

impl std::fmt::Display for DemoRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{} demo_{}", self.set, self.file, self.demo)
    }
}

/// What identifies one demo's content: SHA-256 of each stored agent-view frame (the encoder's
/// input, as stored) and of its whole action sequence (f64, little-endian).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DemoFingerprint {
    /// The demo these hashes belong to.
    pub demo: DemoRef,
    /// One SHA-256 per stored agent-view frame, in frame order (the bytes as stored, unflipped).
    pub frames: Vec<[u8; 32]>,
    /// SHA-256 of the demo's actions `[T,7]`, row-major, each f64 little-endian.
    pub actions: [u8; 32],
}

/// Every demo of one task file, fingerprinted; `set` and `file` name it in the result.
pub fn fingerprint_task_file(path: &Path, set: &str, file: &str) -> Result<Vec<DemoFingerprint>> {
    let task = TaskFile::open(path)?;
    let (h, w) = task.image_hw;
    let mut out = vec![];
    for info in &task.demos {
        let all: Vec<usize> = (0..info.len).collect();
        let demo = task.read_demo(info, &all, Flip::None)?;
        let actions: Vec<u8> = demo.actions.iter().flat_map(|a| a.to_le_bytes()).collect();
        out.push(DemoFingerprint {
            demo: DemoRef {
                set: set.to_string(),
                file: file.to_string(),
                demo: info.index,
            },
            frames: demo.rgb.chunks(h * w * 3).map(sha256_bytes).collect(),
            actions: sha256_bytes(&actions),
        });
    }
    Ok(out)
}

/// A test demo found in a training set.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Leak {
    /// The test demo.
    pub test: DemoRef,
    /// The training demo that holds some of its frames or its action sequence.
    pub training: DemoRef,
    /// The role of the training demo's set.
    pub role: Role,
    /// How many of the test demo's frames the training demo holds.
    pub shared_frames: usize,
    /// How many frames the test demo has (the denominator of `shared_frames`).
    pub frames: usize,
    /// The same action sequence.
    pub same_actions: bool,
}

/// What [`SplitManifest::find_leaks`] looked at and found.
#[derive(Debug, Clone, Serialize)]
pub struct LeakReport {
    /// Test demos fingerprinted, over every test set.
    pub test_demos: usize,
    /// Their stored frames, all together.
    pub test_frames: usize,
    /// Demos and frames of the training sets, by role.
    pub training_demos: BTreeMap<Role, usize>,
    /// Frames of the training sets' demos, by role.
    pub training_frames: BTreeMap<Role, usize>,
    /// Every leak found, sorted by test demo then training demo.
    pub leaks: Vec<Leak>,
}

impl LeakReport {
    /// An error listing the leaks (the first ten), if there are any.
    pub fn ensure_clean(&self) -> Result<()> {
        if self.leaks.is_empty() {
            return Ok(());
        }
        let list: Vec<String> = self
            .leaks
            .iter()
            .take(10)
            .map(|l| {
                format!(
                    "{} is in the {} set as {} ({} of its {} frames{})",
                    l.test,
                    l.role.as_str(),
                    l.training,
                    l.shared_frames,
                    l.frames,
                    if l.same_actions {
                        ", the same actions"
                    } else {
                        ""
                    }
                )
            })
            .collect();
        bail!(
            "{} test demo(s) appear in training data: {}",
            self.leaks.len(),
            list.join("; ")
        )
    }
}

impl SplitManifest {
    /// Fingerprints every demo of `set` as written under `<root>/<name>`; a set whose folder is
    /// not there is written to `<root>/.scratch-<name>`, fingerprinted and removed. A folder that
    /// is there must hold exactly the set's task files (an earlier study's folder is refused);
    /// their demos are read as they are, however many there are, so that a demo copied into a
    /// folder by hand is checked like the others.
    fn fingerprint_set(set: &DemoSet, root: &Path) -> Result<Vec<DemoFingerprint>> {
        let present = root.join(&set.name);
        let (dir, scratch) = if present.exists() {
            (present, false)
        } else {
            let dir = root.join(format!(".scratch-{}", set.name));
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| {
                    format!(
                        "{}: cannot remove an earlier check's scratch",
                        dir.display()
                    )
                })?;
            }
            write_set(set, &dir, false)?;
            (dir, true)
        };
        let fingerprints = (|| -> Result<Vec<DemoFingerprint>> {
            let mut files = vec![];
            for path in list_task_files(&dir)? {
                let rel = path
                    .strip_prefix(&dir)
                    .map(|r| r.to_string_lossy().replace('\\', "/"))
                    .unwrap_or_default();
                files.push((rel, path));
            }
            let expected: Vec<&str> = set.streams.iter().map(|s| s.file.as_str()).collect();
            let mut found: Vec<&str> = files.iter().map(|(r, _)| r.as_str()).collect();
            let mut sorted = expected.clone();
            sorted.sort();
            found.sort();
            ensure!(
                found == sorted,
                "{}: holds the task files {found:?}, {} writes {sorted:?}",
                dir.display(),
                set.describe()
            );
            let mut out = vec![];
            for (rel, path) in &files {
                out.extend(fingerprint_task_file(path, &set.name, rel)?);
            }
            Ok(out)
        })();
        if scratch {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("{}: cannot remove the scratch folder", dir.display()))?;
        }
        fingerprints
    }

    /// Hashes every stored frame and every action sequence of the test sets' demos under `root`
    /// and looks for each in every training set (encoder, predictor, fine-tuning, ALOE): a test
    /// demo counts as leaked when a training demo holds any of its frames or its action sequence.
    /// Sets whose folders are missing are synthesised one at a time into a scratch folder
    /// (`.scratch-<name>`) and removed after. It reads the files, not the manifest's promise:
    /// it runs on a manifest that [`validate`](Self::validate) refuses as well.
    pub fn find_leaks(&self, root: &Path) -> Result<LeakReport> {
        let mut test = vec![];
        for set in self.sets_of(Role::Test) {
            test.extend(Self::fingerprint_set(set, root)?);
        }
        // what to look for: every test frame and action sequence, with the demos that hold it
        let mut by_frame: HashMap<[u8; 32], Vec<usize>> = HashMap::new();
        let mut by_actions: HashMap<[u8; 32], Vec<usize>> = HashMap::new();
        for (i, d) in test.iter().enumerate() {
            for f in &d.frames {
                by_frame.entry(*f).or_default().push(i);
            }
            by_actions.entry(d.actions).or_default().push(i);
        }
        let mut report = LeakReport {
            test_demos: test.len(),
            test_frames: test.iter().map(|d| d.frames.len()).sum(),
            training_demos: BTreeMap::new(),
            training_frames: BTreeMap::new(),
            leaks: vec![],
        };
        for set in self.sets.iter().filter(|s| s.role != Role::Test) {
            let training = Self::fingerprint_set(set, root)?;
            *report.training_demos.entry(set.role).or_default() += training.len();
            *report.training_frames.entry(set.role).or_default() +=
                training.iter().map(|d| d.frames.len()).sum::<usize>();
            for t in &training {
                // per test demo: how many of its frames this training demo holds
                let mut hits: BTreeMap<usize, (HashSet<[u8; 32]>, bool)> = BTreeMap::new();
                for f in &t.frames {
                    for &i in by_frame.get(f).into_iter().flatten() {
                        hits.entry(i).or_default().0.insert(*f);
                    }
                }
                for &i in by_actions.get(&t.actions).into_iter().flatten() {
                    hits.entry(i).or_default().1 = true;
                }
                for (i, (frames, same_actions)) in hits {
                    let shared = test[i]
                        .frames
                        .iter()
                        .filter(|f| frames.contains(*f))
                        .count();
                    report.leaks.push(Leak {
                        test: test[i].demo.clone(),
                        training: t.demo.clone(),
                        role: set.role,
                        shared_frames: shared,
                        frames: test[i].frames.len(),
                        same_actions,
                    });
                }
            }
        }
        report
            .leaks
            .sort_by(|a, b| (&a.test, &a.training).cmp(&(&b.test, &b.training)));
        Ok(report)
    }
}
