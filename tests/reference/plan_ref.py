"""Reference of the public planner's rollout, cost and CEM, written from docs/cjepa.md §2.1
(`CausalWM_AP.rollout`), §5.3 (`get_cost` -> `criterion`) and §5.2 (the CEM loop), over the
reference predictor of cjepa_ref.py. It is what `ljepa plan score` and `ljepa plan` are tested and
timed against (docs/planning.md).

Conventions (the same as the Rust side's, docs/planning.md §1): history slots [T_h,N,D],
normalised history actions [T_h,A] and proprio [T_h,P]; candidates [K,H,A] normalised; goal slots
[N,D] and proprio [P]. `mode` "replace" is the public code (the candidate's first T_h blocks
overwrite the history's action tokens, `act_0 = action_sequence[:, :n_obs]`), "keep" keeps the
history's own past action tokens and puts the candidate's first block on the last history frame.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment


def _reorder_to(last, pred, n, gaps=None):
    """Hungarian-reorder the object slots of every predicted frame of `pred` [B,T_p,S,D] to the
    window's last frame `last` [B,S,D]: squared-L2 cost over D, matched on the first predicted
    frame, the same permutation applied to all predicted frames; proprio and action tokens stay."""
    from cjepa_ref import assignment_gap
    pred = pred.clone()
    for b in range(pred.shape[0]):
        cost = ((last[b, :n][:, None] - pred[b, 0, :n][None]) ** 2).sum(-1).detach().cpu().numpy()
        _, col = linear_sum_assignment(cost)
        if gaps is not None and n > 1:
            gaps.append(assignment_gap(cost, col))
        pred[b, :, :n] = pred[b, :, torch.as_tensor(col)]
    return pred


def plan_rollout(model, hist_slots, hist_actions, hist_proprio, cands, mode="replace", extra=True,
                 reorder=True, gaps=None):
    """The public planning rollout for K candidates: returns the sequence [K, frames, S, D]."""
    cfg = model.cfg
    n, th, tp = cfg.num_slots, hist_slots.shape[0], cfg.num_preds
    k = cands.shape[0]
    if mode == "replace":
        seq = cands                                                    # act_0 = seq[:, :n_obs]
    else:
        past = hist_actions[: th - 1][None].expand(k, th - 1, -1)
        seq = torch.cat([past, cands], 1)
    enc = model.encode_actions(seq)                                    # [K,R,D]
    slots = hist_slots[None].expand(k, -1, -1, -1)
    if cfg.slot_l2norm:
        slots = F.normalize(slots, dim=-1)
    parts = [slots]
    if cfg.proprio:
        parts.append(model.proprio_encoder(hist_proprio[None].expand(k, -1, -1))[:, :, None])
    parts.append(enc[:, :th, None])                                    # history action tokens replaced
    window = torch.cat(parts, 2)
    rows, done = seq.shape[1], th
    # the loop: min(T_p, remaining) frames per call, reordered, action token = next encoded block
    while done < rows:
        pred = model.predictor.inference(window[:, -cfg.history:])
        if reorder:
            pred = _reorder_to(window[:, -1], pred, n, gaps)
        take = min(tp, rows - done)
        new = pred[:, :take].clone()
        if not extra and done + take == rows:
            # no extra call: the last call's frames stay as predicted (the cost reads the last)
            window = torch.cat([window, new], 1)
            break
        if cfg.slot_l2norm:
            new[:, :, :n] = F.normalize(new[:, :, :n], dim=-1)
        new[:, :, -1] = enc[:, done:done + take]                       # action-token replacement
        window = torch.cat([window, new], 1)
        done += take
    if extra:
        # one more prediction, no action replacement (again reordered): the state after every block
        pred = model.predictor.inference(window[:, -cfg.history:])
        if reorder:
            pred = _reorder_to(window[:, -1], pred, n, gaps)
        window = torch.cat([window, pred[:, :1]], 1)
    return window


def hungarian_mse(pred, goal):
    """HungarianCost: squared-L2 cost matrix over slots, scipy assignment, element-mean MSE over
    the matched (N, D) pairs, separately per candidate. pred [K,N,D], goal [N,D] -> [K]."""
    out = []
    for b in range(pred.shape[0]):
        cost = ((goal[:, None] - pred[b][None]) ** 2).sum(-1).detach().cpu().numpy()
        r, c = linear_sum_assignment(cost)
        out.append(((pred[b][torch.as_tensor(c)] - goal[torch.as_tensor(r)]) ** 2).mean())
    return torch.stack(out)


def plan_cost(model, hist_slots, hist_actions, hist_proprio, goal_slots, goal_proprio, cands,
              mode="replace", extra=True, proprio_weight=1.0, gaps=None):
    """criterion: HungarianCost(last frame's object slots, goal slots) + MSE(last frame's proprio
    token, proprio_encoder(goal proprio)); returns (cost [K], sequence)."""
    cfg = model.cfg
    seq = plan_rollout(model, hist_slots, hist_actions, hist_proprio, cands, mode, extra, gaps=gaps)
    last = seq[:, -1]
    goal = F.normalize(goal_slots, dim=-1) if cfg.slot_l2norm else goal_slots
    cost = hungarian_mse(last[:, : cfg.num_slots], goal)
    if cfg.proprio and proprio_weight > 0:
        g = model.proprio_encoder(goal_proprio[None, None])[0, 0]
        cost = cost + proprio_weight * ((last[:, cfg.num_slots] - g[None]) ** 2).mean(-1)
    return cost, seq


def cem(cost_fn, horizon, width, samples=300, iterations=30, elites=30, var_scale=1.0, noise=None, seed=0):
    """The public CEM loop (docs/cjepa.md §5.2): mean 0, "var" used as a std, candidate 0 = the
    mean, top-k lowest costs, unbiased std, the final mean returned, no clipping. `noise(i)` gives
    iteration i's standard normals [samples, horizon, width] (default: torch's generator)."""
    g = torch.Generator().manual_seed(seed)
    mean = torch.zeros(horizon, width)
    var = var_scale * torch.ones(horizon, width)
    for i in range(iterations):
        z = noise(i) if noise is not None else torch.randn(samples, horizon, width, generator=g)
        cand = z * var + mean
        cand[0] = mean
        costs = cost_fn(cand)
        idx = torch.topk(costs, elites, largest=False).indices
        mean = cand[idx].mean(0)
        var = cand[idx].std(0)                                         # unbiased
    return mean


def chacha_free_check():
    """Sanity check of the CEM above on a quadratic (run as a script)."""
    target = torch.tensor(np.linspace(-1, 1, 10), dtype=torch.float32).reshape(5, 2)
    m = cem(lambda c: ((c - target) ** 2).sum((1, 2)), 5, 2, samples=200, iterations=30, elites=20)
    assert (m - target).abs().max() < 1e-2, m


if __name__ == "__main__":
    chacha_free_check()
    print("ok")
