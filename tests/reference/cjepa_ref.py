"""Reference C-JEPA predictor and action/proprio encoders, written from docs/cjepa.md §1.

The module tree and state_dict keys are the public code's (docs/cjepa.md §1.2-1.3):

    predictor.mask_token                        (1,1,D)
    predictor.time_pos_embed                    (1,T,1,D)     time only, broadcast over tokens
    predictor.id_projector.{weight,bias}
    predictor.transformer.layers.{i}.0.*        torch.nn.MultiheadAttention (in_proj_weight, out_proj)
    predictor.transformer.layers.{i}.1.{0,1,4}  FFN: LayerNorm, Linear, GELU, Dropout, Linear, Dropout
    predictor.transformer.norm.*
    predictor.to_out.*
    action_encoder.patch_embed.*                Conv1d(k=1)  (C-JEPA "linear")
    action_encoder.{0,1,3}.*                    Linear, LayerNorm, GELU, Linear  (LIBERO-JEPA "mlp")
    proprio_encoder.patch_embed.*               Conv1d(k=1)

plus the LIBERO-JEPA options of docs/protocol.md §1.2 (FAC, slot L2 normalisation, masking mode).

Two transformer paths: the stock torch modules (what the public code runs), and a hand-written
path over the same parameters that takes explicit dropout masks, so the Rust training forward can
be compared with dropout on. The fixture script checks that the two agree when no mask drops.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def fixed_mask_indices(num_objects: int, k: int) -> list[int]:
    """C-JEPA's fixed mask: a fresh numpy RandomState(42) on every call, choice(n, k, replace=False)
    over the object slots only (docs/cjepa.md §1.4)."""
    if k == 0:
        return []
    return [int(i) for i in np.random.RandomState(42).choice(num_objects, k, replace=False)]


@dataclass
class PredictorConfig:
    num_slots: int = 7          # object slots N
    slot_dim: int = 128         # D
    history: int = 5            # T_h
    num_preds: int = 3          # T_p
    depth: int = 6
    heads: int = 16
    mlp_dim: int = 2048
    dropout: float = 0.1
    ln_eps: float = 1e-5
    action_encoder: str = "linear"   # none | linear | mlp
    action_dim: int = 7
    action_block: int = 4
    action_mlp_hidden: int = 128
    proprio: bool = True
    proprio_dim: int = 8
    fac: bool = False
    slot_l2norm: bool = False
    mask_k: int = 1
    mask_mode: str = "fixed"    # fixed | random
    extra: dict = field(default_factory=dict)

    @property
    def has_action(self) -> bool:
        return self.action_encoder != "none"

    @property
    def tokens_per_frame(self) -> int:
        return self.num_slots + int(self.proprio) + int(self.has_action)

    def token_order(self) -> list[str]:
        return ["objects"] + (["proprio"] if self.proprio else []) + (["action"] if self.has_action else [])

    def to_json(self) -> dict:
        """The `ljepa.config` of a cjepa_predictor file (the Rust `CjepaConfig`)."""
        return {
            "num_slots": self.num_slots,
            "slot_dim": self.slot_dim,
            "tokens_per_frame": self.tokens_per_frame,
            "token_order": self.token_order(),
            "history": self.history,
            "num_preds": self.num_preds,
            "depth": self.depth,
            "heads": self.heads,
            "mlp_dim": self.mlp_dim,
            "dropout": self.dropout,
            "ln_eps": self.ln_eps,
            "action_encoder": self.action_encoder,
            "action_dim": self.action_dim if self.has_action else 0,
            "action_block": self.action_block if self.has_action else 0,
            "action_mlp_hidden": self.action_mlp_hidden if self.action_encoder == "mlp" else 0,
            "proprio": self.proprio,
            "proprio_dim": self.proprio_dim if self.proprio else 0,
            "fac": self.fac,
            "slot_l2norm": self.slot_l2norm,
            "masking": {"k": self.mask_k, "mode": self.mask_mode,
                        "fixed_indices": fixed_mask_indices(self.num_slots, self.mask_k)},
            **self.extra,
        }


def _dropout(x, mask, p):
    """torch's dropout with a given keep mask: x * (mask / (1 - p))."""
    return x if mask is None else x * (mask / (1.0 - p))


class NonCausalTransformer(nn.Module):
    """Attention without a pre-norm (x += MHA(x)), pre-norm FFN, final LayerNorm."""

    def __init__(self, dim, depth, heads, mlp_dim, dropout, eps):
        super().__init__()
        self.heads, self.p = heads, dropout
        self.layers = nn.ModuleList()
        for _ in range(depth):
            self.layers.append(nn.ModuleList([
                nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True),
                nn.Sequential(nn.LayerNorm(dim, eps=eps), nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                              nn.Linear(mlp_dim, dim), nn.Dropout(dropout)),
            ]))
        self.norm = nn.LayerNorm(dim, eps=eps)

    def forward(self, x, masks=None):
        if masks is None:
            for attn, ff in self.layers:
                x = x + attn(x, x, x)[0]
                x = x + ff(x)
            return self.norm(x)
        return self.forward_masks(x, masks)

    def forward_masks(self, x, masks):
        """The same computation from the raw parameters, with dropout keep masks taken in order
        (per layer: attention probabilities [B,H,L,L], FFN hidden [B,L,mlp], FFN out [B,L,D])."""
        masks = list(masks)
        b, n, d = x.shape
        h = self.heads
        for attn, ff in self.layers:
            qkv = F.linear(x, attn.in_proj_weight, attn.in_proj_bias)
            q, k, v = qkv.split(d, dim=-1)
            q, k, v = (t.reshape(b, n, h, d // h).transpose(1, 2) for t in (q, k, v))
            a = torch.softmax((q / math.sqrt(d // h)) @ k.transpose(-1, -2), dim=-1)
            a = _dropout(a, masks.pop(0), self.p)
            o = (a @ v).transpose(1, 2).reshape(b, n, d)
            x = x + attn.out_proj(o)
            ln, fc1, _, _, fc2, _ = ff
            y = _dropout(F.gelu(fc1(ln(x))), masks.pop(0), self.p)
            x = x + _dropout(fc2(y), masks.pop(0), self.p)
        assert not masks, "unused dropout masks"
        return self.norm(x)


class MaskedSlotPredictor(nn.Module):
    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        d, t = cfg.slot_dim, cfg.history + cfg.num_preds
        self.cfg = cfg
        self.mask_token = nn.Parameter(torch.zeros(1, 1, d))
        self.time_pos_embed = nn.Parameter(torch.randn(1, t, 1, d))
        self.id_projector = nn.Linear(d, d)
        self.transformer = NonCausalTransformer(d, cfg.depth, cfg.heads, cfg.mlp_dim, cfg.dropout, cfg.ln_eps)
        self.to_out = nn.Linear(d, d)

    def _grid(self, x, pe, masked, future_action, masks):
        """x [B,T',S,D] history tokens; pe [T'+T_p, D] rows; masked object indices (hidden at
        t = 1..T'-1); future_action [B,T_p,D] or None (FAC). Returns the full grid [B,T'+T_p,S,D]."""
        b, th, s, d = x.shape
        tp = self.cfg.num_preds
        anchor = self.id_projector(x[:, 0])                                   # [B,S,D]
        q = self.mask_token.reshape(1, 1, 1, d) + pe[None, :, None, :] + anchor[:, None]  # [B,T,S,D]
        q = q.clone()
        vis = x + pe[None, :th, None, :]
        grid = q.clone()
        grid[:, :th] = vis
        for t in range(1, th):
            for m in masked:
                grid[:, t, m] = q[:, t, m]
        if future_action is not None:
            grid[:, th:, s - 1] = future_action + pe[None, th:, :]
        flat = grid.reshape(b, (th + tp) * s, d)
        out = self.transformer(flat, masks)
        return self.to_out(out).reshape(b, th + tp, s, d)

    def forward(self, x, masked, future_action=None, masks=None):
        """Training forward (docs/cjepa.md §1.4): x is the full T_h history; returns [B,T,S,D]."""
        assert x.shape[1] == self.cfg.history
        return self._grid(x, self.time_pos_embed[0, :, 0], masked, future_action, masks)

    def inference(self, x, future_action=None):
        """Inference forward (docs/cjepa.md §1.5): the last T'+T_p rows of the time table; returns [B,T_p,S,D]."""
        th = x.shape[1]
        pe = self.time_pos_embed[0, -(th + self.cfg.num_preds):, 0]
        return self._grid(x, pe, [], future_action, None)[:, th:]


class Embedder(nn.Module):
    """stable_worldmodel.wm.dinowm.Embedder: Conv1d(k=1) over time, i.e. a per-step Linear."""

    def __init__(self, in_dim, out_dim):
        super().__init__()
        self.patch_embed = nn.Conv1d(in_dim, out_dim, kernel_size=1, stride=1)

    def forward(self, x):                   # [B,T,in] -> [B,T,out]
        if x.dtype in (torch.float16, torch.bfloat16):
            x = x.float()                   # the public code casts to fp32; the float64 reference stays float64
        return self.patch_embed(x.transpose(1, 2)).transpose(1, 2)


def mlp_action_encoder(in_dim, hidden, out_dim, eps=1e-5) -> nn.Sequential:
    """The paper's action encoder: Linear -> LayerNorm -> GELU -> Linear (keys 0, 1, 3)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden, eps=eps), nn.GELU(), nn.Linear(hidden, out_dim))


class CJepaModel(nn.Module):
    """predictor + action_encoder + proprio_encoder, with the token building of docs/cjepa.md §3.1."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        self.cfg = cfg
        self.predictor = MaskedSlotPredictor(cfg)
        a_in = cfg.action_dim * cfg.action_block
        if cfg.action_encoder == "linear":
            self.action_encoder = Embedder(a_in, cfg.slot_dim)
        elif cfg.action_encoder == "mlp":
            self.action_encoder = mlp_action_encoder(a_in, cfg.action_mlp_hidden, cfg.slot_dim, cfg.ln_eps)
        if cfg.proprio:
            self.proprio_encoder = Embedder(cfg.proprio_dim, cfg.slot_dim)

    def tokens(self, slots, actions=None, proprio=None):
        """slots [B,T,N,D], actions [B,T,A], proprio [B,T,P] -> [B,T,S,D] (objects, proprio, action)."""
        if self.cfg.slot_l2norm:
            slots = F.normalize(slots, dim=-1)
        parts = [slots]
        if self.cfg.proprio:
            parts.append(self.proprio_encoder(proprio)[:, :, None])
        if self.cfg.has_action:
            parts.append(self.action_encoder(actions)[:, :, None])
        return torch.cat(parts, dim=2)

    def encode_actions(self, actions):
        return self.action_encoder(actions)


def randomize_(model: nn.Module, seed: int) -> None:
    """Non-trivial random values everywhere (default inits leave LayerNorms at identity and the
    mask token at zero, which would hide mistakes)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if p.dim() == 1 and ("norm" in name or ".1.0." in name or name.endswith("action_encoder.1.weight")
                                 or name.endswith("action_encoder.1.bias")):
                val = 1.0 + 0.1 * torch.randn(p.shape, generator=g) if leaf == "weight" else \
                    0.05 * torch.randn(p.shape, generator=g)
            elif name.endswith("time_pos_embed"):
                val = torch.randn(p.shape, generator=g)          # std-1 init, as the public code
            elif name.endswith("mask_token"):
                val = 0.02 * torch.randn(p.shape, generator=g)
            elif p.dim() >= 2:
                fan_in = p[0].numel()
                val = torch.randn(p.shape, generator=g) / math.sqrt(fan_in)
            else:
                val = 0.02 * torch.randn(p.shape, generator=g)
            p.copy_(val)


def config_dict(cfg: PredictorConfig) -> dict:
    return asdict(cfg)


def assignment_gap(cost, col) -> float:
    """Relative margin between the optimal assignment and the second best (fixtures avoid
    near-ties, where float32 rounding may legitimately pick the other matching)."""
    from scipy.optimize import linear_sum_assignment
    n = cost.shape[0]
    best = cost[range(n), col].sum()
    second = float("inf")
    for i in range(n):
        c = cost.copy()
        c[i, col[i]] = 1e30
        r, k = linear_sum_assignment(c)
        second = min(second, c[r, k].sum())
    return (second - best) / max(abs(best), 1e-12)


def rollout(model: CJepaModel, slots, actions, proprio, steps: int, stride: int, reorder: bool, gaps=None):
    """docs/protocol.md §3.1 rollout, written from the text: slots [B,T_h,N,D] history, actions
    [B,K,A] normalised with row g the action token of frame g, proprio [B,T_h,P].
    Returns the predicted token grid of frames T_h..T_h+steps-1, [B,steps,S,D].
    `gaps`, a list, receives the matching margin of every reordering."""
    from scipy.optimize import linear_sum_assignment

    cfg = model.cfg
    n, th = cfg.num_slots, slots.shape[1]
    enc = model.encode_actions(actions) if cfg.has_action else None
    norm = (lambda s: F.normalize(s, dim=-1)) if cfg.slot_l2norm else (lambda s: s)
    parts = [norm(slots)]
    if cfg.proprio:
        parts.append(model.proprio_encoder(proprio)[:, :, None])
    if cfg.has_action:
        parts.append(enc[:, :th, None])
    window = torch.cat(parts, 2)
    outs, produced = [], 0
    while produced < steps:
        w = window[:, -cfg.history:]
        first = th + produced
        fa = enc[:, first:first + cfg.num_preds] if cfg.fac else None
        pred = model.predictor.inference(w, fa).clone()
        if reorder:
            last, cand = w[:, -1, :n], pred[:, 0, :n]
            for b in range(pred.shape[0]):
                cost = ((last[b][:, None] - cand[b][None]) ** 2).sum(-1)
                cost = cost.detach().cpu().numpy()
                _, col = linear_sum_assignment(cost)
                if gaps is not None and cost.shape[0] > 1:
                    gaps.append(assignment_gap(cost, col))
                pred[b, :, :n] = pred[b, :, torch.as_tensor(col)]
        take = min(stride, steps - produced)
        kept = pred[:, :take]
        outs.append(kept)
        produced += take
        if produced < steps:
            new = [norm(kept[:, :, :n])]
            if cfg.proprio:
                new.append(kept[:, :, n:n + 1])
            if cfg.has_action:
                new.append(enc[:, first:first + take, None])
            window = torch.cat([window, torch.cat(new, 2)], 1)
    return torch.cat(outs, 1)
