//! The I/O layer: every file the toolkit reads or writes goes through here — the exported model
//! files and the models built from them, safetensors outputs and inputs, atomic
//! temporary-then-rename writes, input hashes, the HDF5 attribute helpers the dataset writers share
//! (`h5`; the LIBERO and slot-folder formats themselves are `data`'s), and the crash points of the resume tests. The
//! models (`models::*`) are built from `(cfg, vb)` and never import this module.

mod atomic;
mod crash;
pub mod exported;
pub mod h5;
mod hash;
mod models;
mod safetensors;

pub(crate) use atomic::{
    hostname, remove_dead_temps, temp_path, write_atomic, write_bytes_atomic, write_json_atomic,
};
pub(crate) use crash::{crash_point, crash_points_armed};
pub use exported::{read_header, LjepaFile, TensorEntry};
pub(crate) use hash::file_label;
pub use hash::{hex, sha256_bytes, sha256_file};
pub use safetensors::{read_input_tensors, save_safetensors};

/// Reads a JSON report and checks its `report` kind (`what` names it in messages, `writer` the
/// command that writes it), so a truncated file or another command's report is refused by name.
pub(crate) fn read_report_json(
    path: &std::path::Path,
    kind: &str,
    what: &str,
    writer: &str,
) -> crate::error::Result<serde_json::Value> {
    use crate::error::{ensure, Context};
    let p = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("{p}: cannot read"))?;
    let json: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{p}: not JSON (truncated, or not {what}?)"))?;
    ensure!(
        json["report"] == kind,
        "{p}: not {what} (`report` is {}, `{writer}` writes {kind:?})",
        json["report"]
    );
    Ok(json)
}
