#!/usr/bin/env python3
"""Demo weights for the README's main job, made through our own export path.

They are *untrained*: full-size modules with seeded random values, saved as checkpoints in the
public code's layouts, then exported by our exporters:
  weights/videosaur_demo.safetensors   VideoSAUR: DINOv2-S/14 at 196 px, 7 slots x 128, SlotMixer
                                       decoder (Lightning checkpoint -> export_videosaur.py)
  weights/predictor_demo.safetensors   C-JEPA predictor in the LIBERO-JEPA setting of docs/protocol.md §1.2:
                                       7 slots x 128, T_h 5, T_p 3, depth 6, 16 heads, MLP action
                                       encoder 7x4 -> 128, proprio 8, slot L2 norm, k = 3 random
                                       masking (Lightning-style dict -> export_predictor.py) They exercise every code path at real sizes and speeds; they do
not see objects. Deterministic for a given torch version and seed.

    python export/make_demo_weights.py --out weights
"""

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import export_predictor  # noqa: E402
import export_videosaur  # noqa: E402
from cjepa_ref import CJepaModel, PredictorConfig  # noqa: E402
from cjepa_ref import randomize_ as randomize_predictor_  # noqa: E402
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

    pcfg = PredictorConfig(num_slots=7, slot_dim=128, history=5, num_preds=3, depth=6, heads=16, mlp_dim=2048,
                           action_encoder="mlp", action_dim=7, action_block=4, action_mlp_hidden=128,
                           proprio=True, proprio_dim=8, slot_l2norm=True, mask_k=3, mask_mode="random")
    pred = CJepaModel(pcfg)
    randomize_predictor_(pred, a.seed + 1)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "predictor_demo.ckpt"
        torch.save({"state_dict": {"model." + k: v for k, v in pred.state_dict().items()}, "epoch": 0,
                    "global_step": 0}, ckpt)
        args = export_predictor.build_parser().parse_args(
            [str(ckpt), str(out / "predictor_demo.safetensors"), "--num-slots", "7", "--history", "5",
             "--heads", "16", "--action-block", "4", "--slot-l2norm", "--mask-k", "3", "--mask-mode", "random"])
        export_predictor.export(ckpt, out / "predictor_demo.safetensors", args)
    print(f"wrote {out / 'predictor_demo.safetensors'} (untrained, seed {a.seed + 1})")


if __name__ == "__main__":
    main()
