//! libero-jepa: run and fine-tune object-centric JEPA world models (a frozen VideoSAUR slot
//! encoder over DINOv2, and a C-JEPA-style action-conditioned predictor) on candle.
//!
//! Encode a clip into slots, predict the next frames under actions, and plan toward a goal:
//!
//! ```no_run
//! # fn main() -> libero_jepa::error::Result<()> {
//! use candle_core::{Device, Tensor};
//! use libero_jepa::{plan, CemOptions, Cjepa, CostOptions, EncodeOptions, Goal, PlanCost, PlanHistory, VideoSaur};
//! let dev = Device::Cpu;
//! let enc = VideoSaur::load("weights/videosaur_demo_trained.safetensors".as_ref(), &dev)?;
//! let pred = Cjepa::load("weights/predictor_demo_trained.safetensors".as_ref(), &dev)?;
//! let s = enc.cfg.image_size;
//! let frames = Tensor::zeros((1, 4, 3, s, s), candle_core::DType::F32, &dev)?; // [B,T,3,S,S], normalised
//! let noise = libero_jepa::seeded_normal(0, &[1, enc.cfg.num_slots, enc.cfg.slot_dim], &dev)?;
//! let slots = enc.encode(&frames, &noise, EncodeOptions::default())?.slots; // [B,T,N,D]
//! let actions = Tensor::zeros((1, 4, pred.cfg.action_width()), candle_core::DType::F32, &dev)?;
//! let proprio = Tensor::zeros((1, 4, pred.cfg.proprio_dim), candle_core::DType::F32, &dev)?;
//! let next = pred.predict(&slots, Some(&actions), Some(&proprio))?; // the predicted frames' slots
//! let history = PlanHistory { slots: slots.get(0)?.narrow(0, 3, 1)?, actions: None, proprio: Some(proprio.get(0)?.narrow(0, 3, 1)?) };
//! let goal = Goal { slots: slots.get(0)?.get(0)?, proprio: Some(proprio.get(0)?.get(0)?) };
//! let cost = PlanCost::new(&pred, &history, &goal, 5, CostOptions::default())?;
//! let cem = CemOptions { samples: 300, iterations: 30, elites: 30, horizon: 5, width: pred.cfg.action_width(), init_std: 1.0, seed: 0 };
//! let p = plan(&cost, &cem, None, 300, false)?; // p.cem.mean: the plan, normalised [H × A]
//! # Ok(()) }
//! ```
//!
//! One module per concern, from the bottom up: `formats` (every file kind, format version and
//! metadata key), `error` (the library's typed error, whose variants the boundaries map to exit
//! codes and Python exceptions), `models` (built from `(cfg, vb)`, no file I/O), `io` (every exported file and
//! the models built from it, safetensors in and out, atomic writes, input hashes), `data` (LIBERO
//! and the synthetic world, extraction, slot folders), `train`, `eval` (matching, rollouts,
//! FG-ARI), `report`, `finetune`, `task_match` (the ALOE head and the horizon sweep),
//! `planning` (the C-JEPA planning cost, CEM, offline and closed-loop evaluation). The `ljepa`
//! binary (src/bin/ljepa/) owns the command line; python/ binds the same API.

// Shapes are written `[B,N,D]` throughout the documentation, which rustdoc would read as links.
#![allow(rustdoc::broken_intra_doc_links)]
// Every public item is documented (issue 38); a new one without a doc comment warns.
#![warn(missing_docs)]
// Only the kernel crate (crates/ljepa-kernels) uses `unsafe`. `deny` rather than `forbid`
// because ndarray's `s!` macro expands to an `#[allow(unsafe_code)]`, which `forbid` rejects;
// no `unsafe` is written in this crate.
#![deny(unsafe_code)]

pub mod data;
pub mod device;
pub mod error;
pub mod eval;
pub mod finetune;
pub mod formats;
pub mod io;
pub mod models;
pub mod planning;
pub mod progress;
pub mod report;
pub mod task_match;
pub mod train;
pub mod util;

// The surface most callers need, at the crate's root (as candle-nn's lib.rs re-exports its
// layers); the modules hold the rest.
pub use error::{Error, ErrorKind, Result};
pub use eval::horizons::Horizons;
pub use eval::rollout::{rollout, ActionCondition, RolloutOptions, RolloutOutput};
pub use io::LjepaFile;
pub use models::aloe::{Aloe, AloeConfig};
pub use models::cjepa::{Cjepa, CjepaConfig};
pub use models::videosaur::{EncodeOptions, EncoderOutput, VideoSaur, VideoSaurConfig};
pub use planning::{plan, CemOptions, CostOptions, Goal, Plan, PlanCost, PlanHistory};
pub use util::seeded_normal;
