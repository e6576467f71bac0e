//! `ljepa study splits`: a study's split manifest (`splits.json`) and the demos of its sets, then
//! the leak check; `ljepa study check-leaks`: the leak check alone (`data::splits`,
//! docs/protocol.md §2.1); `ljepa study compare`: Table 1 across recipes and seeds (`report::study`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use libero_jepa::data::splits::{LeakReport, Role, SetWritten, SplitManifest, StudySplits};
use libero_jepa::report::study::{CompareOptions, Recipe};

#[derive(Args, Debug, Clone)]
pub struct StudyArgs {
    #[command(subcommand)]
    pub command: StudyCommand,
}

#[derive(Subcommand, Debug, Clone)]
pub enum StudyCommand {
    /// Write the split manifest and the demos of the study's sets (resumable), then check that no test demo leaks into training data
    #[command(allow_negative_numbers = true)]
    Splits(SplitsArgs),
    /// Check a split manifest's data: no test demo's frames or actions in any training set
    CheckLeaks(CheckLeaksArgs),
    /// Table 1 across recipes with seeds, and paired differences between recipes, from one `ljepa report` over every run (two-level bootstrap: seeds, then the shared trajectories)
    Compare(CompareArgs),
}

#[derive(Args, Debug, Clone)]
pub struct CompareArgs {
    /// The action-sensitivity report (`ljepa report --out DIR` wrote DIR/report.json) that scored every run on the same test trajectories
    #[arg(long)]
    pub report: PathBuf,
    /// A recipe and its runs, one per seed, by their checkpoint names in the report (a run folder's name, e.g. `v6b=v6b-s0,v6b-s1,v6b-s2`; the start is a recipe of one run); repeat for each, in table order
    #[arg(long = "recipe", value_name = "NAME=RUN[,RUN...]", value_parser = parse_recipe, required = true)]
    pub recipes: Vec<Recipe>,
    /// A pair of recipes whose Δ (GT − Zero) difference Δ(a) − Δ(b) is estimated at every horizon; repeat for several
    #[arg(long = "compare", value_name = "A:B", value_parser = parse_pair)]
    pub comparisons: Vec<(String, String)>,
    /// The horizon sweep (`ljepa sweep --out DIR` wrote DIR/sweep.json) over the same runs: adds Figure 3 across recipes, each paired against the head on ground-truth slots
    #[arg(long)]
    pub sweep: Option<PathBuf>,
    /// Bootstrap resamples of every interval
    #[arg(long, default_value_t = 2000)]
    pub resamples: usize,
    /// Seed of the resampling
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: study.json, study.md, figure1_delta_vs_horizon.png, and with --sweep figure3_task_match.png [default: print study.md only]
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub(crate) fn parse_recipe(s: &str) -> std::result::Result<Recipe, String> {
    let (name, runs) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected NAME=RUN[,RUN...]"))?;
    let runs: Vec<String> = runs.split(',').map(|r| r.trim().to_string()).collect();
    if name.trim().is_empty() || runs.iter().any(|r| r.is_empty()) {
        return Err(format!(
            "{s:?}: expected NAME=RUN[,RUN...] with no empty name or run"
        ));
    }
    Ok(Recipe {
        name: name.trim().to_string(),
        runs,
    })
}

pub(crate) fn parse_pair(s: &str) -> std::result::Result<(String, String), String> {
    match s.split_once(':') {
        Some((a, b)) if !a.trim().is_empty() && !b.trim().is_empty() => {
            Ok((a.trim().to_string(), b.trim().to_string()))
        }
        _ => Err(format!("{s:?}: expected A:B, two recipe names")),
    }
}

#[derive(Args, Debug, Clone)]
pub struct SplitsArgs {
    /// Study folder (created; its parent must exist): splits.json, and one folder per set (finetune/, aloe/, test/, family-test/: `<suite>/<TASK>_demo.hdf5`, what `ljepa extract --data` reads)
    #[arg(long)]
    pub out: PathBuf,
    /// Task files per set (the same tasks in every set)
    #[arg(long, default_value_t = StudySplits::default().tasks)]
    pub tasks: usize,
    /// Demos per task file of the fine-tuning set
    #[arg(long, default_value_t = StudySplits::default().finetune_demos)]
    pub finetune_demos: usize,
    /// Demos per task of the ALOE head's training set, drawn from the late-divergence family (its four tasks show only after the observed prefix, docs/protocol.md §2.2)
    #[arg(long, default_value_t = StudySplits::default().aloe_demos)]
    pub aloe_demos: usize,
    /// Demos per task file of the test set
    #[arg(long, default_value_t = StudySplits::default().test_demos)]
    pub test_demos: usize,
    /// Demos per family task of the family's test set (Figure 3's trajectories)
    #[arg(long, default_value_t = StudySplits::default().family_test_demos)]
    pub family_test_demos: usize,
    /// Seed of the fine-tuning set; the ALOE set takes seed + 100, the test set seed + 200, the family's test set seed + 300 (refused when a set would share a stream with another role's)
    #[arg(long, default_value_t = StudySplits::default().seed)]
    pub seed: u64,
    /// Shortest demo, in raw 20 Hz steps
    #[arg(long, default_value_t = StudySplits::default().min_steps)]
    pub min_steps: usize,
    /// Longest demo, in raw 20 Hz steps
    #[arg(long, default_value_t = StudySplits::default().max_steps)]
    pub max_steps: usize,
    /// Cut every set, the committed demo weights' included, to its first N demos per task file (the same streams, so the same first demos): a quick check of the pipeline, not a study [default: every set whole]
    #[arg(long, value_name = "N")]
    pub first_demos: Option<usize>,
    /// Also write the committed demo weights' sets (encoder-train, encoder-val, predictor-pretrain), so that later leak checks read them instead of synthesising them again [default: the leak check synthesises them into a scratch folder and removes it]
    #[arg(long)]
    pub with_committed: bool,
    /// Write only the task files: no ground-truth side file `<TASK>_demo.truth.h5` beside each
    #[arg(long)]
    pub no_truth: bool,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
}

#[derive(Args, Debug, Clone)]
pub struct CheckLeaksArgs {
    /// A study's split manifest (`ljepa study splits`); its sets are read from the folders beside it (a set whose folder is missing is synthesised into a scratch folder and removed)
    #[arg(long)]
    pub splits: PathBuf,
}

pub fn run(a: &StudyArgs) -> Result<()> {
    match &a.command {
        StudyCommand::Splits(s) => splits(s),
        StudyCommand::CheckLeaks(c) => check_leaks(c),
        StudyCommand::Compare(c) => compare(c),
    }
}

fn splits(a: &SplitsArgs) -> Result<()> {
    let study = StudySplits {
        tasks: a.tasks,
        finetune_demos: a.finetune_demos,
        aloe_demos: a.aloe_demos,
        test_demos: a.test_demos,
        family_test_demos: a.family_test_demos,
        seed: a.seed,
        min_steps: a.min_steps,
        max_steps: a.max_steps,
    };
    let known = libero_jepa::data::libero::task_table().len();
    anyhow::ensure!(
        (1..=known).contains(&a.tasks),
        "--tasks {}: must be 1 to {known} (the synthetic scene's distinct tasks)",
        a.tasks
    );
    for (flag, n) in [
        ("--finetune-demos", a.finetune_demos),
        ("--aloe-demos", a.aloe_demos),
        ("--test-demos", a.test_demos),
        ("--family-test-demos", a.family_test_demos),
        ("--min-steps", a.min_steps),
    ] {
        anyhow::ensure!(n >= 1, "{flag} must be at least 1");
    }
    anyhow::ensure!(
        a.max_steps >= a.min_steps,
        "--max-steps {} is below --min-steps {}",
        a.max_steps,
        a.min_steps
    );
    anyhow::ensure!(
        a.first_demos.is_none_or(|n| n >= 1),
        "--first-demos must be at least 1"
    );
    let mut m = SplitManifest::study(&study)
        .with_context(|| format!("the study's split manifest (--seed {})", a.seed))?;
    if let Some(n) = a.first_demos {
        m = m.first_demos(n)?;
    }
    let mut roles = vec![Role::Finetune, Role::Aloe, Role::Test];
    if a.with_committed {
        roles.extend([Role::Encoder, Role::Predictor]);
    }
    let demos: usize = m
        .sets
        .iter()
        .filter(|s| roles.contains(&s.role))
        .map(|s| s.synth.tasks * s.synth.demos)
        .sum();
    let started = Instant::now();
    let (bar, _shown) = libero_jepa::progress::bar(
        demos as u64,
        "{msg} [{bar:30}] {pos}/{len} demos, {elapsed}",
        !a.no_progress,
    );
    let (mut written, mut kept) = (0, 0);
    m.write_study(&a.out, &roles, !a.no_truth, |set, what| {
        match what {
            SetWritten::Written => written += 1,
            SetWritten::Kept => kept += 1,
        }
        bar.set_message(set.name.clone());
        bar.inc((set.synth.tasks * set.synth.demos) as u64);
    })?;
    bar.finish_and_clear();
    eprintln!(
        "study splits: {} sets ({} demos) under {}: {written} written, {kept} already there ({:.1} s); manifest {}",
        written + kept,
        demos,
        a.out.display(),
        started.elapsed().as_secs_f64(),
        a.out.join(libero_jepa::data::splits::SPLITS_NAME).display()
    );
    let report = m.find_leaks(&a.out)?;
    print_report(&m, &report);
    report.ensure_clean().with_context(|| {
        format!(
            "leak check of {}",
            a.out.join(libero_jepa::data::splits::SPLITS_NAME).display()
        )
    })
}

fn check_leaks(a: &CheckLeaksArgs) -> Result<()> {
    let m = SplitManifest::read(&a.splits)?;
    let root = study_root(&a.splits);
    let report = m.find_leaks(root)?;
    print_report(&m, &report);
    report
        .ensure_clean()
        .with_context(|| format!("leak check of {}", a.splits.display()))
}

fn compare(a: &CompareArgs) -> Result<()> {
    let out = libero_jepa::report::study::compare(&CompareOptions {
        report: a.report.clone(),
        recipes: a.recipes.clone(),
        comparisons: a.comparisons.clone(),
        sweep: a.sweep.clone(),
        resamples: a.resamples,
        seed: a.seed,
        out: a.out.clone(),
    })?;
    match &a.out {
        Some(dir) => eprintln!("study compare: wrote {}", dir.join("study.md").display()),
        None => print!("{}", out.markdown),
    }
    Ok(())
}

/// The folder a manifest's sets lie in: the manifest's own.
fn study_root(splits: &Path) -> &Path {
    splits
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

fn print_report(m: &SplitManifest, r: &LeakReport) {
    let training_sets: Vec<_> = m.sets.iter().filter(|s| s.role != Role::Test).collect();
    let files: usize = training_sets.iter().map(|s| s.streams.len()).sum();
    let demos: usize = r.training_demos.values().sum();
    let frames: usize = r.training_frames.values().sum();
    let by_role: Vec<String> = r
        .training_demos
        .iter()
        .map(|(role, n)| format!("{} {n}", role.as_str()))
        .collect();
    eprintln!(
        "leak check: {} test demos checked against {} training sets ({files} task files, {demos} demos: {}); hashed {} frames and {} action sequences; {} leak(s) found",
        r.test_demos,
        training_sets.len(),
        by_role.join(", "),
        r.test_frames + frames,
        r.test_demos + demos,
        r.leaks.len()
    );
}
