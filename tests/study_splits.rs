//! The study's split manifest (`data::splits`): the committed demo weights' sets are the data
//! their records name, and on the files `synth` writes no test demo's frames or actions appear
//! in any training set — and a demo deliberately put in both roles is found.

use std::path::{Path, PathBuf};

use libero_jepa::data::splits::{
    committed_demo_sets, DemoSet, Role, SplitManifest, StudySplits, SynthCall, SPLITS_FORMAT,
    SPLITS_FORMAT_VERSION,
};
use libero_jepa::data::synth::write_dataset;
use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn committed(name: &str) -> SynthCall {
    committed_demo_sets()
        .into_iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no committed set {name}"))
        .synth
}

#[test]
fn the_committed_encoder_sets_are_what_its_weights_record() {
    let path = root().join("weights/videosaur_demo_trained.safetensors");
    let (meta, _) = libero_jepa::io::read_header(&path).unwrap();
    let training: Value = serde_json::from_str(&meta["ljepa.training"]).unwrap();
    let c = &training["config"];
    let n = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("config.{k}"));
    let (train, val) = (committed("encoder-train"), committed("encoder-val"));
    assert_eq!(
        (train.seed, train.tasks as u64, train.demos as u64),
        (n("train_seed"), n("train_tasks"), n("train_demos"))
    );
    assert_eq!(
        (val.seed, val.tasks as u64, val.demos as u64),
        (n("val_seed"), n("val_tasks"), n("val_demos"))
    );
    // demo/train_demo_encoder.py passes its one --min-steps / --max-steps to both calls
    for call in [&train, &val] {
        assert_eq!(
            (call.min_steps as u64, call.max_steps as u64),
            (n("min_steps"), n("max_steps"))
        );
    }
    // and the record's own sentence names the training call
    let sentence = training["train_data"].as_str().unwrap();
    assert!(
        sentence.starts_with(&format!(
            "ljepa synth --tasks {} --demos {} --seed {} --min-steps {} --max-steps {}",
            train.tasks, train.demos, train.seed, train.min_steps, train.max_steps
        )),
        "{sentence}"
    );
}

/// The flags of the one `synth` line of a justfile recipe.
fn recipe_synth_flags(recipe: &str) -> Vec<(String, String)> {
    let text = std::fs::read_to_string(root().join("justfile")).unwrap();
    let mut lines = text
        .lines()
        .skip_while(|l| !l.starts_with(&format!("{recipe}:")));
    lines
        .next()
        .unwrap_or_else(|| panic!("justfile: no recipe {recipe}"));
    let body: Vec<&str> = lines.take_while(|l| l.starts_with(' ')).collect();
    let synth: Vec<&&str> = body.iter().filter(|l| l.contains(" synth ")).collect();
    assert_eq!(
        synth.len(),
        1,
        "justfile: {recipe}: one synth line, found {synth:?}"
    );
    let words: Vec<&str> = synth[0].split_whitespace().collect();
    words
        .windows(2)
        .filter(|w| w[0].starts_with("--"))
        .map(|w| (w[0].to_string(), w[1].to_string()))
        .collect()
}

/// The `synth` call of a justfile recipe's one synth line.
fn recipe_synth_call(recipe: &str) -> SynthCall {
    let flags = recipe_synth_flags(recipe);
    let get = |k: &str| {
        flags
            .iter()
            .find(|(f, _)| f == k)
            .map(|(_, v)| v.parse::<u64>().unwrap())
            .unwrap_or_else(|| panic!("{recipe}'s synth has no {k}"))
    };
    SynthCall {
        seed: get("--seed"),
        tasks: get("--tasks") as usize,
        demos: get("--demos") as usize,
        min_steps: get("--min-steps") as usize,
        max_steps: get("--max-steps") as usize,
        family: None,
    }
}

#[test]
fn the_committed_predictor_set_is_what_just_demo_predictor_writes() {
    assert_eq!(
        recipe_synth_call("demo-predictor"),
        committed("predictor-pretrain")
    );
}

/// A study of three tasks with two demos per set, the family's four in its two (the committed
/// weights' sets cut to their first two demos: the same streams, so the same first demos), in
/// `dir`.
fn tiny_study(dir: &Path) -> SplitManifest {
    let s = StudySplits {
        tasks: 3,
        finetune_demos: 2,
        aloe_demos: 2,
        test_demos: 2,
        family_test_demos: 2,
        min_steps: 12,
        max_steps: 20,
        ..StudySplits::default()
    };
    let m = SplitManifest::study(&s).unwrap().first_demos(2).unwrap();
    m.write_data(dir, &[Role::Finetune, Role::Aloe, Role::Test], false)
        .unwrap();
    m
}

#[test]
fn no_test_demo_appears_in_a_training_set_and_a_planted_one_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let m = tiny_study(dir.path());
    let report = m.find_leaks(dir.path()).unwrap();
    report.ensure_clean().unwrap();
    assert_eq!(report.test_demos, 3 * 2 + 4 * 2);
    assert!(report.test_frames >= (3 * 2 + 4 * 2) * 12);
    // every training set was read: the encoder's two (8 tasks each), the predictor's (10 tasks),
    // fine-tuning's (3 tasks) and the ALOE head's (the family's 4), two demos per task file
    let demos = |r: Role| report.training_demos.get(&r).copied();
    assert_eq!(
        [Role::Encoder, Role::Predictor, Role::Finetune, Role::Aloe].map(demos),
        [Some(32), Some(20), Some(6), Some(8)]
    );
    assert!(report.training_frames[&Role::Encoder] >= 32 * 64);
    // the scratch copies of the committed sets are gone
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");

    // Plant one ALOE training demo in the family's test set: `synth` with the ALOE set's call cut
    // to one task and one demo writes that set's first task file's demo 0 (same task, same
    // position, same stream), over the family-test set's file of the same name.
    let aloe = m.sets_of(Role::Aloe).next().unwrap();
    let planted = SynthCall {
        tasks: 1,
        demos: 1,
        ..aloe.synth.clone()
    };
    let scratch = dir.path().join("planted");
    let written = write_dataset(&scratch, &planted.options(false)).unwrap();
    let file = &aloe.streams[0].file;
    assert!(written[0].ends_with(file));
    std::fs::copy(&written[0], dir.path().join("family-test").join(file)).unwrap();

    let report = m.find_leaks(dir.path()).unwrap();
    assert_eq!(
        report.test_demos,
        3 * 2 + 4 * 2 - 1,
        "the planted file holds one demo"
    );
    // the demo itself (every frame, its actions), and its prefix in the family's other three
    // tasks' demo 0: the frames before the divergence step, which the family's tasks share
    assert_eq!(report.leaks.len(), 4, "{:?}", report.leaks);
    let whole: Vec<_> = report.leaks.iter().filter(|l| l.same_actions).collect();
    assert_eq!(whole.len(), 1, "{:?}", report.leaks);
    let leak = whole[0];
    assert_eq!(
        (
            leak.role,
            leak.test.set.as_str(),
            leak.training.set.as_str(),
            leak.test.demo,
            leak.training.demo
        ),
        (Role::Aloe, "family-test", "aloe", 0, 0)
    );
    assert_eq!((&leak.test.file, &leak.training.file), (file, file));
    assert_eq!(leak.shared_frames, leak.frames, "every frame of the demo");
    for prefix in report.leaks.iter().filter(|l| !l.same_actions) {
        assert_ne!(&prefix.training.file, file);
        assert_eq!(prefix.training.demo, 0);
        assert!(
            prefix.shared_frames > 0 && prefix.shared_frames < prefix.frames,
            "{prefix:?}"
        );
    }
    let e = report.ensure_clean().unwrap_err().to_string();
    assert!(
        e.contains(&format!(
            "family-test/{file} demo_0 is in the aloe set as aloe/{file} demo_0"
        )),
        "{e}"
    );
}

#[test]
fn the_demo_jobs_test_file_is_found_in_the_encoders_training_data() {
    // the leak issue 37 reports, found on the files: `just demo`'s call (seed 0, 5 tasks) as a
    // test set beside the demo encoder's training set. A manifest refuses the pair (same stream);
    // the leak check reads files, not the manifest's promise, so it runs on the pair all the same.
    let dir = tempfile::tempdir().unwrap();
    let demo_job = SynthCall {
        seed: 0,
        tasks: 5,
        demos: 2,
        min_steps: 64,
        max_steps: 88,
        family: None,
    };
    let encoder = SynthCall {
        demos: 2,
        ..committed("encoder-train")
    };
    let pair = SplitManifest {
        format: SPLITS_FORMAT.to_string(),
        format_version: SPLITS_FORMAT_VERSION,
        sets: vec![
            DemoSet::new("test", Role::Test, demo_job, "just demo"),
            DemoSet::new(
                "encoder",
                Role::Encoder,
                encoder,
                "the demo encoder's record",
            ),
        ],
    };
    let e = pair.validate().unwrap_err().to_string();
    assert!(e.contains("same synthetic stream"), "{e}");
    pair.write_data(dir.path(), &[Role::Test], false).unwrap();
    let report = pair.find_leaks(dir.path()).unwrap();
    // task 0 sits first in both calls: its two demos are the encoder's first two, nothing else
    let first = &pair.sets[0].streams[0].file;
    let leaked: Vec<(&str, usize, usize, bool)> = report
        .leaks
        .iter()
        .map(|l| {
            (
                l.test.file.as_str(),
                l.test.demo,
                l.training.demo,
                l.same_actions,
            )
        })
        .collect();
    assert_eq!(
        leaked,
        [(first.as_str(), 0, 0, true), (first.as_str(), 1, 1, true)]
    );
    assert!(report.leaks.iter().all(|l| l.shared_frames == l.frames));
}

/// The default study's manifest on all of its data: the committed weights' sets at full size
/// (704 demos, written to scratch one set at a time, 3.4 GB at most) and the study's 600 demos
/// (200 fine-tuning, 240 of the family for the ALOE head, 100 test, 60 family test).
/// `cargo test --release --test study_splits -- --ignored` (106 s on the 2-core host before the
/// family sets).
#[test]
#[ignore]
fn the_default_study_is_clean_at_full_size() {
    let dir = tempfile::tempdir().unwrap();
    let m = SplitManifest::study(&StudySplits::default()).unwrap();
    m.write_data(dir.path(), &[Role::Finetune, Role::Aloe, Role::Test], false)
        .unwrap();
    let report = m.find_leaks(dir.path()).unwrap();
    eprintln!(
        "test: {} demos, {} frames; training demos {:?}, frames {:?}",
        report.test_demos, report.test_frames, report.training_demos, report.training_frames
    );
    report.ensure_clean().unwrap();
    assert_eq!(report.test_demos, 100 + 4 * 15);
    let demos = |r: Role| report.training_demos.get(&r).copied();
    assert_eq!(
        [Role::Encoder, Role::Predictor, Role::Finetune, Role::Aloe].map(demos),
        [Some(8 * 60 + 8 * 3), Some(10 * 20), Some(200), Some(4 * 60)]
    );
}

#[test]
fn just_demo_draws_no_stream_of_the_committed_weights_and_shares_no_frame_with_them() {
    // `just demo` trains its fine-tuning runs and head on its own folder's training split and
    // evaluates on its test split: the folder as a whole must be new to the committed weights
    let demo_job = recipe_synth_call("demo");
    let mut sets = committed_demo_sets();
    let tasks = demo_job.tasks;
    sets.push(DemoSet::new("demo", Role::Test, demo_job, "justfile: demo"));
    let m = SplitManifest {
        format: SPLITS_FORMAT.to_string(),
        format_version: SPLITS_FORMAT_VERSION,
        sets,
    };
    m.validate()
        .unwrap_or_else(|e| panic!("just demo's synth call shares a stream: {e}"));
    // and on the files, its first two demos per task file against the weights' first two
    let cut = m.first_demos(2).unwrap();
    let dir = tempfile::tempdir().unwrap();
    cut.write_data(dir.path(), &[Role::Test], false).unwrap();
    let report = cut.find_leaks(dir.path()).unwrap();
    report.ensure_clean().unwrap();
    assert_eq!(report.test_demos, tasks * 2);
}
