"""Reference fine-tuning losses (docs/protocol.md §4, written from the text; see src/finetune/loss.rs for
the choices where the paper is loose), over the reference C-JEPA module of cjepa_ref.py.

    losses(model, inv, slots, actions, proprio, masked, perm, loss) -> (total, {name: term})

`model` a CJepaModel, `inv` the inverse-dynamics nn.Sequential or None, batch tensors [B,T,...]
with T = T_h + T_p, `masked` the masked object slots, `perm` the contrastive derangement (sample
b takes the actions of perm[b]), `loss` a dict: pred_loss ("hmse" | "mse"), contrastive,
margin, inverse_dynamics. Dropout: `masks=None` is eval numerics; otherwise a list of 0/1 keep
masks, 3·depth per predictor forward in the order the forward takes them (cjepa_ref
`forward_masks`: attention [B,H,L,L], FFN hidden [B,L,mlp], FFN output [B,L,D] per block), the
positive forward's first, then the contrastive negative's.
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment


def hungarian_cols(fut: torch.Tensor, tgt: torch.Tensor):
    """Per (b, t): col[i] = the target slot matched to predicted slot i (squared L2, detached)."""
    b, t, n, _ = fut.shape
    cols = torch.empty(b, t, n, dtype=torch.long)
    for i in range(b):
        for j in range(t):
            cost = ((fut[i, j, :, None] - tgt[i, j, None]) ** 2).sum(-1).detach().cpu().numpy()
            _, c = linear_sum_assignment(cost)
            cols[i, j] = torch.as_tensor(c)
    return cols


def losses(model, inv, slots, actions, proprio, masked, perm, loss, masks=None):
    c = model.cfg
    th, tp, n = c.history, c.num_preds, c.num_slots
    pending = None if masks is None else list(masks)

    def predict(tok):
        fa = tok[:, th:, -1] if c.fac else None
        if pending is None:
            return model.predictor(tok[:, :th], masked, fa)
        mine = pending[:3 * c.depth]
        del pending[:3 * c.depth]
        assert len(mine) == 3 * c.depth, "too few dropout masks"
        return model.predictor(tok[:, :th], masked, fa, masks=mine)

    tokens = model.tokens(slots, actions, proprio)
    pred = predict(tokens)
    terms = {}
    fut = pred[:, th:, :n]
    tgt = tokens[:, th:, :n].detach()
    if loss["pred_loss"] == "mse":
        terms["pred"] = ((fut - tgt) ** 2).mean()
    else:
        cols = hungarian_cols(fut, tgt)
        matched = torch.gather(tgt, 2, cols[..., None].expand(-1, -1, -1, tgt.shape[-1]))
        terms["pred"] = ((fut - matched) ** 2).sum() / (fut.shape[0] * tp * n)
    total = terms["pred"]
    if masked:
        terms["hist"] = ((pred[:, :th, masked] - tokens[:, :th, masked].detach()) ** 2).mean()
        total = total + terms["hist"]
    if c.proprio:
        terms["proprio"] = ((pred[:, th:, n] - tokens[:, th:, n].detach()) ** 2).mean()
        total = total + terms["proprio"]
    zbar = pred[:, th, :n].mean(1)
    if loss.get("contrastive", 0) > 0:
        neg = predict(model.tokens(slots, actions[perm], proprio))
        zneg = neg[:, th, :n].mean(1)
        dist = torch.sqrt(((zbar - zneg) ** 2).sum(-1) + 1e-12)
        terms["contrast"] = torch.relu(loss["margin"] - dist).mean()
        total = total + loss["contrastive"] * terms["contrast"]
    if loss.get("inverse_dynamics", 0) > 0:
        z_t = tokens[:, th - 1, :n].mean(1).detach()
        a_hat = inv(torch.cat([z_t, zbar - z_t], -1))
        terms["inv"] = ((a_hat - actions[:, th - 1]) ** 2).mean()
        total = total + loss["inverse_dynamics"] * terms["inv"]
    assert not pending, "unused dropout masks"
    return total, terms
