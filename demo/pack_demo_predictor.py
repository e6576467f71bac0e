#!/usr/bin/env python3
"""The demo predictor's trained tensors, for committing: the live weights of an `ljepa finetune`
checkpoint (the weights `report` scores) in float16, with the run's record in the metadata.
demo/make_demo_weights.py widens them back and exports weights/predictor_demo.safetensors
from them, so that the "pretrained checkpoint" of the demo is made like every other export.

    python demo/pack_demo_predictor.py RUN/checkpoint.safetensors \
        --report REPORT/report.json --out weights/predictor_demo_trained.safetensors

(`just demo-predictor` runs the whole pretraining; docs/models.md §3.8.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from import_finetuned import read  # noqa: E402
from ljepa_format import ExportError, atomic_save_file, sha256_file  # noqa: E402

# What the packed file says it is (its safetensors metadata); make_demo_weights.py insists on it.
TRAINED_KIND = "cjepa_demo_trained"


def pack(ckpt: Path, out: Path, report: Path | None) -> dict:
    cfg, sd, inv, meta = read(ckpt)
    if inv:
        raise ExportError(f"{ckpt}: trained an inverse-dynamics head; the demo predictor is the C-JEPA module alone")
    train = json.loads(meta.get("ljepa.train", "null") or "null")
    if train is None:
        raise ExportError(f"{ckpt}: not an `ljepa finetune` checkpoint (no ljepa.train in its metadata)")
    record = {
        "checkpoint": ckpt.name, "checkpoint_sha256": sha256_file(ckpt),
        "config": json.loads(meta["ljepa.config"]), "source": json.loads(meta.get("ljepa.source", "null")),
        "step": train["step"], "seed": train["seed"], "train_config": train["train_config"],
        "loop_settings": train["loop_settings"], "inputs": train["inputs"], "data_stats": train["data_stats"],
    }
    if report is not None:
        rep = json.loads(report.read_text())
        record["report"] = {"file": report.name, "sha256": sha256_file(report), "inputs": rep.get("inputs"),
                            "config": rep.get("config")}
    tensors = {}
    for k, v in sorted(sd.items()):
        h = v.detach().to(torch.float16).contiguous()
        if not torch.isfinite(h).all():
            raise ExportError(f"{ckpt}: {k} does not fit float16")
        tensors[k] = h
    atomic_save_file(tensors, out, {"ljepa.kind": TRAINED_KIND, "ljepa.training": json.dumps(record, sort_keys=True)})
    return record


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--report", type=Path, help="the report.json that measured it (recorded by hash)")
    a = ap.parse_args(argv)
    try:
        rec = pack(a.checkpoint, a.out, a.report)
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({sha256_file(a.out)[:12]}): step {rec['step']} of {a.checkpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
