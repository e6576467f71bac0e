#!/usr/bin/env python3
"""Demo weights for the README's main job, made through our own export path.

They are *untrained*: full-size modules (DINOv2-S/14 at 196 px, 7 slots x 128, SlotMixer decoder)
with seeded random values, saved as a Lightning checkpoint exactly like the public code's, then
exported by export_videosaur.py. They exercise every code path at real sizes and speeds; they do
not see objects. Deterministic for a given torch version and seed.

    python export/make_demo_weights.py --out weights
"""

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import export_videosaur  # noqa: E402
from videosaur_ref import VideoSaurRef, full_config, randomize_  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="weights")
    ap.add_argument("--seed", type=int, default=2026)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = full_config()
    model = VideoSaurRef(cfg)
    randomize_(model, a.seed)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "videosaur_demo.ckpt"
        torch.save({"state_dict": model.state_dict(), "epoch": 0, "global_step": 0,
                    "hyper_parameters": {"note": f"untrained demo weights, seed {a.seed}"}}, ckpt)
        args = export_videosaur.build_parser().parse_args([str(ckpt), str(out / "videosaur_demo.safetensors")])
        export_videosaur.export(ckpt, out / "videosaur_demo.safetensors", args)
    print(f"wrote {out / 'videosaur_demo.safetensors'} (untrained, seed {a.seed})")


if __name__ == "__main__":
    main()
