#!/usr/bin/env python3
"""Checks our PyTorch reference backbone against the real HF transformers-4.x `Dinov2Model`
(the module C-JEPA's "_hf" checkpoints were trained with), on the same state_dict, at the
encoder's input size: same names (strict load), same position-table interpolation, same features.

Exits non-zero with the error when they differ. Used by tests/reference_vs_hf.rs.
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from videosaur_ref import VideoSaurRef, full_config, randomize_, tiny_config  # noqa: E402

BB = "encoder.module.backbone."


def check(cfg, name):
    from transformers import Dinov2Config, Dinov2Model

    b = cfg.backbone
    model = VideoSaurRef(cfg)
    randomize_(model, 7)
    hf = Dinov2Model(Dinov2Config(hidden_size=b.hidden_size, num_hidden_layers=b.num_layers,
                                  num_attention_heads=b.num_heads, mlp_ratio=b.mlp_dim / b.hidden_size,
                                  image_size=b.source_grid * b.patch_size, patch_size=b.patch_size,
                                  layer_norm_eps=b.layer_norm_eps, hidden_act="gelu", layerscale_value=1.0))
    sd = {k[len(BB):]: v for k, v in model.state_dict().items() if k.startswith(BB)}
    hf.load_state_dict(sd, strict=True)  # names must match exactly
    hf = hf.double().eval()
    model = model.double().eval()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 3, cfg.image_size, cfg.image_size, generator=g, dtype=torch.float64)
    with torch.no_grad():
        ours = model.encoder.module.backbone(x)
        theirs = hf(pixel_values=x).last_hidden_state[:, 1:]
    err = (ours - theirs).abs().max().item()
    print(f"{name}: reference vs transformers Dinov2Model, max abs err {err:.3e}")
    return err


def main():
    import transformers
    print(f"transformers {transformers.__version__}")
    worst = max(check(tiny_config(), "tiny"), check(full_config(), "full"))
    if worst > 1e-5:
        print(f"error: the reference backbone differs from transformers by {worst:e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
