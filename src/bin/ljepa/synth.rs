//! `ljepa synth`: small LIBERO-schema task files from the procedural pushing scene, each with its
//! ground-truth side file (docs/formats.md §8).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use libero_jepa::data::synth::{write_dataset, SynthFamily, SynthOptions, SynthVariant};

#[derive(Args, Debug, Clone)]
pub struct SynthArgs {
    /// Output folder (files go to `<suite>/<TASK>_demo.hdf5`, as released; the ground truth of each
    /// to `<suite>/<TASK>_demo.truth.h5` beside it)
    #[arg(long)]
    pub out: PathBuf,
    /// Number of task files
    #[arg(long, default_value_t = 4)]
    pub tasks: usize,
    /// Demos per task file (more than 10 exercises the demo_10-before-demo_2 order)
    #[arg(long, default_value_t = 12)]
    pub demos: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Shortest demo, in raw 20 Hz steps
    #[arg(long, default_value_t = 40)]
    pub min_steps: usize,
    /// Longest demo, in raw 20 Hz steps
    #[arg(long, default_value_t = 80)]
    pub max_steps: usize,
    /// Image side (default 128, or 256 for --variant openvla)
    #[arg(long)]
    pub image_size: Option<usize>,
    /// Write string attributes as fixed-length strings instead of vlen UTF-8
    #[arg(long)]
    pub fixed_strings: bool,
    /// released: the published schema; openvla: an OpenVLA no_noops re-render
    #[arg(long, value_parser = crate::choice::<SynthVariant>(), default_value = "released")]
    pub variant: SynthVariant,
    /// Write only the task files: no ground-truth side file `<TASK>_demo.truth.h5` beside each
    /// (one left there by an earlier run is removed, as it would describe the old task file)
    #[arg(long)]
    pub no_truth: bool,
    /// Write a task family instead of the LIBERO-named tasks: late-divergence, four tasks whose
    /// demos of one number share the layout and the expert's first 55 % (docs/protocol.md §2.2);
    /// --tasks then picks the first of its tasks
    #[arg(long, value_parser = crate::choice::<SynthFamily>())]
    pub family: Option<SynthFamily>,
}

pub fn run(a: &SynthArgs) -> Result<()> {
    let opts = SynthOptions {
        tasks: a.tasks,
        demos: a.demos,
        seed: a.seed,
        min_steps: a.min_steps,
        max_steps: a.max_steps,
        image_size: a.image_size,
        fixed_strings: a.fixed_strings,
        variant: a.variant,
        truth: !a.no_truth,
        family: a.family,
    };
    let files = write_dataset(&a.out, &opts)?;
    eprintln!("wrote {} task files under {}", files.len(), a.out.display());
    Ok(())
}
