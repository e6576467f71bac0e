//! Writing a study's folder (`ljepa study splits`): the manifest (`splits.json`) and the demos of
//! its sets, one folder per set (`<root>/<name>/<suite>/<TASK>_demo.hdf5`, what `ljepa extract
//! --data` reads), resumable set by set.
//!
//! A set is written into `<root>/.partial-<name>/`, its record (`set.json`: the set as the
//! manifest holds it, and whether the ground-truth side files were written) last, and the folder
//! is renamed to `<root>/<name>/` once complete: a folder under a set's name is always a whole
//! set, and a rerun skips it when its record is this manifest's set, refuses it otherwise.

use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{write_set, DemoSet, Role, SplitManifest, SPLITS_NAME};
use crate::error::{bail, ensure, Context, Result};
use crate::io::write_json_atomic;

/// The record of a written set, `<root>/<name>/set.json`.
pub const SET_RECORD: &str = "set.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SetRecord {
    set: DemoSet,
    truth: bool,
}

/// What [`SplitManifest::write_study`] did with one set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetWritten {
    /// Written now, into `.partial-<name>` and renamed into place.
    Written,
    /// Already there from an earlier run, the same set.
    Kept,
}

impl SplitManifest {
    /// Writes `<root>/splits.json` (atomically) and the demos of every set with one of `roles`,
    /// each set once complete under `<root>/<name>/`; `done(set, what)` after each. `root` is
    /// created if its parent exists. A `splits.json` already there must be this manifest, and a
    /// set folder already there this manifest's set written with the same `truth`: a rerun
    /// after a kill writes only what is missing.
    pub fn write_study(
        &self,
        root: &Path,
        roles: &[Role],
        truth: bool,
        mut done: impl FnMut(&DemoSet, SetWritten),
    ) -> Result<()> {
        self.validate()?;
        let r = root.display();
        if !root.is_dir() {
            ensure!(
                !root.exists(),
                "{r}: exists and is not a folder (the study's folder)"
            );
            let parent = root.parent().filter(|p| !p.as_os_str().is_empty());
            if let Some(p) = parent {
                ensure!(
                    p.is_dir(),
                    "{r}: its parent folder {} does not exist",
                    p.display()
                );
            }
            fs::create_dir(root).with_context(|| format!("{r}: cannot create"))?;
        }
        let path = root.join(SPLITS_NAME);
        if path.exists() {
            let there = SplitManifest::read(&path).with_context(|| {
                format!("{r} holds a split manifest this run cannot resume from")
            })?;
            ensure!(
                &there == self,
                "{}: holds another split manifest than this run's (other sizes or seeds?): use another folder, or remove it to start over",
                path.display()
            );
        } else {
            self.write(&path)?;
        }
        for set in self.sets.iter().filter(|s| roles.contains(&s.role)) {
            let what = write_one(set, root, truth)?;
            done(set, what);
        }
        Ok(())
    }
}

fn write_one(set: &DemoSet, root: &Path, truth: bool) -> Result<SetWritten> {
    let record = SetRecord {
        set: set.clone(),
        truth,
    };
    let dir = root.join(&set.name);
    let d = dir.display();
    if dir.exists() {
        let rec_path = dir.join(SET_RECORD);
        let text = fs::read_to_string(&rec_path).with_context(|| {
            format!(
                "{d}: exists but is not a set this command wrote ({} cannot be read): remove it or use another folder",
                rec_path.display()
            )
        })?;
        let there: SetRecord = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a set record (corrupt?)", rec_path.display()))?;
        if there != record {
            bail!(
                "{d}: holds another set ({}, ground truth {}) than this manifest's ({}, ground truth {}): remove it or use another folder",
                there.set.synth.command_line(&there.set.name),
                there.truth,
                set.synth.command_line(&set.name),
                truth
            );
        }
        for s in &set.streams {
            ensure!(
                dir.join(&s.file).is_file(),
                "{d}: {} is missing (removed by hand?): remove the folder to write the set again",
                s.file
            );
        }
        return Ok(SetWritten::Kept);
    }
    let partial = root.join(format!(".partial-{}", set.name));
    if partial.exists() {
        fs::remove_dir_all(&partial).with_context(|| {
            format!(
                "{}: cannot remove what an interrupted run left",
                partial.display()
            )
        })?;
    }
    write_set(set, &partial, truth)?;
    write_json_atomic(&partial.join(SET_RECORD), &record)?;
    fs::rename(&partial, &dir)
        .with_context(|| format!("{}: cannot rename into place as {d}", partial.display()))?;
    Ok(SetWritten::Written)
}
