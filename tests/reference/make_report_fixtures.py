#!/usr/bin/env python3
"""Tiny predictors for the report tests, matched to the tiny encoder's slots (3 slots x 16):
  predictor.safetensors        LIBERO-JEPA layout (MLP action encoder 7x4, proprio 8, slot L2 norm)
  predictor_linear.safetensors C-JEPA layout (linear action encoder 7x4, proprio), another seed
  predictor_d32.safetensors    slots of another encoder (D = 32)              -> must be refused
  predictor_block5.safetensors action token of 7x5 (frameskip 5, not 4)       -> must be refused

    python tests/reference/make_report_fixtures.py --out fixtures/report/tiny
"""

import argparse
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
import export_predictor  # noqa: E402
from cjepa_ref import CJepaModel, PredictorConfig, randomize_  # noqa: E402


def make(out: Path, name: str, seed: int, **kw):
    base = dict(num_slots=3, slot_dim=16, history=3, num_preds=2, depth=2, heads=2, mlp_dim=32,
                action_encoder="mlp", action_dim=7, action_block=4, action_mlp_hidden=16, proprio=True,
                proprio_dim=8, slot_l2norm=True, mask_k=1, mask_mode="random")
    base.update(kw)
    cfg = PredictorConfig(**base)
    model = CJepaModel(cfg)
    randomize_(model, seed)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / f"{name}.ckpt"
        torch.save({"state_dict": {"model." + k: v for k, v in model.state_dict().items()}, "global_step": 100 * seed},
                   ckpt)
        argv = [str(ckpt), str(out / f"{name}.safetensors"), "--num-slots", str(cfg.num_slots), "--history",
                str(cfg.history), "--heads", str(cfg.heads), "--action-block", str(cfg.action_block),
                "--mask-k", str(cfg.mask_k), "--mask-mode", cfg.mask_mode]
        if cfg.slot_l2norm:
            argv.append("--slot-l2norm")
        export_predictor.export(ckpt, out / f"{name}.safetensors", export_predictor.build_parser().parse_args(argv))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)
    make(out, "predictor", 1)
    make(out, "predictor_linear", 2, action_encoder="linear", slot_l2norm=False)
    make(out, "predictor_d32", 3, slot_dim=32, action_mlp_hidden=32, mlp_dim=64)
    make(out, "predictor_block5", 4, action_block=5)
    print(f"report fixtures written to {out}")


if __name__ == "__main__":
    main()
