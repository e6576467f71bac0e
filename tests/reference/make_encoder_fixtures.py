#!/usr/bin/env python3
"""Make VideoSAUR parity fixtures: random weights -> checkpoint -> our export -> reference outputs.

    python tests/reference/make_encoder_fixtures.py --size tiny --out fixtures/encoder/tiny
    python tests/reference/make_encoder_fixtures.py --size full --out fixtures/full/encoder

Writes, in OUT:
  videosaur_hf.ckpt / videosaur_timm.pt   the source checkpoints (Lightning dict; bare timm state_dict)
  encoder_hf.safetensors / encoder_timm.safetensors   what export_videosaur.py made of them
  clip.safetensors       frames [B,T,3,S,S] (normalised) and noise [B,N,D]
  expected_hf.safetensors / expected_timm.safetensors   every stage, computed in float64 by the reference
  rgb.safetensors        rgb u8 [T,H,W,3] and frames [T,3,S,S]: torchvision's resize + ImageNet normalisation
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
import export_videosaur  # noqa: E402
from videosaur_ref import VideoSaurRef, full_config, randomize_, tiny_config  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

BB = "encoder.module.backbone."


def hf_to_timm(sd: dict) -> dict:
    """The official VideoSAUR (timm) layout of the same backbone: packed qkv, ls*.gamma, no final norm."""
    out, tp = {}, BB + "model."
    qkv = {}
    for k, v in sd.items():
        if not k.startswith(BB):
            out[k] = v
            continue
        name = k[len(BB):]
        if name in ("embeddings.mask_token", "layernorm.weight", "layernorm.bias"):
            continue
        if name == "embeddings.cls_token":
            out[tp + "cls_token"] = v
        elif name == "embeddings.position_embeddings":
            out[tp + "pos_embed"] = v
        elif name.startswith("embeddings.patch_embeddings.projection."):
            out[tp + "patch_embed.proj." + name.split(".")[-1]] = v
        else:
            m = re.fullmatch(r"encoder\.layer\.(\d+)\.(.+)", name)
            i, rest = m.group(1), m.group(2)
            bp = f"{tp}blocks.{i}."
            if rest.startswith("attention.attention."):
                part, leaf = rest.split(".")[2:]
                qkv.setdefault((bp, leaf), {})[part] = v
            elif rest.startswith("attention.output.dense."):
                out[bp + "attn.proj." + rest.split(".")[-1]] = v
            elif rest == "layer_scale1.lambda1":
                out[bp + "ls1.gamma"] = v
            elif rest == "layer_scale2.lambda1":
                out[bp + "ls2.gamma"] = v
            else:
                out[bp + rest] = v
    for (bp, leaf), parts in qkv.items():
        out[f"{bp}attn.qkv.{leaf}"] = torch.cat([parts["query"], parts["key"], parts["value"]], 0)
    return out


def smooth_images(g, n, side, lo=6):
    """Natural-looking test frames: low-resolution noise, upsampled, in [0, 1]."""
    x = torch.rand(n, 3, lo, lo, generator=g, dtype=torch.float64)
    x = F.interpolate(x, size=(side, side), mode="bicubic", align_corners=False)
    return (x + 0.05 * torch.rand(n, 3, side, side, generator=g, dtype=torch.float64)).clamp(0, 1)


def export_args(cfg, **kw):
    args = export_videosaur.build_parser().parse_args(["in", "out"])
    args.image_size = cfg.image_size
    args.num_slots = cfg.num_slots
    args.backbone_heads = cfg.backbone.num_heads
    args.predictor_heads = cfg.predictor_heads
    args.decoder_heads = cfg.decoder.num_heads
    for k, v in kw.items():
        setattr(args, k, v)
    return args


def run_reference(model, frames, noise, path):
    model = model.double().eval()
    out = model(frames.double(), noise.double())
    save_file({k: v.float().contiguous() for k, v in out.items()}, str(path))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=["tiny", "full"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=0, help="frames per clip (default: 4 tiny, 3 full)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = tiny_config() if a.size == "tiny" else full_config()
    t = a.frames or (4 if a.size == "tiny" else 3)
    b = 2
    g = torch.Generator().manual_seed(a.seed + 1)

    # --- HF-4.x layout, Lightning checkpoint
    model = VideoSaurRef(cfg)
    randomize_(model, a.seed)
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    torch.save({"state_dict": sd, "epoch": 3, "global_step": 1234, "pytorch-lightning_version": "2.6.0",
                "hyper_parameters": {"note": "random weights made by libero-jepa's fixture script"}},
               out / "videosaur_hf.ckpt")
    export_videosaur.export(out / "videosaur_hf.ckpt", out / "encoder_hf.safetensors", export_args(cfg))

    frames = (smooth_images(g, b * t, cfg.image_size) - torch.tensor(cfg.image_mean, dtype=torch.float64)[:, None, None]) \
        / torch.tensor(cfg.image_std, dtype=torch.float64)[:, None, None]
    frames = frames.float().reshape(b, t, 3, cfg.image_size, cfg.image_size)
    noise = torch.randn(b, cfg.num_slots, cfg.slot_dim, generator=g)
    save_file({"frames": frames.contiguous(), "noise": noise.contiguous()}, str(out / "clip.safetensors"))
    run_reference(model, frames, noise, out / "expected_hf.safetensors")

    # --- timm layout (official VideoSAUR): bare state_dict, no final LN, antialiased position table
    cfg.backbone.naming, cfg.backbone.final_layernorm, cfg.backbone.pos_interp = "timm", False, "bicubic_antialias"
    timm_model = VideoSaurRef(cfg)
    timm_model.load_state_dict(sd)
    torch.save(hf_to_timm(sd), out / "videosaur_timm.pt")
    export_videosaur.export(out / "videosaur_timm.pt", out / "encoder_timm.safetensors", export_args(cfg))
    run_reference(timm_model, frames, noise, out / "expected_timm.safetensors")

    # --- rgb path: uint8 frames as stored in LIBERO, through torchvision's antialiased bilinear resize
    from torchvision.transforms.v2 import functional as TF
    rgb = (smooth_images(g, t, 128, lo=12) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    x = TF.resize(x, [cfg.image_size, cfg.image_size], interpolation=TF.InterpolationMode.BILINEAR, antialias=True)
    x = TF.normalize(x, list(cfg.image_mean), list(cfg.image_std))
    save_file({"rgb": rgb, "frames": x.contiguous()}, str(out / "rgb.safetensors"))
    print(f"fixtures ({a.size}) written to {out}")


if __name__ == "__main__":
    main()
