//! `ljepa inspect FILE`: kind, configuration and tensor table of any file the toolkit writes.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use libero_jepa::formats::{KEY_CONFIG, KEY_KIND, KEY_SOURCE, KEY_VERSION};
use libero_jepa::io::read_header;

#[derive(Args, Debug, Clone)]
pub struct InspectArgs {
    /// A file written by export/ or by ljepa
    pub file: PathBuf,
}

pub fn report(args: &InspectArgs) -> Result<String> {
    let p = args.file.display();
    let (meta, table) = read_header(&args.file)?;
    let Some(kind) = meta.get(KEY_KIND) else {
        bail!("{p}: not a libero-jepa file (its safetensors metadata has no `{KEY_KIND}`); export checkpoints with export/");
    };
    let mut s = format!(
        "file: {p}\nkind: {kind}\nformat version: {}\n",
        meta.get(KEY_VERSION).map(String::as_str).unwrap_or("?")
    );
    if let Some(src) = meta.get(KEY_SOURCE) {
        s += &format!("source: {src}\n");
    }
    match meta
        .get(KEY_CONFIG)
        .map(|c| serde_json::from_str::<serde_json::Value>(c))
    {
        Some(Ok(cfg)) => s += &format!("config:\n{}\n", serde_json::to_string_pretty(&cfg)?),
        Some(Err(e)) => bail!("{p}: `{KEY_CONFIG}` is not valid JSON ({e})"),
        None => bail!("{p}: no `{KEY_CONFIG}` in its metadata"),
    }
    let total: usize = table
        .values()
        .map(|e| e.shape.iter().product::<usize>())
        .sum();
    s += &format!("tensors: {} ({} values)\n", table.len(), total);
    let width = table.keys().map(|k| k.len()).max().unwrap_or(0);
    for (name, e) in &table {
        s += &format!("  {name:width$}  {:4}  {:?}\n", e.dtype, e.shape);
    }
    Ok(s)
}

pub fn run(args: &InspectArgs) -> Result<()> {
    print!("{}", report(args)?);
    Ok(())
}
