//! Every file kind, format name and format version libero-jepa reads or writes, the metadata
//! keys of its safetensors files, and the builder of their `ljepa.*` metadata (docs/formats.md
//! describes each file).
//!
//! Format versions are `u32` throughout; the slot files store theirs as an HDF5 `i64`
//! attribute (as they always have), converted at the write.

use std::collections::HashMap;

/// `ljepa.format_version` of the safetensors container (`export/ljepa_format.py` writes the
/// same); a reader refuses a newer one.
pub const FORMAT_VERSION: u32 = 1;
/// `format_version` of the slot files and of their manifest (`ljepa extract`).
pub(crate) const SLOTS_FORMAT_VERSION: u32 = 1;
/// `version` inside `ljepa.train`, the training state of a fine-tuning checkpoint.
pub const TRAIN_META_VERSION: u32 = 1;

/// Safetensors metadata keys.
pub const KEY_KIND: &str = "ljepa.kind";
/// The container's format version (an integer as a string); a file newer than [`FORMAT_VERSION`] is
/// refused.
pub const KEY_VERSION: &str = "ljepa.format_version";
/// The model's configuration (JSON).
pub const KEY_CONFIG: &str = "ljepa.config";
/// Where a model came from (optional JSON, docs/formats.md §2).
pub const KEY_SOURCE: &str = "ljepa.source";
/// The training state of a fine-tuning checkpoint (JSON).
pub const KEY_TRAIN: &str = "ljepa.train";
/// The task-match settings of an ALOE head trained by `aloe train` (JSON: question, choices,
/// the instruction pool).
pub(crate) const KEY_TASK_MATCH: &str = "ljepa.task_match";
/// The settings hash of one demo's slot cache (`ljepa extract`'s `.partial/`).
pub(crate) const KEY_CACHE: &str = "ljepa.cache_key";

/// What a safetensors file holds (`ljepa.kind`).
pub mod kind {
    /// An exported VideoSAUR encoder (export/export_videosaur.py).
    pub const VIDEOSAUR_ENCODER: &str = "videosaur_encoder";
    /// An exported C-JEPA predictor; a fine-tuning checkpoint has this kind as well (it is
    /// readable wherever an export is).
    pub const CJEPA_PREDICTOR: &str = "cjepa_predictor";
    /// SlotFormer's ALOE transformer head (export/export_aloe.py, or trained in Rust).
    pub const ALOE_HEAD: &str = "aloe_head";
    /// `ljepa encode`'s output.
    pub const ENCODED_CLIP: &str = "encoded_clip";
    /// `ljepa predict`'s output.
    pub const PREDICTION: &str = "prediction";
    /// `ljepa rollout`'s output.
    pub const ROLLOUT: &str = "rollout";
    /// `ljepa plan score`'s output: the planning cost of given candidate sequences.
    pub const PLAN_SCORE: &str = "plan_score";
    /// `ljepa plan`'s output: a CEM plan.
    pub const PLAN: &str = "plan";
}

/// `format` attribute of a slot file (one per task file, `ljepa extract`).
pub(crate) const SLOTS_FORMAT: &str = "ljepa-slots";
/// `format` of a slot folder's manifest.
pub(crate) const MANIFEST_FORMAT: &str = "ljepa-slots-manifest";
/// The manifest's file name in a slot folder.
pub(crate) const MANIFEST_NAME: &str = "manifest.json";
/// Folder of a slot folder that holds the per-demo caches and locks of unfinished tasks.
pub(crate) const PARTIAL_DIR: &str = ".partial";
/// `format` of a study's split manifest (`data::splits`).
pub const SPLITS_FORMAT: &str = "ljepa-splits";
/// `format_version` of a split manifest; a reader refuses another.
pub const SPLITS_FORMAT_VERSION: u32 = 1;
/// The split manifest's file name in a study folder.
pub const SPLITS_NAME: &str = "splits.json";
/// `report` field of the action-sensitivity report's report.json.
pub(crate) const REPORT_ACTION_SENSITIVITY: &str = "action_sensitivity";
/// `report` field of the study's comparison of recipes, study.json (`ljepa study compare`).
pub(crate) const REPORT_STUDY_COMPARE: &str = "study_compare";
/// `report` field of the horizon sweep's sweep.json.
pub(crate) const REPORT_HORIZON_SWEEP: &str = "horizon_sweep";
/// `report` field of the offline planning evaluation's plan.json.
pub(crate) const REPORT_PLAN_OFFLINE: &str = "plan_offline";
/// `report` field of the closed-loop planning report's closed_loop.json.
pub(crate) const REPORT_PLAN_CLOSED_LOOP: &str = "plan_closed_loop";
/// `report` field of the closed-loop rows grouped into recipes, closed_loop_recipes.json (`ljepa plan recipes`).
pub(crate) const REPORT_PLAN_RECIPES: &str = "plan_closed_loop_recipes";

/// The `ljepa.kind`, `ljepa.format_version` and `ljepa.config` metadata of a file this crate
/// writes (the config as compact JSON).
pub fn metadata(kind: &str, config: &serde_json::Value) -> HashMap<String, String> {
    HashMap::from([
        (KEY_KIND.to_string(), kind.to_string()),
        (KEY_VERSION.to_string(), FORMAT_VERSION.to_string()),
        (KEY_CONFIG.to_string(), config.to_string()),
    ])
}

/// `format` attribute of the ground-truth side file `ljepa synth` writes beside each task file
/// (docs/formats.md §8), its version (stored as an HDF5 `i64`, like the slot files'), and the
/// suffix that replaces `.hdf5` in the task file's name to give the side file's.
pub(crate) const TRUTH_FORMAT: &str = "ljepa-synth-truth";
pub(crate) const TRUTH_FORMAT_VERSION: u32 = 1;
pub(crate) const TRUTH_SUFFIX: &str = ".truth.h5";
