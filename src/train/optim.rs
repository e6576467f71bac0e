//! AdamW with parameter groups and a state that can be saved, plus gradient-norm clipping.
//!
//! candle's `AdamW` has one learning rate, no groups and private moments (docs/candle.md §2), so a
//! checkpointed run could not resume exactly. This one follows `torch.optim.AdamW`
//! (`foreach=False`, `amsgrad=False`, `maximize=False`) operation by operation:
//!
//! ```text
//! step += 1                                  (per parameter, only when it has a gradient)
//! p    *= 1 - lr * weight_decay              (decoupled decay, before the Adam step)
//! m     = m + (1 - beta1) * (g - m)          (torch's `exp_avg.lerp_(g, 1 - beta1)`)
//! v     = beta2 * v + (1 - beta2) * g * g
//! denom = sqrt(v) / sqrt(1 - beta2^step) + eps
//! p    -= lr / (1 - beta1^step) * m / denom
//! ```
//!
//! Bias corrections and step sizes are computed in f64 (torch does them with Python floats);
//! the tensor arithmetic runs in the parameters' dtype. Parameters without a gradient in the
//! `GradStore` are skipped entirely (no decay, no step count), as torch skips `p.grad is None`.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use crate::error::{bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

/// The settings of one parameter group (torch's `param_groups[i]` without the tensors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamGroup {
    /// Names the group in checkpoints (`optim.<group>.<param>.exp_avg`) and in the metrics.
    pub name: String,
    /// Learning rate; a schedule overwrites it before every step (`AdamW::set_lr`).
    pub lr: f64,
    /// Decoupled weight decay: `p *= 1 − lr·wd` before the Adam step (torch's AdamW).
    pub weight_decay: f64,
    /// Adam's β1, β2: decay of the first and second moment averages (0.9, 0.999).
    pub betas: (f64, f64),
    /// ε added to the bias-corrected √v in the update's denominator (1e-8).
    pub eps: f64,
    /// The parameter names (keys of the `vars` map given to [`AdamW::new`]).
    pub params: Vec<String>,
}

impl ParamGroup {
    /// A group with docs/protocol.md §4's AdamW settings (β 0.9/0.999, ε 1e-8, weight decay 0.01).
    pub fn new(name: &str, lr: f64, params: Vec<String>) -> Self {
        Self {
            name: name.to_string(),
            lr,
            weight_decay: 0.01,
            betas: (0.9, 0.999),
            eps: 1e-8,
            params,
        }
    }

    /// The same group with weight decay `wd`.
    pub fn with_weight_decay(mut self, wd: f64) -> Self {
        self.weight_decay = wd;
        self
    }

    /// The same group with betas (`b1`, `b2`).
    pub fn with_betas(mut self, b1: f64, b2: f64) -> Self {
        self.betas = (b1, b2);
        self
    }

    /// The same group with ε `eps`.
    pub fn with_eps(mut self, eps: f64) -> Self {
        self.eps = eps;
        self
    }

    fn validate(&self) -> Result<()> {
        let n = &self.name;
        if n.is_empty() || n.contains('.') {
            bail!("parameter group name `{n}` must be non-empty and without dots (it is part of checkpoint tensor names)");
        }
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            bail!(
                "group `{n}`: learning rate {} must be finite and >= 0",
                self.lr
            );
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            bail!(
                "group `{n}`: weight decay {} must be finite and >= 0",
                self.weight_decay
            );
        }
        let (b1, b2) = self.betas;
        if !((0.0..1.0).contains(&b1) && (0.0..1.0).contains(&b2)) {
            bail!("group `{n}`: betas ({b1}, {b2}) must lie in [0, 1)");
        }
        if !(self.eps.is_finite() && self.eps >= 0.0) {
            bail!("group `{n}`: eps {} must be finite and >= 0", self.eps);
        }
        if self.params.is_empty() {
            bail!("group `{n}` has no parameters");
        }
        Ok(())
    }
}

/// The per-parameter Adam state (torch's `optimizer.state[p]`).
#[derive(Debug, Clone)]
pub struct ParamState {
    /// Steps this parameter has taken (for the bias corrections).
    pub step: u64,
    /// First moment m, the gradients' running average, shaped as the parameter.
    pub exp_avg: Tensor,
    /// Second moment v, the squared gradients' running average, shaped as the parameter.
    pub exp_avg_sq: Tensor,
}

/// What of the optimiser's state is not a tensor: group settings and per-parameter step counts.
/// It travels as JSON in the checkpoint's `ljepa.train` metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimMeta {
    /// Every group's settings, lr included.
    pub groups: Vec<ParamGroup>,
    /// Step count of every parameter that has state (a parameter never stepped has none).
    pub steps: BTreeMap<String, u64>,
}

/// The checkpoint tensor names of a parameter's moments.
pub(crate) fn moment_names(group: &str, param: &str) -> (String, String) {
    (
        format!("optim.{group}.{param}.exp_avg"),
        format!("optim.{group}.{param}.exp_avg_sq"),
    )
}

/// torch's AdamW over named candle `Var`s in parameter groups, with state that a checkpoint saves
/// and a resume restores.
pub struct AdamW {
    groups: Vec<ParamGroup>,
    /// `vars[g][i]` is the Var of `groups[g].params[i]`.
    vars: Vec<Vec<Var>>,
    state: HashMap<String, ParamState>,
}

impl AdamW {
    /// Builds the optimiser over `vars` (name → Var). Every group parameter must be in `vars`,
    /// and no parameter may belong to two groups. Vars left out of every group are frozen.
    pub fn new(groups: Vec<ParamGroup>, vars: &BTreeMap<String, Var>) -> Result<Self> {
        let mut seen_groups = BTreeSet::new();
        let mut seen_params = BTreeMap::new();
        let mut group_vars = Vec::with_capacity(groups.len());
        for g in &groups {
            g.validate()?;
            if !seen_groups.insert(g.name.clone()) {
                bail!("parameter group `{}` is defined twice", g.name);
            }
            let mut vs = Vec::with_capacity(g.params.len());
            for p in &g.params {
                if let Some(other) = seen_params.insert(p.clone(), g.name.clone()) {
                    bail!("parameter `{p}` is in groups `{other}` and `{}`", g.name);
                }
                let v = vars
                    .get(p)
                    .with_context(|| format!("group `{}`: no parameter named `{p}`", g.name))?;
                vs.push(v.clone());
            }
            group_vars.push(vs);
        }
        Ok(Self {
            groups,
            vars: group_vars,
            state: HashMap::new(),
        })
    }

    /// The parameter groups, in the order given.
    pub fn groups(&self) -> &[ParamGroup] {
        &self.groups
    }

    /// The current learning rate of `group`; None for an unknown name.
    pub fn lr(&self, group: &str) -> Option<f64> {
        self.groups.iter().find(|g| g.name == group).map(|g| g.lr)
    }

    /// Sets a group's learning rate (a schedule calls this before every step).
    pub fn set_lr(&mut self, group: &str, lr: f64) -> Result<()> {
        if !(lr.is_finite() && lr >= 0.0) {
            bail!("group `{group}`: learning rate {lr} must be finite and >= 0");
        }
        let g = self
            .groups
            .iter_mut()
            .find(|g| g.name == group)
            .with_context(|| format!("no parameter group named `{group}`"))?;
        g.lr = lr;
        Ok(())
    }

    /// All optimised Vars, group by group.
    pub fn vars(&self) -> impl Iterator<Item = &Var> {
        self.vars.iter().flatten()
    }

    /// The Adam state of parameter `name`; None before its first step.
    pub fn param_state(&self, name: &str) -> Option<&ParamState> {
        self.state.get(name)
    }

    /// One AdamW step with the gradients in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        for (g, vars) in self.groups.iter().zip(&self.vars) {
            let (b1, b2) = g.betas;
            for (name, var) in g.params.iter().zip(vars) {
                let Some(grad) = grads.get(var.as_tensor()) else {
                    continue;
                };
                let grad = grad.detach();
                let p = var.as_detached_tensor();
                let st = match self.state.remove(name) {
                    Some(s) => s,
                    None => ParamState {
                        step: 0,
                        exp_avg: p.zeros_like()?,
                        exp_avg_sq: p.zeros_like()?,
                    },
                };
                let step = st.step + 1;
                let p = if g.weight_decay != 0.0 {
                    p.affine(1.0 - g.lr * g.weight_decay, 0.0)?
                } else {
                    p
                };
                let m = (&st.exp_avg + (&grad - &st.exp_avg)?.affine(1.0 - b1, 0.0)?)?;
                let v = (st.exp_avg_sq.affine(b2, 0.0)? + grad.sqr()?.affine(1.0 - b2, 0.0)?)?;
                // `powf`, not `powi`: Python's `beta ** step` is C `pow`, and powi may round differently.
                let bc1 = 1.0 - b1.powf(step as f64);
                let bc2_sqrt = (1.0 - b2.powf(step as f64)).sqrt();
                let step_size = g.lr / bc1;
                let denom = v.sqrt()?.affine(1.0 / bc2_sqrt, g.eps)?;
                let p = (p - (&m / &denom)?.affine(step_size, 0.0)?)?;
                var.set(&p)
                    .with_context(|| format!("AdamW: cannot update `{name}`"))?;
                self.state.insert(
                    name.clone(),
                    ParamState {
                        step,
                        exp_avg: m,
                        exp_avg_sq: v,
                    },
                );
            }
        }
        Ok(())
    }

    /// Global L2 norm of the gradients of this optimiser's parameters (see [`grad_norm`]).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        grad_norm(self.vars(), grads)
    }

    /// `clip_grad_norm_` over this optimiser's parameters; returns the norm before clipping.
    pub fn clip_grad_norm(&self, grads: &mut GradStore, max_norm: f64) -> Result<f64> {
        let vars: Vec<Var> = self.vars().cloned().collect();
        clip_grad_norm(vars.iter(), grads, max_norm)
    }

    /// The state as named tensors (`optim.<group>.<param>.exp_avg(_sq)`) plus the JSON part.
    pub fn export_state(&self) -> (Vec<(String, Tensor)>, OptimMeta) {
        let mut tensors = Vec::new();
        let mut steps = BTreeMap::new();
        for g in &self.groups {
            for p in &g.params {
                if let Some(st) = self.state.get(p) {
                    let (a, b) = moment_names(&g.name, p);
                    tensors.push((a, st.exp_avg.clone()));
                    tensors.push((b, st.exp_avg_sq.clone()));
                    steps.insert(p.clone(), st.step);
                }
            }
        }
        (
            tensors,
            OptimMeta {
                groups: self.groups.clone(),
                steps,
            },
        )
    }

    /// Restores a state written by [`export_state`](Self::export_state). `origin` (the file)
    /// names the source in errors. The groups must hold the same parameters; their settings
    /// (lr, weight decay, betas, eps) are taken from the saved state, as torch's
    /// `load_state_dict` does.
    pub fn import_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        meta: &OptimMeta,
        origin: &str,
    ) -> Result<()> {
        let names = |gs: &[ParamGroup]| -> Vec<(String, Vec<String>)> {
            gs.iter()
                .map(|g| (g.name.clone(), g.params.clone()))
                .collect()
        };
        if names(&meta.groups) != names(&self.groups) {
            bail!(
                "{origin}: the optimiser groups differ from this run's: saved {:?}, here {:?}",
                names(&meta.groups),
                names(&self.groups)
            );
        }
        for g in &meta.groups {
            g.validate()
                .with_context(|| format!("{origin}: bad optimiser group"))?;
        }
        let mut state = HashMap::new();
        for (g, vars) in meta.groups.iter().zip(&self.vars) {
            for (p, var) in g.params.iter().zip(vars) {
                let (an, bn) = moment_names(&g.name, p);
                let Some(&step) = meta.steps.get(p) else {
                    if tensors.contains_key(&an) || tensors.contains_key(&bn) {
                        bail!("{origin}: tensor `{an}` is present but `{p}` has no step count");
                    }
                    continue;
                };
                if step == 0 {
                    bail!("{origin}: `{p}` has optimiser state with step count 0");
                }
                let get = |n: &str| -> Result<Tensor> {
                    let t = tensors
                        .get(n)
                        .with_context(|| format!("{origin}: tensor `{n}` is missing"))?;
                    if t.dims() != var.dims() {
                        bail!(
                            "{origin}: tensor `{n}` has shape {:?}, but parameter `{p}` has {:?}",
                            t.dims(),
                            var.dims()
                        );
                    }
                    Ok(t.to_dtype(var.dtype())?.to_device(var.device())?)
                };
                state.insert(
                    p.clone(),
                    ParamState {
                        step,
                        exp_avg: get(&an)?,
                        exp_avg_sq: get(&bn)?,
                    },
                );
            }
        }
        let known: BTreeSet<&String> = self.groups.iter().flat_map(|g| &g.params).collect();
        if let Some(extra) = meta.steps.keys().find(|k| !known.contains(k)) {
            bail!("{origin}: optimiser state for `{extra}`, which is in no group");
        }
        self.groups = meta.groups.clone();
        self.state = state;
        Ok(())
    }
}

/// Global L2 norm over the gradients of `vars` that have one: sqrt(Σ_p ‖g_p‖²), like
/// `torch.nn.utils.clip_grad_norm_` (norm of the per-parameter norms). Each ‖g_p‖ is reduced
/// in f32 on the tensor's device; the combination is in f64.
pub fn grad_norm<'a>(vars: impl IntoIterator<Item = &'a Var>, grads: &GradStore) -> Result<f64> {
    let mut total = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            let n = g
                .to_dtype(DType::F32)?
                .sqr()?
                .sum_all()?
                .sqrt()?
                .to_scalar::<f32>()? as f64;
            total += n * n;
        }
    }
    Ok(total.sqrt())
}

/// `torch.nn.utils.clip_grad_norm_(params, max_norm)`: when the global norm exceeds
/// `max_norm`, every gradient is scaled by `max_norm / (norm + 1e-6)`. Returns the norm
/// before clipping (what torch returns and what the metrics log).
pub fn clip_grad_norm<'a>(
    vars: impl IntoIterator<Item = &'a Var>,
    grads: &mut GradStore,
    max_norm: f64,
) -> Result<f64> {
    if !(max_norm.is_finite() && max_norm > 0.0) {
        bail!("gradient clipping: max norm {max_norm} must be finite and > 0");
    }
    let vars: Vec<&Var> = vars.into_iter().collect();
    let total = grad_norm(vars.iter().copied(), grads)?;
    if !total.is_finite() {
        bail!("gradient clipping: the gradient norm is {total} (a NaN or infinite gradient)");
    }
    // torch multiplies by min(coef, 1); multiplying by exactly 1 changes nothing, so skip it.
    let coef = max_norm / (total + 1e-6);
    if coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = g.affine(coef, 0.0)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(total)
}
