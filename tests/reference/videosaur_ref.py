"""PyTorch reference of the VideoSAUR slot encoder as C-JEPA's public code runs it.

Written from docs/videosaur.md (§3 and §6), not from memory. Module and parameter
names reproduce the checkpoint's state_dict keys exactly (docs/videosaur.md §4), so `state_dict()` of
`VideoSaurRef` has the layout of a real C-JEPA "_hf" Lightning checkpoint.

Used for two things only: building test fixtures (random weights, exact outputs), and as the
reference that the Rust port is compared against. It needs nothing but torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class BackboneConfig:
    hidden_size: int = 384
    num_layers: int = 12
    num_heads: int = 6
    mlp_dim: int = 1536
    patch_size: int = 14
    # side of the position-embedding grid the checkpoint was trained with (518 / 14 = 37)
    source_grid: int = 37
    layer_norm_eps: float = 1e-6
    # HF-4.x names apply the final `layernorm`; timm feature extractors drop it (docs/videosaur.md §0.2)
    naming: str = "hf"
    final_layernorm: bool = True
    # how the position table reaches the 196-px grid: "bicubic" (transformers >= 4.45),
    # "bicubic_legacy" (transformers <= 4.44, scale_factor 14.1/37), "bicubic_antialias" (timm),
    # "none" (the table already has the target grid)
    pos_interp: str = "bicubic"


@dataclass
class DecoderConfig:
    num_blocks: int = 3
    num_heads: int = 4
    mlp_dim: int = 512
    renderer_dims: list = field(default_factory=lambda: [1024, 1024, 1024])
    output_dim: int = 580


@dataclass
class VideoSaurConfig:
    image_size: int = 196
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    feature_mlp_hidden: int = 768
    slot_dim: int = 128
    num_slots: int = 7
    kvq_dim: int = 128
    n_iters: int = 2
    n_iters_first: int = 3
    slot_attention_eps: float = 1e-8
    ln_eps: float = 1e-5
    predictor_blocks: int = 1
    predictor_heads: int = 4
    predictor_mlp_dim: int = 512
    decoder: DecoderConfig | None = field(default_factory=DecoderConfig)
    image_mean: tuple = IMAGENET_MEAN
    image_std: tuple = IMAGENET_STD

    @property
    def grid(self) -> int:
        return self.image_size // self.backbone.patch_size

    @property
    def n_patches(self) -> int:
        return self.grid * self.grid

    def to_json_dict(self) -> dict:
        d = asdict(self)
        d["image_mean"] = list(self.image_mean)
        d["image_std"] = list(self.image_std)
        return d


def tiny_config() -> VideoSaurConfig:
    """A configuration small enough to commit its fixtures, with every structural feature kept."""
    return VideoSaurConfig(
        image_size=32,
        backbone=BackboneConfig(hidden_size=32, num_layers=2, num_heads=2, mlp_dim=64, patch_size=4,
                                source_grid=10),
        feature_mlp_hidden=48, slot_dim=16, num_slots=3, kvq_dim=16,
        predictor_blocks=1, predictor_heads=2, predictor_mlp_dim=32,
        decoder=DecoderConfig(num_blocks=2, num_heads=2, mlp_dim=32, renderer_dims=[32, 32, 32],
                              output_dim=32 + 64),
    )


def full_config() -> VideoSaurConfig:
    """C-JEPA's clevrer_dinov2_hf.yml: DINOv2-S/14 at 196 px, 7 slots of 128."""
    return VideoSaurConfig()


# ----------------------------------------------------------------------------------------------
# position-table resampling (docs/videosaur.md §3.2)

def resample_pos_table(table: torch.Tensor, target_grid: int, mode: str) -> torch.Tensor:
    """[1, 1 + g*g, C] -> [1, 1 + target*target, C], computed in float32 as the source code does."""
    n = table.shape[1] - 1
    g = int(round(math.sqrt(n)))
    if g * g != n:
        raise ValueError(f"position table has {n} patch rows, not a square grid")
    if mode == "none" or g == target_grid:
        if g != target_grid:
            raise ValueError(f"pos_interp=none but the table's grid is {g}, not {target_grid}")
        return table.clone()
    dtype = table.dtype
    cls_pe, patch_pe = table[:, :1], table[:, 1:].float()
    c = patch_pe.shape[-1]
    grid = patch_pe.reshape(1, g, g, c).permute(0, 3, 1, 2)
    if mode == "bicubic":
        out = F.interpolate(grid, size=(target_grid, target_grid), mode="bicubic", align_corners=False)
    elif mode == "bicubic_legacy":
        s = (target_grid + 0.1) / g
        out = F.interpolate(grid, scale_factor=(s, s), mode="bicubic", align_corners=False)
    elif mode == "bicubic_antialias":
        out = F.interpolate(grid, size=(target_grid, target_grid), mode="bicubic", align_corners=False,
                            antialias=True)
    else:
        raise ValueError(f"unknown pos_interp {mode!r}")
    out = out.permute(0, 2, 3, 1).reshape(1, target_grid * target_grid, c).to(dtype)
    return torch.cat([cls_pe, out], dim=1)


# ----------------------------------------------------------------------------------------------
# DINOv2 backbone with transformers-4.x names

class Dinov2Embeddings(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        b = cfg.backbone
        self.cls_token = nn.Parameter(torch.zeros(1, 1, b.hidden_size))
        self.mask_token = nn.Parameter(torch.zeros(1, b.hidden_size))
        self.position_embeddings = nn.Parameter(torch.zeros(1, 1 + b.source_grid ** 2, b.hidden_size))
        self.patch_embeddings = nn.Module()
        self.patch_embeddings.projection = nn.Conv2d(3, b.hidden_size, b.patch_size, b.patch_size)


class Dinov2SelfAttention(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.query = nn.Linear(d, d)
        self.key = nn.Linear(d, d)
        self.value = nn.Linear(d, d)


class Dinov2Attention(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.attention = Dinov2SelfAttention(d)
        self.output = nn.Module()
        self.output.dense = nn.Linear(d, d)


class LayerScale(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.lambda1 = nn.Parameter(torch.ones(d))


class Dinov2Mlp(nn.Module):
    def __init__(self, d: int, h: int):
        super().__init__()
        self.fc1 = nn.Linear(d, h)
        self.fc2 = nn.Linear(h, d)


class Dinov2Layer(nn.Module):
    def __init__(self, b: BackboneConfig):
        super().__init__()
        d = b.hidden_size
        self.norm1 = nn.LayerNorm(d, eps=b.layer_norm_eps)
        self.attention = Dinov2Attention(d)
        self.layer_scale1 = LayerScale(d)
        self.norm2 = nn.LayerNorm(d, eps=b.layer_norm_eps)
        self.mlp = Dinov2Mlp(d, b.mlp_dim)
        self.layer_scale2 = LayerScale(d)
        self.num_heads = b.num_heads

    def forward(self, x):
        m, n, d = x.shape
        hd = d // self.num_heads
        h = self.norm1(x)
        a = self.attention.attention

        def heads(t):
            return t.reshape(m, n, self.num_heads, hd).transpose(1, 2)

        q, k, v = heads(a.query(h)), heads(a.key(h)), heads(a.value(h))
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1)
        o = (att @ v).transpose(1, 2).reshape(m, n, d)
        x = x + self.layer_scale1.lambda1 * self.attention.output.dense(o)
        h = self.norm2(x)
        x = x + self.layer_scale2.lambda1 * self.mlp.fc2(F.gelu(self.mlp.fc1(h)))  # exact erf GELU
        return x


class Dinov2Encoder(nn.Module):
    def __init__(self, b: BackboneConfig):
        super().__init__()
        self.layer = nn.ModuleList([Dinov2Layer(b) for _ in range(b.num_layers)])


class Dinov2Backbone(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        self.cfg = cfg
        b = cfg.backbone
        self.embeddings = Dinov2Embeddings(cfg)
        self.encoder = Dinov2Encoder(b)
        self.layernorm = nn.LayerNorm(b.hidden_size, eps=b.layer_norm_eps)

    def pos_table(self) -> torch.Tensor:
        return resample_pos_table(self.embeddings.position_embeddings.detach(), self.cfg.grid,
                                  self.cfg.backbone.pos_interp)

    def forward(self, frames):  # [M,3,H,W] -> [M, P, C]
        e = self.embeddings
        x = e.patch_embeddings.projection(frames).flatten(2).transpose(1, 2)
        x = torch.cat([e.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self.pos_table().to(x.dtype)
        for layer in self.encoder.layer:
            x = layer(x)
        if self.cfg.backbone.final_layernorm:
            x = self.layernorm(x)
        return x[:, 1:]


# ----------------------------------------------------------------------------------------------
# VideoSAUR parts

class RandomInit(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(1, 1, d))
        self.log_std = nn.Parameter(torch.full((1, 1, d), math.log(d ** -0.5)))

    def forward(self, noise):  # noise [B,N,D]
        return self.mean + noise * self.log_std.exp()


class FeatureMlp(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        c = cfg.backbone.hidden_size
        self.layers = nn.Sequential(nn.LayerNorm(c, eps=cfg.ln_eps), nn.Linear(c, cfg.feature_mlp_hidden),
                                    nn.ReLU(), nn.Linear(cfg.feature_mlp_hidden, cfg.slot_dim))

    def forward(self, x):
        return self.layers(x)


class SlotAttention(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        d, k = cfg.slot_dim, cfg.kvq_dim
        self.to_k = nn.Linear(d, k, bias=False)
        self.to_v = nn.Linear(d, k, bias=False)
        self.to_q = nn.Linear(d, k, bias=False)
        self.gru = nn.GRUCell(k, d)
        self.norm_features = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.norm_slots = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.eps = cfg.slot_attention_eps
        self.kvq_dim = k

    def forward(self, slots, features, n_iters):
        b, n, d = slots.shape
        f = self.norm_features(features)
        k, v = self.to_k(f), self.to_v(f)
        masks = None
        for _ in range(n_iters):
            s_hat = self.norm_slots(slots)
            q = self.to_q(s_hat)
            logits = q @ k.transpose(1, 2) / math.sqrt(self.kvq_dim)
            masks = torch.softmax(logits, dim=1)  # over slots
            a = masks + self.eps
            a = a / a.sum(dim=-1, keepdim=True)  # weighted mean over inputs
            updates = a @ v
            # the GRU's hidden state is the *normed* slots (docs/videosaur.md §0.4)
            slots = self.gru(updates.reshape(b * n, -1), s_hat.reshape(b * n, d)).reshape(b, n, d)
        return slots, masks


class MultiheadQkv(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.out_proj = nn.Linear(d, d)
        self.heads = heads

    def forward(self, x, memory=None):
        d = x.shape[-1]
        w, bias = self.qkv.weight, self.qkv.bias
        q = F.linear(x, w[:d], bias[:d])
        src = x if memory is None else memory
        k = F.linear(src, w[d:2 * d], bias[d:2 * d])
        v = F.linear(src, w[2 * d:], bias[2 * d:])
        b, nq, _ = q.shape
        nk = k.shape[1]
        hd = d // self.heads

        def split(t, n):
            return t.reshape(b, n, self.heads, hd).transpose(1, 2)

        q, k, v = split(q, nq), split(k, nk), split(v, nk)
        # quirk copied from the source: q / head_dim**-0.5, i.e. the logits are *multiplied* by sqrt(hd)
        logits = (q / hd ** -0.5) @ k.transpose(-1, -2)
        o = (torch.softmax(logits, dim=-1) @ v).transpose(1, 2).reshape(b, nq, d)
        return self.out_proj(o)


class TransformerBlock(nn.Module):
    def __init__(self, d: int, heads: int, mlp: int, eps: float):
        super().__init__()
        self.self_attn = MultiheadQkv(d, heads)
        self.linear1 = nn.Linear(d, mlp)
        self.linear2 = nn.Linear(mlp, d)
        self.norm1 = nn.LayerNorm(d, eps=eps)
        self.norm2 = nn.LayerNorm(d, eps=eps)

    def forward(self, x, memory=None):
        x = x + self.self_attn(self.norm1(x), memory)
        x = x + self.linear2(F.relu(self.linear1(self.norm2(x))))
        return x


class TransformerEncoder(nn.Module):
    def __init__(self, d, heads, mlp, n_blocks, eps):
        super().__init__()
        self.blocks = nn.ModuleList([TransformerBlock(d, heads, mlp, eps) for _ in range(n_blocks)])

    def forward(self, x, memory=None):
        for blk in self.blocks:
            x = blk(x, memory)
        return x


class SlotMixerDecoder(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        dc, d = cfg.decoder, cfg.slot_dim
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.n_patches, d))
        self.allocator = TransformerEncoder(d, dc.num_heads, dc.mlp_dim, dc.num_blocks, cfg.ln_eps)
        layers, prev = [], d
        for h in dc.renderer_dims:
            layers += [nn.Linear(prev, h), nn.ReLU()]
            prev = h
        self.renderer = nn.Module()
        self.renderer.layers = nn.Sequential(*layers)
        self.to_q = nn.Linear(d, d, bias=False)
        self.to_k = nn.Linear(d, d, bias=False)
        self.norm_q = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.norm_k = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.norm_memory = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.output_transform = nn.Linear(prev, dc.output_dim)

    def forward(self, slots):  # [M,N,D] -> reconstruction [M,P,out], masks [M,N,P]
        m, n, d = slots.shape
        pos = self.pos_emb.expand(m, -1, -1)
        mem = self.norm_memory(slots)
        x = self.allocator(pos, memory=mem)
        q = self.to_q(self.norm_q(x))
        k = self.to_k(self.norm_k(slots))
        alpha = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(d), dim=-1)  # over slots
        mixed = alpha @ slots + pos
        recon = self.output_transform(self.renderer.layers(mixed))
        return recon, alpha.transpose(1, 2)


class _Wrap(nn.Module):
    """MapOverTime / ScanOverTime add a `.module.` level to every key."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module


class FrameEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.backbone = Dinov2Backbone(cfg)
        self.output_transform = FeatureMlp(cfg)


class LatentProcessor(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.corrector = SlotAttention(cfg)
        self.predictor = TransformerEncoder(cfg.slot_dim, cfg.predictor_heads, cfg.predictor_mlp_dim,
                                            cfg.predictor_blocks, cfg.ln_eps)


class VideoSaurRef(nn.Module):
    def __init__(self, cfg: VideoSaurConfig):
        super().__init__()
        self.cfg = cfg
        self.initializer = RandomInit(cfg.slot_dim)
        self.encoder = _Wrap(FrameEncoder(cfg))
        self.processor = _Wrap(LatentProcessor(cfg))
        self.decoder = _Wrap(SlotMixerDecoder(cfg)) if cfg.decoder is not None else None

    @torch.no_grad()
    def forward(self, frames, noise):
        """frames [B,T,3,H,W] (normalised), noise [B,N,D] -> every intermediate stage."""
        b, t = frames.shape[:2]
        enc = self.encoder.module
        bb = enc.backbone(frames.flatten(0, 1))
        feats = enc.output_transform(bb)
        bb = bb.unflatten(0, (b, t))
        feats = feats.unflatten(0, (b, t))
        proc = self.processor.module
        s = self.initializer(noise)
        states, preds, masks = [], [], []
        for i in range(t):
            iters = self.cfg.n_iters_first if i == 0 else self.cfg.n_iters
            s_t, m_t = proc.corrector(s, feats[:, i], iters)
            p_t = proc.predictor(s_t)
            states.append(s_t)
            preds.append(p_t)
            masks.append(m_t)
            s = p_t
        out = {
            "backbone_features": bb,
            "features": feats,
            "slots": torch.stack(states, 1),
            "predicted_slots": torch.stack(preds, 1),
            "masks": torch.stack(masks, 1),
        }
        if self.decoder is not None:
            _, dm = self.decoder.module(out["slots"].flatten(0, 1))
            out["decoder_masks"] = dm.unflatten(0, (b, t))
        return out


def randomize_(model: nn.Module, seed: int) -> None:
    """Give every parameter a non-trivial random value (default inits make LayerScale ~ identity)."""
    g = torch.Generator().manual_seed(seed)
    for name, p in model.named_parameters():
        with torch.no_grad():
            leaf = name.rsplit(".", 1)[-1]
            if "norm" in name or name.endswith("layers.0.weight") and p.dim() == 1:
                val = 1.0 + 0.1 * torch.randn(p.shape, generator=g) if leaf == "weight" else \
                    0.05 * torch.randn(p.shape, generator=g)
            elif leaf == "lambda1":
                val = 0.1 + 0.4 * torch.rand(p.shape, generator=g)
            elif leaf == "log_std":
                val = math.log(p.shape[-1] ** -0.5) + 0.1 * torch.randn(p.shape, generator=g)
            elif p.dim() >= 2 and leaf in ("weight", "weight_ih", "weight_hh"):
                fan_in = p[0].numel()
                val = torch.randn(p.shape, generator=g) / math.sqrt(fan_in)
            elif leaf.startswith("bias"):
                val = 0.02 * torch.randn(p.shape, generator=g)
            elif leaf == "mask_token":
                val = torch.zeros(p.shape)
            else:  # tokens, tables, initializer mean
                val = 0.5 * torch.randn(p.shape, generator=g)
            p.copy_(val)
