//! The option groups the `plan` commands share (`plan`, `plan score`, `plan eval`,
//! `plan closed-loop`), apart from the commands so that `plan.rs` and `plan_eval.rs` both use
//! them without depending on each other.

use anyhow::Result;
use clap::Args;

use libero_jepa::eval::windows::HistoryActions;
use libero_jepa::planning::{CemOptions, CostFrame, CostOptions, Distance};

/// The cost's options, shared by every planning command.
#[derive(Args, Debug, Clone)]
pub struct CostArgs {
    /// Keep the history's own past action tokens; the candidate's first block becomes the last history frame's token [default: the candidate's first T_h blocks overwrite the history's action tokens, as the public code]
    #[arg(long)]
    pub keep_history_actions: bool,
    /// Which frame the cost reads: the extra action-free prediction after the last block (extra, the public code) or the last appended frame (last-action)
    #[arg(long, value_parser = crate::choice::<CostFrame>(), default_value = "extra")]
    pub cost_frame: CostFrame,
    /// Distance to the goal: Hungarian-matched element-mean squared error (mse, the public code), matched 1 − cos (cosine), V-JEPA 2-AC's L1 on mean-pooled slots (l1-pooled), or its L1 on the mse matching's pairs (l1-matched)
    #[arg(long, value_parser = crate::choice::<Distance>(), default_value = "mse")]
    pub distance: Distance,
    /// Weight of the proprio term (public: 1)
    #[arg(long, default_value_t = 1.0)]
    pub proprio_weight: f64,
    /// Do not Hungarian-reorder appended frames to the window's last frame
    #[arg(long)]
    pub no_reorder: bool,
}

impl CostArgs {
    pub fn options(&self) -> CostOptions {
        CostOptions {
            history_actions: HistoryActions::keeping(self.keep_history_actions),
            cost_frame: self.cost_frame,
            distance: self.distance,
            proprio_weight: self.proprio_weight,
            reorder: !self.no_reorder,
        }
    }
}

/// How the planning commands run (speed and display only: no number depends on them).
#[derive(Args, Debug, Clone)]
pub struct ExecArgs {
    /// Candidates per predictor call (speed only)
    #[arg(long, default_value_t = 300)]
    pub batch: usize,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
}

/// CEM's options, shared by `plan`, `plan eval` and `plan closed-loop`.
#[derive(Args, Debug, Clone)]
pub struct CemArgs {
    /// Candidates per CEM iteration
    #[arg(long, default_value_t = 300)]
    pub samples: usize,
    /// CEM iterations
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    /// Elites kept per iteration (their mean and unbiased std are the next distribution)
    #[arg(long, default_value_t = 30)]
    pub elites: usize,
    /// Blocks per plan (each block is one stacked action row)
    #[arg(long, default_value_t = 5)]
    pub horizon: usize,
    /// The initial standard deviation (the public code's "var_scale", used as a std)
    #[arg(long, default_value_t = 1.0)]
    pub init_std: f64,
    /// Seed of the CEM noise
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl CemArgs {
    pub fn options(&self, width: usize) -> CemOptions {
        CemOptions {
            samples: self.samples,
            iterations: self.iterations,
            elites: self.elites,
            horizon: self.horizon,
            width,
            init_std: self.init_std,
            seed: self.seed,
        }
    }

    /// The options checked before any model is read (the width is checked later).
    pub fn check(&self) -> Result<()> {
        Ok(self.options(1).check()?)
    }
}
