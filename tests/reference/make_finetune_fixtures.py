#!/usr/bin/env python3
"""Fixtures of `ljepa finetune`: a tiny predictor for the tiny encoder's slots, and float64
gradients of every loss configuration (tests/reference/finetune_ref.py) for the Rust parity test.

    python tests/reference/make_finetune_fixtures.py --size tiny --out fixtures/finetune/tiny
    python tests/reference/make_finetune_fixtures.py --size full --out fixtures/full/finetune \
        --predictor weights/predictor_demo_untrained.safetensors

OUT/predictor.safetensors  tiny: made here (3 slots x 16, the tiny encoder's layout: MLP action
                           encoder 7x4, proprio 8, slot L2 norm, k = 1 random) through
                           export_predictor.py; full: a copy of --predictor (the demo weights)
OUT/inv.safetensors        an inverse-dynamics head (inverse_dynamics.{0,2}.*, hidden INV_HIDDEN)
OUT/<config>/inputs.safetensors  slots [B,T,N,D], actions [B,T,A], proprio [B,T,P] (float32
                           values), masked [k], perm [B] (the contrastive derangement)
OUT/<config>/grads.safetensors   float64: loss.<term>, loss.total, grad.<param> of the total
OUT/<config>/dropout.safetensors the same batch with dropout on: dropmask.<i> (0/1 keep masks, in
                           the order the forwards take them) and float64 loss.* / grad.* as above
OUT/configs.json           each configuration's loss settings and FAC flag
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import save_file
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
import export_predictor  # noqa: E402
from cjepa_ref import CJepaModel, PredictorConfig, assignment_gap, randomize_  # noqa: E402
from finetune_ref import losses  # noqa: E402
from import_finetuned import load_model  # noqa: E402

INV_HIDDEN = {"tiny": 12, "full": 256}
BATCH = {"tiny": 4, "full": 4}
# Relative margin every Hungarian matching must have (cjepa_ref.assignment_gap): float32 rounding
# must not pick the other matching. At D = 128 with L2-normalised targets margins are small, so
# the full-size F32 check is looser (the F64 one is the parity check).
MIN_GAP = {"tiny": 1e-4, "full": 1e-6}
BASE = {"pred_loss": "hmse", "contrastive": 0.0, "margin": 0.5, "inverse_dynamics": 0.0}
CONFIGS = {
    "hmse": ({}, False, True),
    "mse": ({"pred_loss": "mse"}, False, True),
    "contrastive": ({"contrastive": 0.1}, False, True),
    "inverse_dynamics": ({"inverse_dynamics": 0.05}, False, True),
    "fac": ({}, True, True),
    "no_mask": ({}, False, False),
}


def tiny_predictor(out: Path) -> None:
    cfg = PredictorConfig(num_slots=3, slot_dim=16, history=3, num_preds=2, depth=2, heads=4, mlp_dim=32,
                          action_encoder="mlp", action_dim=7, action_block=4, action_mlp_hidden=24, proprio=True,
                          proprio_dim=8, slot_l2norm=True, mask_k=1, mask_mode="random")
    model = CJepaModel(cfg)
    randomize_(model, 7)
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "tiny.ckpt"
        torch.save({"state_dict": {"model." + k: v for k, v in model.state_dict().items()}, "epoch": 0}, ck)
        args = export_predictor.build_parser().parse_args(
            [str(ck), str(out), "--num-slots", "3", "--history", "3", "--heads", "4", "--action-block", "4",
             "--slot-l2norm", "--mask-k", "1", "--mask-mode", "random"])
        export_predictor.export(ck, out, args)


def inv_head(d: int, hidden: int, a: int, g: torch.Generator) -> torch.nn.Sequential:
    head = torch.nn.Sequential(torch.nn.Linear(2 * d, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, a))
    with torch.no_grad():
        for p in head.parameters():
            p.copy_(torch.randn(p.shape, generator=g) / (p.shape[-1] ** 0.5 if p.dim() == 2 else 10.0))
    return head


def gradients(model, head, total, terms, loss_cfg, name) -> dict:
    """Backward of `total`: loss.* values and grad.* of every parameter (float64)."""
    total.backward()
    grads = {"loss.total": total.detach()}
    grads.update({f"loss.{k}": v.detach() for k, v in terms.items()})
    for k, p in model.named_parameters():
        assert p.grad is not None, f"{name}: no gradient for {k}"
        grads[f"grad.{k}"] = p.grad.detach().clone()
    if loss_cfg["inverse_dynamics"] > 0:
        for k, p in head.named_parameters():
            grads[f"grad.inverse_dynamics.{k}"] = p.grad.detach().clone()
    return grads


def make(size: str, out: Path, predictor: Path | None, seed: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if size == "tiny":
        tiny_predictor(out / "predictor.safetensors")
    else:
        shutil.copyfile(predictor, out / "predictor.safetensors")
    model, _ = load_model(out / "predictor.safetensors", dtype=torch.float64)
    model.eval()
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    d, n, a = cfg.slot_dim, cfg.num_slots, cfg.action_dim * cfg.action_block
    head = inv_head(d, INV_HIDDEN[size], a, g)
    save_file({f"inverse_dynamics.{k}": v.float().contiguous() for k, v in head.state_dict().items()},
              str(out / "inv.safetensors"))
    head = head.double()
    b, t = BATCH[size], cfg.history + cfg.num_preds
    meta = {}
    for ci, (name, (over, fac, mask)) in enumerate(CONFIGS.items()):
        loss_cfg = {**BASE, **over}
        model.cfg.fac = fac
        model.predictor.cfg.fac = fac
        for _attempt in range(100):
            x = {"slots": torch.randn(b, t, n, d, generator=g) * 0.7 + 0.3,
                 "actions": torch.randn(b, t, a, generator=g),
                 "proprio": torch.randn(b, t, cfg.proprio_dim, generator=g)}
            masked = torch.randperm(n, generator=g)[:cfg.mask_k].tolist() if mask else []
            order = torch.randperm(b, generator=g)
            perm = torch.empty(b, dtype=torch.long)
            perm[order] = torch.roll(order, 1)  # a random single-cycle derangement
            xd = {k: v.double() for k, v in x.items()}
            model.zero_grad()
            head.zero_grad()
            if loss_cfg["contrastive"] > 0:
                # The margin of the fixture is set from the data so that the hinge is active for
                # every sample (with random weights ‖z̄(a) − z̄(a′)‖ may exceed the paper's 0.5,
                # and an inactive hinge has no gradient to compare).
                with torch.no_grad():
                    th = cfg.history
                    zp = model.predictor(model.tokens(xd["slots"], xd["actions"], xd["proprio"])[:, :th], masked)
                    zn = model.predictor(model.tokens(xd["slots"], xd["actions"][perm], xd["proprio"])[:, :th], masked)
                    dist = ((zp[:, th, :n].mean(1) - zn[:, th, :n].mean(1)) ** 2).sum(-1).sqrt()
                loss_cfg["margin"] = float(torch.tensor(1.5 * dist.max().item() + 0.05).float())
            total, terms = losses(model, head, xd["slots"], xd["actions"], xd["proprio"], masked, perm, loss_cfg)
            # no near-tied matching (float32 rounding could pick the other one) ...
            with torch.no_grad():
                tok = model.tokens(xd["slots"], xd["actions"], xd["proprio"])
                fa = tok[:, cfg.history:, -1] if fac else None
                pred = model.predictor(tok[:, :cfg.history], masked, fa)
                fut, tgt = pred[:, cfg.history:, :n], tok[:, cfg.history:, :n]
                gaps = []
                for i in range(b):
                    for j in range(cfg.num_preds):
                        cost = ((fut[i, j, :, None] - tgt[i, j, None]) ** 2).sum(-1).numpy()
                        gaps.append(assignment_gap(cost, linear_sum_assignment(cost)[1]))
            # ... and, for the contrastive case, an active hinge (else its gradient is zero)
            active = "contrast" not in terms or terms["contrast"].item() > 0
            if min(gaps) > MIN_GAP[size] and active:
                break
        else:
            raise RuntimeError(f"{name}: no inputs without near-tied matchings")
        grads = gradients(model, head, total, terms, loss_cfg, name)
        # the same batch with dropout on (its own generator: the inputs above stay as they were)
        gd = torch.Generator().manual_seed(seed + 1000 + ci)
        seq = (cfg.history + cfg.num_preds) * cfg.tokens_per_frame
        shapes = [(b, cfg.heads, seq, seq), (b, seq, cfg.mlp_dim), (b, seq, d)] * cfg.depth
        forwards = 2 if loss_cfg["contrastive"] > 0 else 1
        masks = [(torch.rand(sh, generator=gd) >= cfg.dropout).double() for sh in shapes * forwards]
        model.zero_grad()
        head.zero_grad()
        total_d, terms_d = losses(model, head, xd["slots"], xd["actions"], xd["proprio"], masked, perm, loss_cfg,
                                  masks=masks)
        drop = gradients(model, head, total_d, terms_d, loss_cfg, name)
        drop.update({f"dropmask.{i}": m.float() for i, m in enumerate(masks)})
        sub = out / name
        sub.mkdir(exist_ok=True)
        save_file({**{k: v.contiguous() for k, v in x.items()},
                   "masked": torch.tensor(masked, dtype=torch.float32),
                   "perm": perm.float()}, str(sub / "inputs.safetensors"))
        save_file({k: v.contiguous().reshape(v.shape) for k, v in grads.items()}, str(sub / "grads.safetensors"))
        save_file({k: v.contiguous().reshape(v.shape) for k, v in drop.items()}, str(sub / "dropout.safetensors"))
        meta[name] = {"loss": loss_cfg, "fac": fac}
        print(f"  {name}: " + ", ".join(f"{k} {v.item():.5f}" for k, v in terms.items())
              + f", min matching gap {min(gaps):.2e}; with dropout: "
              + ", ".join(f"{k} {v.item():.5f}" for k, v in terms_d.items()))
    (out / "configs.json").write_text(json.dumps({"inv_hidden": INV_HIDDEN[size], "configs": meta}, indent=1) + "\n")
    print(f"finetune fixtures ({size}) written to {out}")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=["tiny", "full"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--predictor", help="full size: the predictor to take (the demo weights)")
    ap.add_argument("--seed", type=int, default=5)
    a = ap.parse_args(argv)
    if a.size == "full" and not a.predictor:
        ap.error("--size full needs --predictor")
    torch.manual_seed(a.seed)
    make(a.size, Path(a.out), Path(a.predictor) if a.predictor else None, a.seed)


if __name__ == "__main__":
    main()
