//! `ljepa robomimic`: extracted slots as an `obs/<key>` robomimic reads, in external-link
//! sidecars of the LIBERO files (see `data::robomimic`).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use libero_jepa::data::robomimic::{write_robomimic, RobomimicOptions};

#[derive(Args, Debug, Clone)]
pub struct RobomimicArgs {
    /// Output folder of `ljepa extract` (its manifest.json and slot files)
    #[arg(long)]
    pub slots: PathBuf,
    /// The LIBERO data folder the slots were extracted from, or one of its task files
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder: one sidecar per task file, at the slot file's relative path (its datasets link to the task file's)
    #[arg(long)]
    pub out: PathBuf,
    /// Observation key of the slots: `data/demo_<i>/obs/<key>`, float32 [T, N*D], one row per raw step
    #[arg(long, default_value = "slots")]
    pub key: String,
    /// Replace sidecars that exist
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: &RobomimicArgs) -> Result<()> {
    let written = write_robomimic(&RobomimicOptions {
        slots: a.slots.clone(),
        data: a.data.clone(),
        out: a.out.clone(),
        key: a.key.clone(),
        force: a.force,
    })?;
    for w in &written {
        println!(
            "{}: {} demos, {} steps, obs/{} linked to {}",
            w.path.display(),
            w.demos,
            w.steps,
            a.key,
            w.source.display()
        );
    }
    Ok(())
}
