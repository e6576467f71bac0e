//! The fine-tuning objective of docs/protocol.md §4 (the paper's §2.2, §2.3, §5.6, §5.7) on top of the
//! predictor's differentiable training forward.
//!
//! For a batch of windows of T = T_h + T_p frames (object slots [B,T,N,D], normalised stacked
//! actions [B,T,A], normalised proprio [B,T,P]) the tokens of all T frames are built once; the
//! history [:, :T_h] goes through `Predictor::forward` with the batch's masked slots, and:
//!
//! * `L_pred` (future object slots, all T_p frames, against the (L2-normalised) ground-truth
//!   slots, detached): `hmse` matches each (sample, frame) with the Hungarian algorithm on
//!   Σ_d (pred − tgt)² of detached tensors, then Σ_d over the matched pairs, mean over
//!   B·T_p·N (docs/cjepa.md §3.2: a per-slot squared L2, D × the element mean); `mse` is the
//!   element mean without matching (C-JEPA's default).
//! * `L_hist`: element-mean MSE of the masked object slots at every history frame (t = 0
//!   included, where they are visible, as the public code does: docs/cjepa.md §3.1) against the
//!   detached input slots; weight 1; dropped when nothing is masked.
//! * `L_proprio` (layouts with a proprio token): element-mean MSE of the predicted future proprio
//!   tokens against the proprio encoder applied to the ground-truth future proprio, detached
//!   (docs/cjepa.md §3.1 step 4; here over all T_p future frames); weight 1.
//! * `L_contrast` (weight λ_c, margin m): a second forward with the whole action sequence
//!   (history and, with FAC, future action tokens) taken from another sample of the batch by a
//!   derangement; z̄ = mean over object slots at the first predicted frame;
//!   mean over the batch of max(0, m − ‖z̄(a) − z̄(a′)‖₂). The norm is √(Σ² + 1e-12) so that
//!   its gradient stays finite when two predictions coincide (as at initialisation with an
//!   action-blind predictor).
//! * `L_inv` (weight λ_i): a 2-layer MLP g([z̄_t, z̄ᵖʳᵉᵈ_{t+1} − z̄_t]) → â (Linear 2D→H, erf
//!   GELU, Linear H→A) on the one transition the predictor makes from the history, t = T_h − 1
//!   (z̄_t from the input slots, detached: the paper's "history slots detached") to the first
//!   predicted frame; â is compared with the normalised stacked action of frame T_h − 1 (the
//!   action token that leads into the first predicted frame) by the element-mean MSE.
//!
//! Total = L_pred + L_hist + L_proprio + λ_c L_contrast + λ_i L_inv. The future action tokens are
//! never supervised (docs/cjepa.md §3.1).

use std::collections::HashMap;

use crate::error::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::eval::hungarian::{match_slots, permute_slots, SlotCost};
use crate::models::cjepa::{gelu, Cjepa, DropoutSource};
use crate::models::ops::fixed_shape;

/// Tensor-name prefix of the inverse-dynamics head inside a checkpoint (ignored by the predictor
/// loaders; `export/import_finetuned.py` writes it to its own file).
pub(crate) const INV_PREFIX: &str = "inverse_dynamics";

/// How the prediction term compares predicted and target object slots (`--pred-loss`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PredLoss {
    /// Hungarian-matched, Σ_d, mean over slots and future frames.
    Hmse,
    /// Element-mean MSE, slots compared by index.
    Mse,
}

impl crate::util::Choice for PredLoss {
    const CHOICES: &'static [(&'static str, Self)] = &[("hmse", Self::Hmse), ("mse", Self::Mse)];
}

/// The weights and settings of the loss terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    /// How the prediction term compares slots (H-MSE by default).
    pub pred_loss: PredLoss,
    /// λ_c (0: off).
    pub contrastive: f64,
    /// Margin m of the contrastive hinge: predictions under the true and the deranged actions are
    /// pushed at least this far apart (0.5).
    pub margin: f64,
    /// λ_i (0: off).
    pub inverse_dynamics: f64,
    /// Hidden width H of the inverse-dynamics MLP.
    pub inv_hidden: usize,
}

/// One batch of training windows, in the model's dtype.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Raw object slots [B,T,N,D] (the model L2-normalises them when configured).
    pub slots: Tensor,
    /// Normalised stacked actions [B,T,A] (row g: the action token of frame g).
    pub actions: Option<Tensor>,
    /// Normalised proprio [B,T,P].
    pub proprio: Option<Tensor>,
}

/// The inverse-dynamics head g, named as `nn.Sequential(Linear, GELU, Linear)`:
/// `inverse_dynamics.0.*`, `inverse_dynamics.2.*`.
#[derive(Debug, Clone)]
pub struct InverseDynamics {
    fc1: Linear,
    fc2: Linear,
}

impl InverseDynamics {
    /// The head under `vb` at `inverse_dynamics.*`: Linear 2·dim → hidden, GELU, Linear hidden →
    /// action.
    pub fn new(vb: &VarBuilder, dim: usize, hidden: usize, action: usize) -> Result<Self> {
        let vb = vb.pp(INV_PREFIX);
        Ok(Self {
            fc1: crate::models::layers::linear(&vb.pp("0"), 2 * dim, hidden, true)?,
            fc2: crate::models::layers::linear(&vb.pp("2"), hidden, action, true)?,
        })
    }

    /// Tensor names and shapes of the head.
    pub fn shapes(dim: usize, hidden: usize, action: usize) -> Vec<(String, Vec<usize>)> {
        vec![
            (format!("{INV_PREFIX}.0.weight"), vec![hidden, 2 * dim]),
            (format!("{INV_PREFIX}.0.bias"), vec![hidden]),
            (format!("{INV_PREFIX}.2.weight"), vec![action, hidden]),
            (format!("{INV_PREFIX}.2.bias"), vec![action]),
        ]
    }

    /// A fresh head: weights N(0, 1/fan_in) from `seed`, biases 0 (the init is part of the
    /// run's randomness, so it comes from the run seed, not from candle's unseedable RNG).
    pub fn init_tensors(
        seed: u64,
        dim: usize,
        hidden: usize,
        action: usize,
        device: &Device,
    ) -> Result<Vec<(String, Tensor)>> {
        let mut out = vec![];
        for (i, (name, shape)) in Self::shapes(dim, hidden, action).into_iter().enumerate() {
            let t = if shape.len() == 2 {
                let s = crate::util::seeded_normal(
                    seed ^ 0x1a7d_0000_0000_0000 ^ i as u64,
                    &shape,
                    device,
                )?;
                (s * (1.0 / shape[1] as f64).sqrt())?
            } else {
                Tensor::zeros(shape.as_slice(), DType::F32, device)?
            };
            out.push((name, t));
        }
        Ok(out)
    }

    /// Predicts the action between two states: g([z_t, z_next − z_t]), inputs [...,dim] each,
    /// output [...,action].
    pub fn forward(&self, z_t: &Tensor, z_next: &Tensor) -> Result<Tensor> {
        let x = Tensor::cat(&[z_t, &(z_next - z_t)?], D::Minus1)?;
        let h = gelu(&fixed_shape::linear(&x, &self.fc1)?)?;
        Ok(fixed_shape::linear(&h, &self.fc2)?)
    }
}

/// The model being fine-tuned: predictor + encoders, and the inverse-dynamics head when used.
pub struct FinetuneModel {
    /// The predictor with its action and proprio encoders.
    pub model: Cjepa,
    /// The inverse-dynamics head; None when its weight is 0.
    pub inv: Option<InverseDynamics>,
    /// The loss terms' weights and settings.
    pub loss: LossConfig,
}

/// The random choices of one step, drawn by the caller (the trainer's RNG, or a fixture).
pub struct Draws<'a> {
    /// Masked object slots (the same for the whole batch).
    pub masked: Vec<usize>,
    /// The contrastive negative: sample b takes the actions of sample `perm[b]`.
    pub perm: Option<Vec<usize>>,
    /// Dropout keep masks (None: eval numerics).
    pub dropout: Option<&'a mut dyn DropoutSource>,
}

/// The loss terms (scalars in the model's dtype) and their weighted sum.
pub struct Losses {
    /// The weighted sum of the terms that are on: what the step backpropagates.
    pub total: Tensor,
    /// Unweighted terms by name: pred, hist, proprio, contrast, inv (those that are on).
    pub terms: Vec<(String, Tensor)>,
    /// With the contrastive loss: the fraction of samples whose hinge is active (their
    /// predictions under the true and the deranged actions are closer than the margin). At 0
    /// the term passes no gradient: the margin is met without the actions having to matter.
    pub hinge_active: Option<f64>,
}

impl FinetuneModel {
    /// Wraps `model` for fine-tuning with `loss`; the inverse-dynamics head (when its weight is on)
    /// is loaded from `vb`, and needs an action token.
    pub fn new(vb: &VarBuilder, model: Cjepa, loss: LossConfig) -> Result<Self> {
        let c = &model.cfg;
        let inv = if loss.inverse_dynamics > 0.0 {
            ensure!(
                c.has_action(),
                "inverse dynamics needs a predictor with an action token"
            );
            Some(InverseDynamics::new(
                vb,
                c.slot_dim,
                loss.inv_hidden,
                c.action_width(),
            )?)
        } else {
            None
        };
        if loss.contrastive > 0.0 {
            ensure!(
                c.has_action(),
                "the contrastive action loss needs a predictor with an action token"
            );
        }
        Ok(Self { model, inv, loss })
    }

    fn predict(
        &self,
        tokens: &Tensor,
        masked: &[usize],
        dropout: &mut Option<&mut dyn DropoutSource>,
    ) -> Result<Tensor> {
        let c = &self.model.cfg;
        let (th, tp, s) = (c.history, c.num_preds, c.tokens_per_frame);
        let hist = tokens.narrow(1, 0, th)?;
        let fa = if c.fac {
            Some(tokens.narrow(1, th, tp)?.narrow(2, s - 1, 1)?.squeeze(2)?)
        } else {
            None
        };
        // reborrow the dropout source for this forward only
        let d: Option<&mut dyn DropoutSource> = match dropout {
            Some(x) => Some(&mut **x),
            None => None,
        };
        Ok(self
            .model
            .predictor
            .forward(&hist, masked, fa.as_ref(), d)?)
    }

    /// The loss of one batch under the given random draws.
    pub fn losses(&self, batch: &Batch, draws: Draws) -> Result<Losses> {
        let Draws {
            masked,
            perm,
            mut dropout,
        } = draws;
        let c = &self.model.cfg;
        let (th, tp, n) = (c.history, c.num_preds, c.num_slots);
        let t = th + tp;
        let (b, tb, _, _) = batch.slots.dims4()?;
        ensure!(
            tb == t,
            "a training window has {tb} frames, the predictor needs T_h + T_p = {t}"
        );
        let tokens =
            self.model
                .tokens(&batch.slots, batch.actions.as_ref(), batch.proprio.as_ref())?;
        let pred = self.predict(&tokens, &masked, &mut dropout)?;
        let mut terms: Vec<(String, Tensor)> = vec![];
        let mut hinge_active = None;

        // L_pred on the future object slots
        let fut = pred.narrow(1, th, tp)?.narrow(2, 0, n)?;
        let tgt = tokens.narrow(1, th, tp)?.narrow(2, 0, n)?.detach();
        let l_pred = match self.loss.pred_loss {
            PredLoss::Mse => (&fut - &tgt)?.sqr()?.mean_all()?,
            PredLoss::Hmse => {
                let d = c.slot_dim;
                let f2 = fut.reshape((b * tp, n, d))?;
                let t2 = tgt.reshape((b * tp, n, d))?;
                // the matching is on detached values (scipy on CPU in the public code)
                let perms = match_slots(&f2.detach(), &t2, SlotCost::SquaredL2)?;
                let matched = permute_slots(&t2.unsqueeze(1)?, &perms)?.squeeze(1)?;
                ((&f2 - &matched)?.sqr()?.sum_all()? / (b * tp * n) as f64)?
            }
        };
        let mut total = l_pred.clone();
        terms.push(("pred".into(), l_pred));

        if !masked.is_empty() {
            let idx = Tensor::from_vec(
                masked.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                masked.len(),
                tokens.device(),
            )?;
            let ph = pred.narrow(1, 0, th)?.contiguous()?.index_select(&idx, 2)?;
            let xh = tokens
                .narrow(1, 0, th)?
                .contiguous()?
                .index_select(&idx, 2)?
                .detach();
            let l_hist = (&ph - &xh)?.sqr()?.mean_all()?;
            total = (total + &l_hist)?;
            terms.push(("hist".into(), l_hist));
        }

        if let Some(pi) = c.proprio_index() {
            let pp = pred.narrow(1, th, tp)?.narrow(2, pi, 1)?;
            let tp_ = tokens.narrow(1, th, tp)?.narrow(2, pi, 1)?.detach();
            let l_prop = (&pp - &tp_)?.sqr()?.mean_all()?;
            total = (total + &l_prop)?;
            terms.push(("proprio".into(), l_prop));
        }

        // z̄ at the first predicted frame
        let zbar = pred
            .narrow(1, th, 1)?
            .narrow(2, 0, n)?
            .squeeze(1)?
            .mean(1)?;

        if self.loss.contrastive > 0.0 {
            let perm = perm.context("the contrastive loss needs a derangement of the batch")?;
            ensure!(
                perm.len() == b && perm.iter().enumerate().all(|(i, &j)| i != j && j < b),
                "the contrastive negative must be a derangement of the {b} samples, got {perm:?}"
            );
            let acts = batch
                .actions
                .as_ref()
                .context("the contrastive loss needs actions")?;
            let idx = Tensor::from_vec(
                perm.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                b,
                acts.device(),
            )?;
            let shuffled = acts.contiguous()?.index_select(&idx, 0)?;
            let tokens_neg =
                self.model
                    .tokens(&batch.slots, Some(&shuffled), batch.proprio.as_ref())?;
            let pred_neg = self.predict(&tokens_neg, &masked, &mut dropout)?;
            let zbar_neg = pred_neg
                .narrow(1, th, 1)?
                .narrow(2, 0, n)?
                .squeeze(1)?
                .mean(1)?;
            let dist = ((&zbar - &zbar_neg)?.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?;
            let hinge = dist.affine(-1.0, self.loss.margin)?;
            let active = hinge
                .to_dtype(DType::F64)?
                .to_vec1::<f64>()?
                .iter()
                .filter(|&&h| h > 0.0)
                .count();
            hinge_active = Some(active as f64 / b as f64);
            let l_con = hinge.relu()?.mean_all()?;
            total = (total + (&l_con * self.loss.contrastive)?)?;
            terms.push(("contrast".into(), l_con));
        }

        if let Some(inv) = &self.inv {
            let acts = batch
                .actions
                .as_ref()
                .context("inverse dynamics needs actions")?;
            let z_t = tokens
                .narrow(1, th - 1, 1)?
                .narrow(2, 0, n)?
                .squeeze(1)?
                .mean(1)?
                .detach();
            let a_hat = inv.forward(&z_t, &zbar)?;
            let a = acts.narrow(1, th - 1, 1)?.squeeze(1)?;
            let l_inv = (&a_hat - &a)?.sqr()?.mean_all()?;
            total = (total + (&l_inv * self.loss.inverse_dynamics)?)?;
            terms.push(("inv".into(), l_inv));
        }
        Ok(Losses {
            total,
            terms,
            hinge_active,
        })
    }
}

/// Builds the model over `tensors` (Var tensors for training, plain ones for evaluation):
/// predictor + encoders under the export names, the inverse-dynamics head under `INV_PREFIX`.
pub fn build(
    tensors: HashMap<String, Tensor>,
    cfg: &crate::models::cjepa::CjepaConfig,
    loss: &LossConfig,
    dtype: DType,
    device: &Device,
) -> Result<FinetuneModel> {
    let vb = VarBuilder::from_tensors(tensors, dtype, device);
    let model = Cjepa::new(&vb, cfg)?;
    FinetuneModel::new(&vb, model, loss.clone())
}
