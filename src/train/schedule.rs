//! Learning-rate schedules, as a factor of each group's base learning rate.
//!
//! `step` is the 0-based index of the optimiser step about to be taken (the number of steps
//! already done), so the lr of step `t` is what torch's scheduler reports after `t` calls of
//! `scheduler.step()`.
//!
//! * `constant`: factor 1.
//! * `cosine` (C-JEPA, docs/cjepa.md §3.4): torch's `CosineAnnealingLR(T_max = total, eta_min = 0)`
//!   in closed form, `(1 + cos(π t / T)) / 2`. torch updates the lr recursively; the two agree
//!   to rounding (the fixture test checks the torch sequence to 1e-12 of the base lr).
//! * warmup `W > 0` (either kind): the first `W` steps rise linearly, factor `(t + 1) / (W + 1)`
//!   for `t < W`, so no step has lr 0 and step `W` is the first at the full base lr. The cosine
//!   then runs over the remaining `T − W` steps: factor `(1 + cos(π (t − W) / (T − W))) / 2`.
//!   This is exactly torch's `SequentialLR([LinearLR(start_factor = 1/(W+1), total_iters = W),
//!   CosineAnnealingLR(T_max = T − W)], milestones = [W])`, which the fixture test also checks.
//! * `warmup-cosine` (SlotFormer's ALOE, docs/cjepa.md §4.6: its CosineAnnealingWarmupRestarts
//!   as a single cycle): from 1/100 of the base lr, linearly up to the base lr over the `W`
//!   warmup steps, factor `f + (1 − f) t / W` with the floor f = 0.01, then a cosine down to the
//!   floor, `f + (1 − f) (1 + cos(π (t − W) / (T − W))) / 2`. Unlike the two above, step 0 runs
//!   at the floor, as that scheduler's first step does.

use crate::error::{bail, Result};
use serde::{Deserialize, Serialize};

/// The shape of a learning-rate schedule (`--schedule`; the module docs give each formula).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScheduleKind {
    /// Factor 1 after any warm-up.
    Constant,
    /// torch's `CosineAnnealingLR` down to 0 (C-JEPA), after an optional linear warm-up.
    Cosine,
    /// SlotFormer's ALOE schedule: linear from 1/100 of the base lr over the warm-up, then a cosine
    /// back to that floor.
    WarmupCosine,
}

impl crate::util::Choice for ScheduleKind {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("constant", Self::Constant),
        ("cosine", Self::Cosine),
        ("warmup-cosine", Self::WarmupCosine),
    ];
}

/// The `warmup-cosine` schedule's lowest factor (SlotFormer's min lr = lr / 100).
pub(crate) const WARMUP_COSINE_FLOOR: f64 = 0.01;

/// A schedule over a run: the factor of the base lr at each step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Which formula.
    pub kind: ScheduleKind,
    /// Steps T of the whole run; the cosine reaches its end at T.
    pub total_steps: u64,
    /// Warm-up steps W (0: none).
    pub warmup: u64,
}

impl Schedule {
    /// Checks the run has steps and a cosine's warm-up is shorter than the run.
    pub fn new(kind: ScheduleKind, total_steps: u64, warmup: u64) -> Result<Self> {
        if total_steps == 0 {
            bail!("schedule: the number of steps must be > 0");
        }
        if kind != ScheduleKind::Constant && warmup >= total_steps {
            bail!("schedule: warmup ({warmup}) must be shorter than the run ({total_steps} steps) for a cosine schedule");
        }
        Ok(Self {
            kind,
            total_steps,
            warmup,
        })
    }

    /// The factor of the base lr at 0-based step `step`.
    pub fn factor(&self, step: u64) -> f64 {
        let w = self.warmup;
        if self.kind == ScheduleKind::WarmupCosine {
            let floor = WARMUP_COSINE_FLOOR;
            if step < w {
                return floor + (1.0 - floor) * step as f64 / w as f64;
            }
            let t = (step - w) as f64;
            let tmax = (self.total_steps - w) as f64;
            return floor + (1.0 - floor) * (1.0 + (std::f64::consts::PI * t / tmax).cos()) / 2.0;
        }
        if step < w {
            return (step + 1) as f64 / (w + 1) as f64;
        }
        match self.kind {
            ScheduleKind::Constant => 1.0,
            ScheduleKind::Cosine | ScheduleKind::WarmupCosine => {
                let t = (step - w) as f64;
                let tmax = (self.total_steps - w) as f64;
                (1.0 + (std::f64::consts::PI * t / tmax).cos()) / 2.0
            }
        }
    }

    /// The learning rate of 0-based step `step`: `base · factor(step)`.
    pub fn lr(&self, base: f64, step: u64) -> f64 {
        base * self.factor(step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_cosine_runs_from_the_floor_to_the_base_lr_and_back() {
        let s = Schedule::new(ScheduleKind::WarmupCosine, 110, 10).unwrap();
        assert_eq!(s.factor(0), 0.01);
        assert!((s.factor(5) - (0.01 + 0.99 * 0.5)).abs() < 1e-15);
        assert_eq!(s.factor(10), 1.0);
        assert!((s.factor(60) - (0.01 + 0.99 * 0.5)).abs() < 1e-12);
        assert!((s.factor(109) - 0.01).abs() < 1e-3);
        assert!(s.factor(109) > 0.01);
        assert!(Schedule::new(ScheduleKind::WarmupCosine, 10, 10).is_err());
    }

    #[test]
    fn kinds_serialise_as_their_names() {
        for (name, k) in <ScheduleKind as crate::util::Choice>::CHOICES {
            assert_eq!(serde_json::to_value(k).unwrap(), serde_json::json!(name));
        }
    }
}
