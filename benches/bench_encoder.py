#!/usr/bin/env python3
"""Encode the same clip through the PyTorch reference (eager, float32) and report frames/s, so the
Rust number can be compared on the same machine and thread count.

    python benches/bench_encoder.py --encoder weights/videosaur_demo.safetensors --clip demo/clip_rgb.safetensors --threads 2
"""

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference",)]
from videosaur_ref import BackboneConfig, DecoderConfig, VideoSaurConfig, VideoSaurRef  # noqa: E402


def load_reference(path):
    with safe_open(path, "pt") as f:
        meta = f.metadata()
    c = json.loads(meta["ljepa.config"])
    cfg = VideoSaurConfig(**{**c, "backbone": BackboneConfig(**c["backbone"]),
                             "decoder": DecoderConfig(**c["decoder"]) if c["decoder"] else None})
    model = VideoSaurRef(cfg)
    sd = load_file(path)
    sd.pop("encoder.module.backbone.embeddings.position_embeddings_resampled")
    model.load_state_dict(sd, strict=False)
    return model.eval(), cfg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--encoder", required=True)
    ap.add_argument("--clip", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, cfg = load_reference(a.encoder)
    clip = load_file(a.clip)
    from torchvision.transforms.v2 import functional as TF
    x = clip["rgb"].permute(0, 3, 1, 2).float() / 255.0
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        f = TF.resize(x, [cfg.image_size] * 2, interpolation=TF.InterpolationMode.BILINEAR, antialias=True)
        f = TF.normalize(f, list(cfg.image_mean), list(cfg.image_std))
        noise = torch.randn(1, cfg.num_slots, cfg.slot_dim)
        model(f[None], noise)
        times.append(time.perf_counter() - t0)
    n = x.shape[0]
    best = min(times)
    print(json.dumps({"frames": n, "threads": a.threads, "seconds_best": best, "fps_best": n / best,
                      "fps_all": [n / t for t in times]}))


if __name__ == "__main__":
    main()
