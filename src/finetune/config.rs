//! The resolved settings of a fine-tuning run and the paper's named variants.
//!
//! A preset fills in every knob of its recipe; options given on the command line override it.
//! Without a preset the defaults are docs/protocol.md §4's (H-MSE, action-encoder lr 1e-3, EMA 0.996,
//! the init file's masking and FAC setting).
//!
//! | preset  | masking    | L_pred | extra term                | FAC | action lr |
//! |---------|------------|--------|---------------------------|-----|-----------|
//! | oc-jepa | k = 0      | hmse   | –                         | no  | 2e-4      |
//! | v6b     | k=3 random | hmse   | –                         | no  | 2e-4      |
//! | v6d     | k=3 random | hmse   | –                         | yes | 2e-4      |
//! | v6e     | k=3 random | hmse   | contrastive λ 0.1, m 0.5  | no  | 1e-3      |
//! | v6b-lr5 | k=3 random | hmse   | –                         | no  | 1e-3      |
//! | v6f     | k=3 random | hmse   | inverse dynamics λ 0.05   | no  | 2e-4      |
//!
//! `v6b-lr5` is not one of the paper's variants but its missing ablation: v6e changes two things
//! at once (the contrastive term and the 5× action-encoder lr), so v6b with v6e's action-encoder
//! lr and without the contrastive term tells which of the two a difference comes from.
//!
//! All: base lr 2e-4, AdamW weight decay 0.01, EMA 0.996, cosine schedule without warmup or
//! clipping (C-JEPA's CosineAnnealingLR, docs/cjepa.md §3.4), batch 64. Where the paper is loose:
//! it names the 5× action-encoder lr as one of the two changes of v6e (§5.6, "without this
//! multiplier ..."), so the baselines keep the action encoder at the base lr; its masking is
//! k = 3 of 7 slots, resampled per batch (docs/protocol.md §1.2), and OC-JEPA is the same recipe with
//! k = 0 (§5.7).

use serde::{Deserialize, Serialize};

use super::loss::{LossConfig, PredLoss};
use crate::eval::rollout::ZeroMode;
use crate::eval::windows::HistoryActions;
use crate::models::cjepa::MaskingMode;
use crate::models::ops::Precision;
use crate::train::schedule::ScheduleKind;

/// The paper's named recipes (`--preset`), plus the v6b-lr5 ablation; the table in this module's
/// docs lists what each sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// No slot masking (the paper's OC-JEPA baseline)
    OcJepa,
    /// Hungarian MSE
    V6b,
    /// Hungarian MSE with future action conditioning
    V6d,
    /// Hungarian MSE + the contrastive action loss, action encoder at 5× lr (the paper's method)
    V6e,
    /// v6b with v6e's 5× action-encoder lr and no contrastive term: the ablation that separates
    /// v6e's two changes
    V6bLr5,
    /// Hungarian MSE + inverse dynamics
    V6f,
}

impl crate::util::Choice for Preset {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("oc-jepa", Self::OcJepa),
        ("v6b", Self::V6b),
        ("v6d", Self::V6d),
        ("v6e", Self::V6e),
        ("v6b-lr5", Self::V6bLr5),
        ("v6f", Self::V6f),
    ];
}

/// Every knob that changes the numbers of a run; stored as `train_config` in the checkpoint,
/// and a resume must match it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinetuneConfig {
    /// The preset the run was resolved from; None: the defaults and the options alone.
    pub preset: Option<Preset>,
    /// The loss: prediction term and the optional contrastive and inverse-dynamics terms with their
    /// weights.
    pub loss: LossConfig,
    /// Future action conditioning: the future frames' action tokens carry encoded actions (v6d).
    pub fac: bool,
    /// Object slots masked per training forward (presets: 3 of 7; oc-jepa: 0; default: the init
    /// file's).
    pub mask_k: usize,
    /// How the masked slots are drawn: a fresh set per batch (presets) or the fixed C-JEPA set.
    pub mask_mode: MaskingMode,
    /// Learning rate of every trained weight but the action encoder's (predictor, proprio encoder,
    /// inverse-dynamics head) under AdamW (2e-4).
    pub lr: f64,
    /// Learning rate of the action encoder (no preset: 1e-3; presets: 2e-4, but v6e and v6b-lr5
    /// 1e-3, the 5× multiplier).
    pub action_lr: f64,
    /// AdamW's decoupled weight decay (0.01).
    pub weight_decay: f64,
    /// Optimiser steps of the whole run.
    pub steps: u64,
    /// Training windows per step (64).
    pub batch: usize,
    /// Seed of the run's streams: window sampling, masking and dropout.
    pub seed: u64,
    /// EMA decay; None: no EMA.
    pub ema: Option<f64>,
    /// Learning-rate schedule over the steps (cosine, as C-JEPA's CosineAnnealingLR).
    pub schedule: ScheduleKind,
    /// Linear warm-up steps before the schedule (0); must be fewer than `steps`.
    pub warmup: u64,
    /// Max global gradient norm (`--clip`); None: no clipping.
    pub clip: Option<f64>,
    /// Evaluate and checkpoint every this many steps (and at the end).
    pub eval_every: u64,
    /// Rollout length k of the evaluation's cos@k (10 frames).
    pub eval_horizon: usize,
    /// Most test windows the evaluation scores (32); fewer when the split has fewer long enough.
    pub eval_trajectories: usize,
    /// Seed of the evaluation's window choice, so every evaluation of a run scores the same
    /// windows.
    pub eval_seed: u64,
    /// Evaluate the EMA weights instead of the live ones.
    pub eval_ema: bool,
    /// Keep the checkpoint of every this many steps beside the latest (0: none). Left out of the
    /// stored settings when 0, so runs made before the option existed still resume.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub keep_every: u64,
    /// Predicted frames appended per call in the evaluation's rollouts; None: the predictor's
    /// T_p (the public code's rollout). Stored as null when so.
    #[serde(default)]
    pub eval_stride: Option<usize>,
    /// Which action tokens the evaluation's Zero condition replaces. Left out when the default
    /// (all of them, the history's too).
    #[serde(default, skip_serializing_if = "is_replace")]
    pub eval_history_actions: HistoryActions,
    /// What the evaluation's Zero condition zeroes. Left out of the stored settings when raw
    /// (the default), so runs made before the option existed still resume.
    #[serde(default, skip_serializing_if = "is_raw")]
    pub eval_zero_mode: ZeroMode,
    /// Precision of the predictor's matrix products, forward and backward (`--dtype`): f32, or
    /// bf16 products with f32 accumulation, f32 master weights and optimiser state (the
    /// evaluations too). Left out of the stored settings when f32, so runs made before the
    /// option existed still resume.
    #[serde(default, skip_serializing_if = "is_f32")]
    pub dtype: Precision,
}

fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

fn is_zero(k: &u64) -> bool {
    *k == 0
}

fn is_replace(h: &HistoryActions) -> bool {
    *h == HistoryActions::Replace
}

fn is_raw(z: &ZeroMode) -> bool {
    *z == ZeroMode::Raw
}

/// What the command line gave; `None` = take the preset's (or the default) value.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--preset`.
    pub preset: Option<Preset>,
    /// `--pred-loss`: the prediction term.
    pub pred_loss: Option<PredLoss>,
    /// `--contrastive`: weight λ of the contrastive action term.
    pub contrastive: Option<f64>,
    /// `--margin`: margin m of the contrastive term.
    pub margin: Option<f64>,
    /// `--inverse-dynamics`: weight of the inverse-dynamics term.
    pub inverse_dynamics: Option<f64>,
    /// `--inv-hidden`: hidden width of the inverse-dynamics head.
    pub inv_hidden: Option<usize>,
    /// `--fac`: turns future action conditioning on; a flag, so it never turns it off.
    pub fac: bool,
    /// `--mask`: masked object slots k.
    pub mask: Option<usize>,
    /// `--mask-mode`: fixed or random masking.
    pub mask_mode: Option<MaskingMode>,
    /// `--lr`: base learning rate.
    pub lr: Option<f64>,
    /// `--action-lr`: the action encoder's learning rate.
    pub action_lr: Option<f64>,
    /// `--weight-decay`.
    pub weight_decay: Option<f64>,
    /// `--steps`.
    pub steps: Option<u64>,
    /// `--batch`: training windows per step.
    pub batch: Option<usize>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// 0 turns the EMA off.
    pub ema: Option<f64>,
    /// `--schedule`.
    pub schedule: Option<ScheduleKind>,
    /// `--warmup`: warm-up steps.
    pub warmup: Option<u64>,
    /// `--clip`: max global gradient norm.
    pub clip: Option<f64>,
    /// `--eval-every`: steps between evaluations and checkpoints.
    pub eval_every: Option<u64>,
    /// `--eval-horizon`: rollout length k of the evaluation.
    pub eval_horizon: Option<usize>,
    /// `--eval-trajectories`: most test windows per evaluation.
    pub eval_trajectories: Option<usize>,
    /// `--eval-seed`: seed of the evaluation's window choice.
    pub eval_seed: Option<u64>,
    /// `--eval-ema`: evaluate the EMA weights.
    pub eval_ema: bool,
    /// `--eval-zero-mode`: what the evaluation's Zero condition zeroes.
    pub eval_zero_mode: Option<ZeroMode>,
    /// `--keep-every`: keep every this many steps' checkpoint.
    pub keep_every: Option<u64>,
    /// `--eval-stride`: frames appended per rollout call in the evaluation.
    pub eval_stride: Option<usize>,
    /// `--eval-keep-history-actions`: conditions replace only the non-history action tokens.
    pub eval_keep_history_actions: bool,
    /// `--dtype`: precision of the predictor's matrix products.
    pub dtype: Option<Precision>,
}

pub(crate) const BASE_LR: f64 = 2e-4;
pub(crate) const ACTION_LR: f64 = 1e-3;

impl FinetuneConfig {
    /// Resolves the run's settings: command line over preset over defaults. `init_mask` and
    /// `init_fac` are the init file's masking (k, mode) and FAC flag.
    pub fn resolve(o: &Overrides, init_mask: (usize, MaskingMode), init_fac: bool) -> Self {
        let mut c = FinetuneConfig {
            preset: o.preset,
            loss: LossConfig {
                pred_loss: PredLoss::Hmse,
                contrastive: 0.0,
                margin: 0.5,
                inverse_dynamics: 0.0,
                inv_hidden: 256,
            },
            fac: init_fac,
            mask_k: init_mask.0,
            mask_mode: init_mask.1,
            lr: BASE_LR,
            action_lr: ACTION_LR,
            weight_decay: 0.01,
            steps: 1000,
            batch: 64,
            seed: 0,
            ema: Some(0.996),
            schedule: ScheduleKind::Cosine,
            warmup: 0,
            clip: None,
            eval_every: 100,
            eval_horizon: 10,
            eval_trajectories: 32,
            eval_seed: 0,
            eval_ema: false,
            eval_zero_mode: ZeroMode::Raw,
            keep_every: 0,
            eval_stride: None,
            eval_history_actions: HistoryActions::Replace,
            dtype: Precision::F32,
        };
        if let Some(p) = o.preset {
            c.mask_k = 3;
            c.mask_mode = MaskingMode::Random;
            c.action_lr = BASE_LR;
            c.fac = false;
            match p {
                Preset::OcJepa => c.mask_k = 0,
                Preset::V6b => {}
                Preset::V6d => c.fac = true,
                Preset::V6e => {
                    c.loss.contrastive = 0.1;
                    c.loss.margin = 0.5;
                    c.action_lr = ACTION_LR;
                }
                Preset::V6bLr5 => c.action_lr = ACTION_LR,
                Preset::V6f => c.loss.inverse_dynamics = 0.05,
            }
        }
        macro_rules! take {
            ($field:expr, $opt:expr) => {
                if let Some(v) = $opt {
                    $field = v;
                }
            };
        }
        take!(c.loss.pred_loss, o.pred_loss);
        take!(c.loss.contrastive, o.contrastive);
        take!(c.loss.margin, o.margin);
        take!(c.loss.inverse_dynamics, o.inverse_dynamics);
        take!(c.loss.inv_hidden, o.inv_hidden);
        c.fac |= o.fac;
        take!(c.mask_k, o.mask);
        take!(c.mask_mode, o.mask_mode);
        take!(c.lr, o.lr);
        take!(c.action_lr, o.action_lr);
        take!(c.weight_decay, o.weight_decay);
        take!(c.steps, o.steps);
        take!(c.batch, o.batch);
        take!(c.seed, o.seed);
        if let Some(e) = o.ema {
            // 0 turns the EMA off; anything else (NaN included) is kept for check_settings
            c.ema = (e != 0.0).then_some(e);
        }
        take!(c.schedule, o.schedule);
        take!(c.warmup, o.warmup);
        if o.clip.is_some() {
            c.clip = o.clip;
        }
        take!(c.eval_every, o.eval_every);
        take!(c.eval_horizon, o.eval_horizon);
        take!(c.eval_trajectories, o.eval_trajectories);
        take!(c.eval_seed, o.eval_seed);
        take!(c.eval_zero_mode, o.eval_zero_mode);
        take!(c.keep_every, o.keep_every);
        if o.eval_stride.is_some() {
            c.eval_stride = o.eval_stride;
        }
        if o.eval_keep_history_actions {
            c.eval_history_actions = HistoryActions::Keep;
        }
        c.eval_ema |= o.eval_ema;
        take!(c.dtype, o.dtype);
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    /// The dotted paths of every leaf where `a` and `b` differ (a key present on one side only
    /// counts as a difference).
    fn differing_fields(a: &Value, b: &Value, path: &str, out: &mut Vec<String>) {
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let sub = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => differing_fields(u, v, &sub, out),
                        _ => out.push(sub),
                    }
                }
            }
            _ if a != b => out.push(path.to_string()),
            _ => {}
        }
    }

    fn resolved(preset: Preset, init_mask: (usize, MaskingMode), init_fac: bool) -> Value {
        let o = Overrides {
            preset: Some(preset),
            ..Overrides::default()
        };
        serde_json::to_value(FinetuneConfig::resolve(&o, init_mask, init_fac)).unwrap()
    }

    fn diff(a: &Value, b: &Value) -> Vec<String> {
        let mut out = vec![];
        differing_fields(a, b, "", &mut out);
        out
    }

    #[test]
    fn the_ablation_is_v6b_with_the_5x_action_encoder_lr_and_nothing_else() {
        // over init files that disagree with the presets on masking and FAC, so that a preset
        // leaving either to the init file would show up as a difference
        for (init_mask, init_fac) in [
            ((1, MaskingMode::Fixed), false),
            ((0, MaskingMode::Random), true),
        ] {
            let v6b = resolved(Preset::V6b, init_mask, init_fac);
            let ablation = resolved(Preset::V6bLr5, init_mask, init_fac);
            let v6e = resolved(Preset::V6e, init_mask, init_fac);
            // the whole stored config, every field: only the preset's name and the action lr
            assert_eq!(diff(&v6b, &ablation), ["action_lr", "preset"]);
            assert_eq!(ablation["preset"], "v6b-lr5");
            let (base, fast) = (v6b["action_lr"].as_f64(), ablation["action_lr"].as_f64());
            assert_eq!(base, Some(BASE_LR));
            assert_eq!(
                fast,
                Some(5.0 * BASE_LR),
                "5x the base lr, v6e's multiplier"
            );
            // and v6e is the ablation plus the contrastive term: its lr is the same
            assert_eq!(diff(&ablation, &v6e), ["loss.contrastive", "preset"]);
            assert_eq!(v6e["action_lr"], ablation["action_lr"]);
        }
    }

    #[test]
    fn the_field_comparison_sees_a_nested_difference() {
        let v6b = resolved(Preset::V6b, (1, MaskingMode::Fixed), false);
        let mut changed = v6b.clone();
        changed["loss"]["margin"] = Value::from(0.25);
        changed["eval_stride"] = Value::from(2);
        assert_eq!(diff(&v6b, &changed), ["eval_stride", "loss.margin"]);
        assert!(diff(&v6b, &v6b).is_empty());
    }
}
