"""Reference ALOE head (SlotFormer's `CLEVRERTransformerModel`), written from docs/cjepa.md §4.

The module tree and its state_dict keys are SlotFormer's (docs/cjepa.md §4.5):

    text_token, vision_token, cls_token, mc_question_token, mc_choice_token   (2) fixed flags
    CLS                                                (1,1,d)     zero-init learnable
    transformer_encoder.pos_embedding                  (1,L,d)     zero-init learnable
    transformer_encoder.layers.{i}.*                   nn.TransformerEncoderLayer (pre-LN, ReLU)
    q_embedding.weight                                 (V, input_dim-2)
    q_in_proj.{weight,bias}                            (d, input_dim+2)
    cls_answer_mlp.{0,2}.*, mc_answer_mlp.{0,2}.*      Linear, ReLU, Linear
    vision_in_proj.{weight,bias}                       (d, slot_dim+2)

with d = (input_dim + 2) * heads (every head one token wide) and L = 1 + F*N + Q + C. SlotFormer's
checkpoint holds these under `transformer_model.` (its `CLEVRERAloe` wrapper): `AloeWrapper` here.

Two transformer paths, as in cjepa_ref.py: the stock torch modules (what SlotFormer runs:
`nn.TransformerEncoder` with `src_key_padding_mask`), and a hand-written path over the same
parameters that takes explicit dropout keep masks, four per layer in the order torch applies
them (attention probabilities [B,H,L,L], dropout1 [B,L,d], the FFN's inner dropout [B,L,ffn],
dropout2 [B,L,d]), so the Rust training forward can be compared with dropout on. The fixture
script checks that the two agree when no mask drops.

`slot_l2norm` is the toolkit's option, not SlotFormer's: slots are L2-normalised over D first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

PAD_WORD = "<pad>"
PREFIX = "transformer_model."
FLAG_VALUES = {
    "text_token": (1.0, 0.0),
    "vision_token": (0.0, 1.0),
    "cls_token": (0.0, 1.0),
    "mc_question_token": (1.0, 0.0),
    "mc_choice_token": (0.0, 1.0),
}


@dataclass
class AloeConfig:
    slot_dim: int = 128
    num_slots: int = 7
    frames: int = 25
    input_dim: int = 16
    heads: int = 8
    layers: int = 12
    ffn_dim: int = 512
    cls_mlp_dim: int = 128
    question_len: int = 20
    choice_len: int = 12
    answer_vocab: int = 22
    dropout: float = 0.1
    ln_eps: float = 1e-5
    slot_l2norm: bool = False
    vocab: list = field(default_factory=lambda: [PAD_WORD] + [f"w{i}" for i in range(1, 82)])

    @property
    def d_model(self) -> int:
        return (self.input_dim + 2) * self.heads

    @property
    def text_len(self) -> int:
        return self.question_len + self.choice_len

    @property
    def seq_len(self) -> int:
        return 1 + self.frames * self.num_slots + self.text_len

    def to_json(self) -> dict:
        """The `ljepa.config` of an aloe_head file (the Rust `AloeConfig`)."""
        keys = ["slot_dim", "num_slots", "frames", "input_dim", "heads", "layers", "ffn_dim", "cls_mlp_dim",
                "question_len", "choice_len", "answer_vocab", "dropout", "ln_eps", "slot_l2norm"]
        return {**{k: getattr(self, k) for k in keys}, "vocab": list(self.vocab)}

    @staticmethod
    def from_json(c: dict) -> "AloeConfig":
        return AloeConfig(**{k: c[k] for k in AloeConfig.__dataclass_fields__ if k in c})


def _dropout(x, mask, p):
    """torch's dropout with a given keep mask: x * (mask / (1 - p))."""
    return x if mask is None else x * (mask.to(x.dtype) / (1.0 - p))


class TransformerEncoderWithPosEnc(nn.TransformerEncoder):
    """nerv's encoder as SlotFormer builds it: a learnable zero-init position table added at the
    input, then the stock layers, no final norm."""

    def __init__(self, cfg: AloeConfig):
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.heads, dim_feedforward=cfg.ffn_dim, dropout=cfg.dropout,
                                           activation="relu", layer_norm_eps=cfg.ln_eps, batch_first=True,
                                           norm_first=True)
        # enable_nested_tensor would be turned off anyway (norm_first); saying so avoids torch's warning
        super().__init__(layer, cfg.layers, norm=None, enable_nested_tensor=False)
        self.pos_embedding = nn.Parameter(torch.zeros(1, cfg.seq_len, cfg.d_model))

    def forward(self, src, mask=None, src_key_padding_mask=None):
        return super().forward(src + self.pos_embedding, mask, src_key_padding_mask)

    def forward_masks(self, src, pad, masks, p):
        """The same from the raw parameters: `pad` [B,L] True = ignored key; `masks` four keep
        masks per layer (or None entries)."""
        masks = list(masks)
        x = src + self.pos_embedding
        b, n, d = x.shape
        for layer in self.layers:
            att = layer.self_attn
            h = att.num_heads
            y = layer.norm1(x)
            qkv = F.linear(y, att.in_proj_weight, att.in_proj_bias)
            q, k, v = qkv.split(d, dim=-1)
            q, k, v = (t.reshape(b, n, h, d // h).transpose(1, 2) for t in (q, k, v))
            logits = (q / math.sqrt(d // h)) @ k.transpose(-1, -2)
            logits = logits.masked_fill(pad[:, None, None, :], float("-inf"))
            a = _dropout(torch.softmax(logits, dim=-1), masks.pop(0), p)
            o = (a @ v).transpose(1, 2).reshape(b, n, d)
            x = x + _dropout(att.out_proj(o), masks.pop(0), p)
            y = _dropout(F.relu(layer.linear1(layer.norm2(x))), masks.pop(0), p)
            x = x + _dropout(layer.linear2(y), masks.pop(0), p)
        assert not masks, "unused dropout masks"
        return x


def _cat_vec(x, vec):
    """SlotFormer's batch_cat_vec: append a fixed vector to the last axis of every token."""
    return torch.cat([x, vec.to(x.dtype).expand(*x.shape[:-1], vec.shape[-1])], dim=-1)


class AloeHead(nn.Module):
    """CLEVRERTransformerModel with SlotFormer's names (mask-object loss off, as in its configs)."""

    def __init__(self, cfg: AloeConfig):
        super().__init__()
        self.cfg = cfg
        for name, v in FLAG_VALUES.items():
            setattr(self, name, nn.Parameter(torch.tensor(v), requires_grad=False))
        d = cfg.d_model
        self.transformer_encoder = TransformerEncoderWithPosEnc(cfg)
        self.q_embedding = nn.Embedding(len(cfg.vocab), cfg.input_dim - 2)
        self.q_in_proj = nn.Linear(cfg.input_dim + 2, d)
        if cfg.answer_vocab > 0:
            self.cls_answer_mlp = nn.Sequential(nn.Linear(d, cfg.cls_mlp_dim), nn.ReLU(),
                                                nn.Linear(cfg.cls_mlp_dim, cfg.answer_vocab))
        self.mc_answer_mlp = nn.Sequential(nn.Linear(d, cfg.cls_mlp_dim), nn.ReLU(), nn.Linear(cfg.cls_mlp_dim, 1))
        self.vision_in_proj = nn.Linear(cfg.slot_dim + 2, d)
        self.CLS = nn.Parameter(torch.zeros(1, 1, d))
        # False only to check that the fixtures depend on the mask (make_aloe_fixtures.py)
        self.mask_pad = True

    def _sequence(self, slots, q_emb, ids):
        """[CLS, F*N slot tokens, text tokens] + the key-padding mask (True = PAD key)."""
        if self.cfg.slot_l2norm:
            slots = F.normalize(slots, dim=-1)
        b = slots.shape[0]
        v = self.vision_in_proj(_cat_vec(slots.flatten(1, 2), self.vision_token))
        t = self.q_in_proj(_cat_vec(q_emb, self.text_token))
        x = torch.cat([self.CLS.expand(b, 1, -1), v, t], dim=1)
        pad = torch.cat([torch.zeros(b, 1 + v.shape[1], dtype=torch.bool), (ids == 0) & self.mask_pad], dim=1)
        return x, pad

    def _encode(self, x, pad, masks):
        if masks is None:
            out = self.transformer_encoder(x, src_key_padding_mask=pad)
        else:
            out = self.transformer_encoder.forward_masks(x, pad, masks, self.cfg.dropout)
        return out[:, 0]

    def mc_logits(self, slots, question, choice, masks=None):
        """Multiple-choice logits [B]: slots [B,F,N,D], question [B,Q], choice [B,C] ids."""
        ids = torch.cat([question, choice], dim=1)
        emb = self.q_embedding(ids)
        q, c = emb[:, :self.cfg.question_len], emb[:, self.cfg.question_len:]
        emb = torch.cat([_cat_vec(q, self.mc_question_token), _cat_vec(c, self.mc_choice_token)], dim=1)
        x, pad = self._sequence(slots, emb, ids)
        return self.mc_answer_mlp(self._encode(x, pad, masks)).view(-1)

    def answer_logits(self, slots, text, masks=None):
        """Descriptive logits [B, answer_vocab]: text [B, Q+C] ids, type flag [0,1] everywhere."""
        emb = _cat_vec(self.q_embedding(text), self.cls_token)
        x, pad = self._sequence(slots, emb, text)
        return self.cls_answer_mlp(self._encode(x, pad, masks))


class AloeWrapper(nn.Module):
    """SlotFormer's CLEVRERAloe: the head under `transformer_model`, so that its state_dict has
    the checkpoint file's names."""

    def __init__(self, cfg: AloeConfig):
        super().__init__()
        self.transformer_model = AloeHead(cfg)


def randomize_(model: nn.Module, seed: int) -> None:
    """Non-trivial random values everywhere but the fixed flags (default inits leave LayerNorms at
    identity and CLS / pos_embedding at zero, which would hide mistakes)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if not p.requires_grad:
                continue
            if ".norm" in name:
                val = 1.0 + 0.1 * torch.randn(p.shape, generator=g) if leaf == "weight" else \
                    0.05 * torch.randn(p.shape, generator=g)
            elif name.endswith("pos_embedding") or name.endswith("CLS"):
                val = 0.5 * torch.randn(p.shape, generator=g)
            elif name.endswith("q_embedding.weight"):
                val = torch.randn(p.shape, generator=g)
            elif p.dim() >= 2:
                val = torch.randn(p.shape, generator=g) / math.sqrt(p.shape[-1])
            else:
                val = 0.05 * torch.randn(p.shape, generator=g)
            p.copy_(val)


def mask_shapes(cfg: AloeConfig, b: int) -> list[tuple]:
    """The dropout keep-mask shapes of one forward, in the order they are used."""
    n, d = cfg.seq_len, cfg.d_model
    out = []
    for _ in range(cfg.layers):
        out += [(b, cfg.heads, n, n), (b, n, d), (b, n, cfg.ffn_dim), (b, n, d)]
    return out
