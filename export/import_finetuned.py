#!/usr/bin/env python3
"""Back to PyTorch: a libero-jepa predictor file (an export, or an `ljepa finetune` checkpoint)
as a state_dict that the C-JEPA module (tests/reference/cjepa_ref.py `CJepaModel`, the public code's
module tree and key names) loads with strict=True.

    python export/import_finetuned.py RUN/checkpoint.safetensors model.pt [--ema] [--inverse-dynamics inv.pt]

The file's `ljepa.config` gives the module configuration. Tensors are taken as they are stored
(the export keeps torch's names and shapes, e.g. the Conv1d weights [D, A, 1]); `ema.*` replaces
the live weights with --ema; `optim.*` (AdamW moments) are dropped; the inverse-dynamics head
(`inverse_dynamics.*`, an `nn.Sequential(Linear, GELU, Linear)`) is not part of the C-JEPA
module and goes to its own state_dict with --inverse-dynamics.

`--check INPUTS OUT` also runs the loaded module (float64, eval mode) on the tokens built from
INPUTS (slots [B,T,N,D], actions [B,T,A], proprio [B,T,P]) and writes its inference output
`pred` [B,T_p,S,D] to OUT, for the round-trip test against the Rust predictor.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference",)]
from cjepa_ref import CJepaModel, PredictorConfig  # noqa: E402

KIND = "cjepa_predictor"
INV_PREFIX = "inverse_dynamics."


def config_from_json(c: dict) -> PredictorConfig:
    """The Rust `CjepaConfig` JSON as the reference module's configuration."""
    return PredictorConfig(
        num_slots=c["num_slots"], slot_dim=c["slot_dim"], history=c["history"], num_preds=c["num_preds"],
        depth=c["depth"], heads=c["heads"], mlp_dim=c["mlp_dim"], dropout=c["dropout"], ln_eps=c["ln_eps"],
        action_encoder=c["action_encoder"], action_dim=c["action_dim"] or 7, action_block=c["action_block"] or 1,
        action_mlp_hidden=c.get("action_mlp_hidden") or 128, proprio=c["proprio"],
        proprio_dim=c["proprio_dim"] or 8, fac=c["fac"], slot_l2norm=c["slot_l2norm"],
        mask_k=c["masking"]["k"], mask_mode=c["masking"]["mode"])


def read(path: str | Path, use_ema: bool = False):
    """(config, C-JEPA state_dict, inverse-dynamics state_dict, metadata) of a libero-jepa file."""
    path = Path(path)
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if meta.get("ljepa.kind") != KIND:
        raise SystemExit(f"{path}: holds a `{meta.get('ljepa.kind')}`, not a `{KIND}`")
    cfg = config_from_json(json.loads(meta["ljepa.config"]))
    tensors = load_file(str(path))
    live = {k: v for k, v in tensors.items() if not k.startswith(("ema.", "optim."))}
    if use_ema:
        ema = {k[len("ema."):]: v for k, v in tensors.items() if k.startswith("ema.")}
        if not ema:
            raise SystemExit(f"{path}: holds no EMA weights (`ema.*`); it was not trained with --ema")
        live.update(ema)
    inv = {k[len(INV_PREFIX):]: v for k, v in live.items() if k.startswith(INV_PREFIX)}
    sd = {k: v for k, v in live.items() if not k.startswith(INV_PREFIX)}
    return cfg, sd, inv, meta


def load_model(path: str | Path, use_ema: bool = False, dtype=torch.float32):
    """The C-JEPA module with the file's weights, loaded strict=True; and the inverse-dynamics head
    (an nn.Sequential) or None."""
    cfg, sd, inv, _ = read(path, use_ema)
    model = CJepaModel(cfg)
    model.load_state_dict(sd, strict=True)
    head = None
    if inv:
        w1, w2 = inv["0.weight"], inv["2.weight"]
        head = torch.nn.Sequential(torch.nn.Linear(w1.shape[1], w1.shape[0]), torch.nn.GELU(),
                                   torch.nn.Linear(w2.shape[1], w2.shape[0]))
        head.load_state_dict(inv, strict=True)
        head = head.to(dtype)
    return model.to(dtype), head


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="libero-jepa predictor file (export or fine-tuning checkpoint)")
    ap.add_argument("out", help="output state_dict (.pt) of the C-JEPA module")
    ap.add_argument("--ema", action="store_true", help="take the EMA weights")
    ap.add_argument("--inverse-dynamics", help="also write the inverse-dynamics head's state_dict here")
    ap.add_argument("--check", nargs=2, metavar=("INPUTS", "OUT"),
                    help="run the loaded module on INPUTS (safetensors) and write its prediction to OUT")
    a = ap.parse_args(argv)
    cfg, sd, inv, meta = read(a.checkpoint, a.ema)
    model = CJepaModel(cfg)
    model.load_state_dict(sd, strict=True)  # the point of this script: the public module, strict
    torch.save(model.state_dict(), a.out)
    if a.inverse_dynamics:
        if not inv:
            raise SystemExit(f"{a.checkpoint}: holds no inverse-dynamics head")
        torch.save(inv, a.inverse_dynamics)
    step = json.loads(meta["ljepa.train"])["step"] if "ljepa.train" in meta else None
    print(f"{a.out}: {len(sd)} tensors (strict load OK){'' if step is None else f', step {step}'}"
          f"{', EMA weights' if a.ema else ''}")
    if a.check:
        x = {k: v.double() for k, v in load_file(a.check[0]).items()}
        m = model.double().eval()
        with torch.no_grad():
            tok = m.tokens(x["slots"], x.get("actions"), x.get("proprio"))
            th = x["slots"].shape[1]
            fa = None
            if cfg.fac:
                fa = m.encode_actions(x["future_actions"])
            pred = m.predictor.inference(tok, fa)
        save_file({"pred": pred.contiguous()}, a.check[1])


if __name__ == "__main__":
    main()
