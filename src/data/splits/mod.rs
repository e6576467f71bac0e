//! The split manifest (`splits.json`): which synthetic demos serve which role of a study — the
//! encoder's training, the predictor's pretraining, fine-tuning, the ALOE head's training and the
//! test — disjoint by construction, and the check that the demos written for them are.
//!
//! **Why by stream.** `ljepa synth --seed S` draws every demo of a task file, in order, from one
//! random stream ([`task_stream_seed`]): demo i depends only on that stream's prefix, so two calls
//! whose files share a stream write the same first demos whatever their `--demos` (the demo job's
//! test file and the demo encoder's training file were the same frames for that reason: seed 0,
//! task 0 at the same position). A set here is one whole `synth` call, owned by one role, and
//! [`SplitManifest::validate`] refuses a manifest in which two roles' sets draw a task file from
//! the same stream. Different streams give different scenes (every position is a continuous random
//! draw), which [`SplitManifest::find_leaks`] checks on the files themselves: it hashes every
//! stored agent-view frame and every demo's action sequence of the test sets and looks for them in
//! every training set.
//!
//! **The committed demo weights.** Their data are sets of the manifest
//! ([`committed_demo_sets`]): the demo encoder's training and validation calls, as its weights
//! record them (`weights/videosaur_demo_trained.safetensors`, `ljepa.training`), and the demo
//! predictor's pretraining call (`just demo-predictor`). A study's own sets ([`StudySplits`]) take
//! seeds whose streams none of those use.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::libero::task_table;
use super::synth::{
    family_task_stream_seed, family_tasks, pick_tasks, task_stream_seed, write_dataset,
    SynthFamily, SynthOptions,
};
use crate::error::{bail, ensure, Context, Result};
pub use crate::formats::{SPLITS_FORMAT, SPLITS_FORMAT_VERSION, SPLITS_NAME};
use crate::io::write_json_atomic;
use crate::util::Choice;

mod leaks;
mod study;
pub use leaks::{fingerprint_task_file, DemoFingerprint, DemoRef, Leak, LeakReport};
pub use study::{SetWritten, SET_RECORD};

/// What a set of demos is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// Trained (or validated) the slot encoder.
    Encoder,
    /// Pretrained the predictor that fine-tuning starts from.
    Predictor,
    /// Fine-tunes the recipes.
    Finetune,
    /// Trains the ALOE task-match head.
    Aloe,
    /// Evaluated: never trains anything.
    Test,
}

impl Role {
    /// Every role, in the order above.
    pub const ALL: [Role; 5] = [
        Role::Encoder,
        Role::Predictor,
        Role::Finetune,
        Role::Aloe,
        Role::Test,
    ];

    /// The role's name in `splits.json` (its serde spelling) and in messages.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Encoder => "encoder",
            Role::Predictor => "predictor",
            Role::Finetune => "finetune",
            Role::Aloe => "aloe",
            Role::Test => "test",
        }
    }
}

/// One `ljepa synth` call of the released schema: every option that decides which demos it writes
/// (the image side is synth's default, 128, and the variant `released`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthCall {
    /// `--seed`: the call's seed, from which every task file's stream is derived.
    pub seed: u64,
    /// `--tasks`: task files written (`synth::pick_tasks` chooses them from the seed).
    pub tasks: usize,
    /// `--demos`: demos per task file.
    pub demos: usize,
    /// `--min-steps`: the shortest demo (steps).
    pub min_steps: usize,
    /// `--max-steps`: the longest demo (steps), inclusive.
    pub max_steps: usize,
    /// `--family`: a task family's name (`late-divergence`, docs/protocol.md §2.2) instead of the
    /// LIBERO-named tasks; absent for those.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<String>,
}

impl SynthCall {
    /// The family the call writes, if any (its name checked by [`check`](Self::check)).
    fn family(&self) -> Option<SynthFamily> {
        self.family.as_deref().and_then(SynthFamily::from_name)
    }

    /// The options `data::synth::write_dataset` takes for this call.
    pub fn options(&self, truth: bool) -> SynthOptions {
        SynthOptions {
            tasks: self.tasks,
            demos: self.demos,
            seed: self.seed,
            min_steps: self.min_steps,
            max_steps: self.max_steps,
            truth,
            family: self.family(),
            ..SynthOptions::default()
        }
    }

    /// The command line that writes this call's files into `out`.
    pub fn command_line(&self, out: &str) -> String {
        let family = self
            .family
            .as_deref()
            .map_or(String::new(), |f| format!(" --family {f}"));
        format!(
            "ljepa synth --out {out}{family} --tasks {} --demos {} --seed {} --min-steps {} --max-steps {}",
            self.tasks, self.demos, self.seed, self.min_steps, self.max_steps
        )
    }

    /// The task files it writes (relative to its output folder), each with its stream. A
    /// family's tasks share their demos' prefix stream too, keyed by the same seed
    /// (`family_prefix_seed`): two family calls with one seed share their first task's stream
    /// as well, so comparing the task streams finds every shared prefix.
    pub fn streams(&self) -> Vec<Stream> {
        if let Some(family) = self.family() {
            return family_tasks(family)
                .iter()
                .take(self.tasks)
                .map(|t| Stream {
                    file: format!("{}/{}_demo.hdf5", t.info.suite, t.info.task_name),
                    seed: family_task_stream_seed(self.seed, family, t),
                })
                .collect();
        }
        pick_tasks(self.tasks, self.seed)
            .iter()
            .map(|t| Stream {
                file: format!("{}/{}_demo.hdf5", t.suite, t.task_name),
                seed: task_stream_seed(self.seed, t),
            })
            .collect()
    }

    fn check(&self) -> Result<()> {
        if let Some(name) = &self.family {
            let family = SynthFamily::from_name(name).with_context(|| {
                format!("family {name:?}: not a task family synth knows (late-divergence)")
            })?;
            let known = family_tasks(family).len();
            ensure!(
                (1..=known).contains(&self.tasks) && self.demos >= 1,
                "the {name} family needs 1 to {known} tasks and at least one demo (has {} tasks, {} demos)",
                self.tasks,
                self.demos
            );
            return self.check_steps();
        }
        let known = task_table().len();
        ensure!(
            (1..=known).contains(&self.tasks) && self.demos >= 1,
            "needs 1 to {known} tasks and at least one demo (has {} tasks, {} demos)",
            self.tasks,
            self.demos
        );
        self.check_steps()
    }

    fn check_steps(&self) -> Result<()> {
        ensure!(
            self.min_steps >= 1 && self.max_steps >= self.min_steps,
            "needs 1 <= min_steps <= max_steps (has {} and {})",
            self.min_steps,
            self.max_steps
        );
        Ok(())
    }
}

/// A task file of a set and the seed of the random stream its demos are drawn from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stream {
    /// The task file, relative to the set's folder (`<suite>/<TASK>_demo.hdf5`).
    pub file: String,
    /// Seed of the file's random stream ([`task_stream_seed`]).
    pub seed: u64,
}

/// One set of demos: a whole `synth` call, written to the study folder's `<name>/`, with one role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSet {
    /// Its folder under the study folder; letters, digits, `-` and `_`.
    pub name: String,
    /// What the set is used for; a stream may serve one role only.
    pub role: Role,
    /// The `synth` call that writes the set.
    pub synth: SynthCall,
    /// Where the set's definition comes from (a weight file's record, a recipe, the study).
    pub source: String,
    /// What `synth` derives from the call, written for the reader and checked on reading.
    pub streams: Vec<Stream>,
}

impl DemoSet {
    /// A set written by the `synth` call `synth`, its streams derived from the call; `source`
    /// says where it is defined.
    pub fn new(name: &str, role: Role, synth: SynthCall, source: &str) -> Self {
        Self {
            name: name.to_string(),
            role,
            streams: synth.streams(),
            synth,
            source: source.to_string(),
        }
    }

    fn describe(&self) -> String {
        format!(
            "the {} set `{}` ({})",
            self.role.as_str(),
            self.name,
            self.synth.command_line(&self.name)
        )
    }
}

/// The demo encoder's and the demo predictor's data, the roles they played, and where that is
/// recorded. `tests/study_splits.rs` checks these against the committed weights' records and the
/// justfile, so a retrained weight file with other data fails there.
pub fn committed_demo_sets() -> Vec<DemoSet> {
    let call = |seed, tasks, demos| SynthCall {
        seed,
        tasks,
        demos,
        min_steps: 64,
        max_steps: 88,
        family: None,
    };
    vec![
        DemoSet::new(
            "encoder-train",
            Role::Encoder,
            call(0, 8, 60),
            "weights/videosaur_demo_trained.safetensors: ljepa.training.train_data (demo/train_demo_encoder.py, just demo-encoder)",
        ),
        // scored during the encoder's training, not trained on; the encoder's all the same, so
        // that nothing its development saw is tested
        DemoSet::new(
            "encoder-val",
            Role::Encoder,
            call(1, 8, 3),
            "weights/videosaur_demo_trained.safetensors: ljepa.training.val_data (demo/train_demo_encoder.py passes its --min-steps and --max-steps to both calls)",
        ),
        // the whole call: its test split scored the pretraining
        DemoSet::new(
            "predictor-pretrain",
            Role::Predictor,
            call(100, 10, 20),
            "justfile: demo-predictor (weights/predictor_demo_trained.safetensors)",
        ),
    ]
}

/// A study's own sets, beside the committed weights' ([`committed_demo_sets`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StudySplits {
    /// Task files per LIBERO-named set (fine-tuning and test): the same tasks in both.
    pub tasks: usize,
    /// Fine-tuning demos per task file.
    pub finetune_demos: usize,
    /// Demos per task of the ALOE head's training set: the late-divergence family's four tasks
    /// (docs/protocol.md §2.2), whose task shows only after the observed prefix.
    pub aloe_demos: usize,
    /// Test demos per task file (Table 1's trajectories).
    pub test_demos: usize,
    /// Demos per family task of the family's test set (Figure 3's trajectories).
    pub family_test_demos: usize,
    /// Seed of the fine-tuning set; the ALOE set takes seed + 100, the test set seed + 200 and
    /// the family's test set seed + 300. `synth` picks its named tasks by the seed modulo the
    /// 100 tasks it knows, so seeds 100 apart give the same tasks at the same positions, drawn
    /// from other streams.
    pub seed: u64,
    /// Shortest demo of every study set (steps).
    pub min_steps: usize,
    /// Longest demo of every study set (steps), inclusive.
    pub max_steps: usize,
}

impl Default for StudySplits {
    /// 10 tasks (those the demo predictor was pretrained on, from other streams): 200 fine-tuning
    /// demos and 100 test demos; the family's 4 tasks with 60 demos each for the ALOE head and
    /// 15 each for its test; seeds 200, 300, 400 and 500.
    fn default() -> Self {
        Self {
            tasks: 10,
            finetune_demos: 20,
            aloe_demos: 60,
            test_demos: 10,
            family_test_demos: 15,
            seed: 200,
            min_steps: 64,
            max_steps: 88,
        }
    }
}

/// The family the study's ALOE and family-test sets are drawn from (`synth --family`).
pub const STUDY_FAMILY: &str = "late-divergence";

fn write_set(set: &DemoSet, dir: &Path, truth: bool) -> Result<()> {
    write_dataset(dir, &set.synth.options(truth))
        .with_context(|| format!("writing {}", set.describe()))?;
    Ok(())
}

/// The split manifest of a study ([module docs](self)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitManifest {
    /// Always [`SPLITS_FORMAT`]; checked on reading.
    pub format: String,
    /// Always [`SPLITS_FORMAT_VERSION`]; checked on reading.
    pub format_version: u32,
    /// Every set of every role (`study` puts the committed weights' first); names are distinct.
    pub sets: Vec<DemoSet>,
}

impl SplitManifest {
    /// A manifest of `sets`, validated.
    pub fn new(sets: Vec<DemoSet>) -> Result<Self> {
        let m = Self {
            format: SPLITS_FORMAT.to_string(),
            format_version: SPLITS_FORMAT_VERSION,
            sets,
        };
        m.validate()?;
        Ok(m)
    }

    /// The committed demo weights' sets and a study's fine-tuning, ALOE, test and family-test
    /// sets.
    pub fn study(s: &StudySplits) -> Result<Self> {
        let call = |seed, demos| SynthCall {
            seed,
            tasks: s.tasks,
            demos,
            min_steps: s.min_steps,
            max_steps: s.max_steps,
            family: None,
        };
        let family_call = |seed, demos| SynthCall {
            tasks: SynthFamily::from_name(STUDY_FAMILY).map_or(0, |f| family_tasks(f).len()),
            family: Some(STUDY_FAMILY.to_string()),
            ..call(seed, demos)
        };
        let offset = |k: u64| {
            s.seed
                .checked_add(k)
                .with_context(|| format!("study seed {}: too large", s.seed))
        };
        let mut sets = committed_demo_sets();
        sets.extend([
            DemoSet::new(
                "finetune",
                Role::Finetune,
                call(s.seed, s.finetune_demos),
                "study: fine-tuning",
            ),
            DemoSet::new(
                "aloe",
                Role::Aloe,
                family_call(offset(100)?, s.aloe_demos),
                "study: the ALOE head's training (the late-divergence family)",
            ),
            DemoSet::new(
                "test",
                Role::Test,
                call(offset(200)?, s.test_demos),
                "study: test",
            ),
            DemoSet::new(
                "family-test",
                Role::Test,
                family_call(offset(300)?, s.family_test_demos),
                "study: the family's test (Figure 3)",
            ),
        ]);
        Self::new(sets)
    }

    /// The same sets, each cut to its first `demos` demos (at most): the same streams, so the
    /// same first demos — a quick check of a manifest on part of its data.
    pub fn first_demos(&self, demos: usize) -> Result<Self> {
        let mut m = self.clone();
        for set in &mut m.sets {
            set.synth.demos = set.synth.demos.min(demos);
        }
        m.validate()?;
        Ok(m)
    }

    /// The sets with role `role`, in manifest order.
    pub fn sets_of(&self, role: Role) -> impl Iterator<Item = &DemoSet> {
        self.sets.iter().filter(move |s| s.role == role)
    }

    /// Checks the manifest: its format; every set's name (a folder name, used once), call and
    /// derived streams; at least one test set; and that no two sets of different roles draw a
    /// task file from the same stream.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.format == SPLITS_FORMAT,
            "format is {:?}, not {SPLITS_FORMAT:?}",
            self.format
        );
        ensure!(
            self.format_version == SPLITS_FORMAT_VERSION,
            "format_version {} (this build reads {SPLITS_FORMAT_VERSION})",
            self.format_version
        );
        let mut names = std::collections::HashSet::new();
        for set in &self.sets {
            ensure!(
                !set.name.is_empty()
                    && set
                        .name
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
                "set name {:?}: a folder name of letters, digits, - and _",
                set.name
            );
            ensure!(
                names.insert(set.name.as_str()),
                "set `{}` is listed twice",
                set.name
            );
            set.synth
                .check()
                .with_context(|| format!("set `{}`", set.name))?;
            ensure!(
                set.streams == set.synth.streams(),
                "set `{}`: its streams are not those of its synth call (edited by hand?)",
                set.name
            );
        }
        ensure!(self.sets_of(Role::Test).next().is_some(), "no test set");
        // every stream, with the first set that draws from it
        let mut owner: HashMap<u64, (&DemoSet, &Stream)> = HashMap::new();
        for set in &self.sets {
            for stream in &set.streams {
                match owner.get(&stream.seed) {
                    Some((other, other_stream)) if other.role != set.role => bail!(
                        "{} and {} draw from the same synthetic stream (seed {}: {} and {}), so their demos would be the same: give one of them another seed",
                        other.describe(),
                        set.describe(),
                        stream.seed,
                        other_stream.file,
                        stream.file
                    ),
                    Some(_) => {}
                    None => {
                        owner.insert(stream.seed, (set, stream));
                    }
                }
            }
        }
        Ok(())
    }

    /// Reads and validates `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let p = path.display();
        let text = std::fs::read_to_string(path).with_context(|| format!("{p}: cannot read"))?;
        let m: Self =
            serde_json::from_str(&text).with_context(|| format!("{p}: not a split manifest"))?;
        m.validate().with_context(|| p.to_string())?;
        Ok(m)
    }

    /// Writes the manifest to `path` (atomically).
    pub fn write(&self, path: &Path) -> Result<()> {
        write_json_atomic(path, self)
    }

    /// Writes the demos of every set with one of `roles` under `root`
    /// (`<root>/<name>/<suite>/<TASK>_demo.hdf5`), with or without the ground-truth side files.
    /// A study writes its own sets; the committed weights' sets are only needed by
    /// [`find_leaks`](Self::find_leaks), which writes what is missing for the time it needs it.
    pub fn write_data(&self, root: &Path, roles: &[Role], truth: bool) -> Result<()> {
        for set in self.sets.iter().filter(|s| roles.contains(&s.role)) {
            write_set(set, &root.join(&set.name), truth)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study() -> SplitManifest {
        SplitManifest::study(&StudySplits::default()).unwrap()
    }

    #[test]
    fn the_default_study_is_disjoint_and_has_every_role() {
        let m = study();
        for role in Role::ALL {
            assert!(m.sets_of(role).next().is_some(), "{role:?}");
        }
        let test: Vec<&DemoSet> = m.sets_of(Role::Test).collect();
        assert_eq!(test[0].synth.tasks * test[0].synth.demos, 100);
        // the study's named sets have the demo predictor's tasks, from other streams (the ALOE
        // set is the family's, below)
        let predictor = &m.sets_of(Role::Predictor).next().unwrap().streams;
        for role in [Role::Finetune, Role::Test] {
            let s = &m.sets_of(role).next().unwrap().streams;
            let files = |v: &[Stream]| v.iter().map(|s| s.file.clone()).collect::<Vec<_>>();
            assert_eq!(files(s), files(predictor), "{role:?}");
            assert!(s.iter().all(|x| predictor.iter().all(|p| p.seed != x.seed)));
        }
    }

    #[test]
    fn the_demo_jobs_data_as_a_test_set_is_refused() {
        // `just demo`'s call (seed 0, 5 tasks) shares task 0's stream with the encoder's training
        let mut sets = committed_demo_sets();
        let demo_job = SynthCall {
            seed: 0,
            tasks: 5,
            demos: 14,
            min_steps: 64,
            max_steps: 88,
            family: None,
        };
        sets.push(DemoSet::new("test", Role::Test, demo_job, "just demo"));
        let e = SplitManifest::new(sets).unwrap_err().to_string();
        assert!(e.contains("the encoder set `encoder-train`"), "{e}");
        assert!(e.contains("the test set `test`"), "{e}");
        assert!(e.contains("same synthetic stream"), "{e}");
        // a study whose fine-tuning seed is the demo predictor's pretraining seed
        let s = StudySplits {
            seed: 100,
            ..StudySplits::default()
        };
        let e = SplitManifest::study(&s).unwrap_err().to_string();
        assert!(e.contains("the predictor set `predictor-pretrain`"), "{e}");
        assert!(e.contains("the finetune set `finetune`"), "{e}");
    }

    #[test]
    fn a_hand_edited_manifest_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(SPLITS_NAME);
        let m = study();
        m.write(&path).unwrap();
        assert_eq!(SplitManifest::read(&path).unwrap(), m);
        let text = std::fs::read_to_string(&path).unwrap();
        // the test set's seed moved onto the fine-tuning set's streams, its streams left alone
        let edited = text.replacen("\"seed\": 400", "\"seed\": 200", 1);
        assert_ne!(edited, text);
        std::fs::write(&path, &edited).unwrap();
        let e = format!("{:#}", SplitManifest::read(&path).unwrap_err());
        assert!(e.contains("edited by hand"), "{e}");
        assert!(e.contains(&path.display().to_string()), "{e}");
        // the streams edited too: then the stream check speaks
        let mut moved = m.clone();
        let test = moved
            .sets
            .iter_mut()
            .find(|s| s.role == Role::Test)
            .unwrap();
        test.synth.seed = 200;
        test.streams = test.synth.streams();
        moved.write(&path).unwrap();
        let e = format!("{:#}", SplitManifest::read(&path).unwrap_err());
        assert!(e.contains("same synthetic stream"), "{e}");
    }

    #[test]
    fn the_family_sets_are_the_families_tasks_and_a_shared_family_seed_is_refused() {
        let m = study();
        let aloe = m.sets_of(Role::Aloe).next().unwrap();
        let family_test = m.sets.iter().find(|s| s.name == "family-test").unwrap();
        for set in [aloe, family_test] {
            assert_eq!(set.synth.family.as_deref(), Some(STUDY_FAMILY));
            assert_eq!(set.streams.len(), 4);
            assert!(set
                .streams
                .iter()
                .all(|s| s.file.starts_with("synth_late_divergence/")));
            assert!(set
                .synth
                .command_line(&set.name)
                .contains("--family late-divergence"));
        }
        // the family's test set on the ALOE set's seed: the same prefixes, refused by stream
        let mut sets = m.sets.clone();
        let ft = sets.iter_mut().find(|s| s.name == "family-test").unwrap();
        ft.synth.seed = aloe.synth.seed;
        ft.streams = ft.synth.streams();
        let e = SplitManifest::new(sets).unwrap_err().to_string();
        assert!(
            e.contains("the aloe set `aloe`") && e.contains("same synthetic stream"),
            "{e}"
        );
        // a family of a name synth does not know, and more tasks than the family has
        let refused = |edit: &dyn Fn(&mut SynthCall)| {
            let mut bad = m.clone();
            let set = bad
                .sets
                .iter_mut()
                .find(|s| s.name == "family-test")
                .unwrap();
            edit(&mut set.synth);
            format!("{:#}", bad.validate().unwrap_err())
        };
        let e = refused(&|c| c.family = Some("early-divergence".into()));
        assert!(e.contains("early-divergence"), "{e}");
        let e = refused(&|c| c.tasks = 5);
        assert!(e.contains("1 to 4 tasks"), "{e}");
        // a manifest without `family` keys (written before families) still reads
        let old =
            serde_json::json!({"seed": 1, "tasks": 2, "demos": 3, "min_steps": 4, "max_steps": 5});
        let c: SynthCall = serde_json::from_value(old).unwrap();
        assert_eq!(c.family, None);
        assert!(!serde_json::to_string(&c).unwrap().contains("family"));
    }
}
