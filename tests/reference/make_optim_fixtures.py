#!/usr/bin/env python3
"""Make the training-infrastructure parity fixtures with PyTorch.

    python tests/reference/make_optim_fixtures.py --out fixtures/train/tiny

Writes OUT/optim.safetensors (all numbers come from torch, CPU, float32 unless noted):
  adamw.init.<p>            parameters before the first step
  adamw.grad.<k>.<p>        the gradient given at step k (1-based); absent: p.grad is None
  adamw.after.<k>.<p>       parameters after step k
  adamw.exp_avg.<p>, adamw.exp_avg_sq.<p>   optimiser state after the last step
  clip.<case>.in.<g>, clip.<case>.out.<g>   gradients before/after torch.nn.utils.clip_grad_norm_
  sched.<name>              float64 lr sequences from torch's schedulers, lr of steps 0..T-1
and metadata `fixture` (JSON): the groups, the lr of each group at each step, the final step
count of each parameter, the clip cases (max_norm, returned total norm) and schedule settings.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
from safetensors.torch import save_file

STEPS = 3


def adamw_case(out: dict, meta: dict) -> None:
    g = torch.Generator().manual_seed(1234)
    shapes = {"w": (3, 4), "b": (4,), "s": (2, 3), "a": (5, 2)}
    params = {n: torch.nn.Parameter(torch.randn(*s, generator=g)) for n, s in shapes.items()}
    groups = [
        # The docs/protocol.md §4 defaults, like the predictor group.
        {"name": "base", "params": ["w", "b", "s"], "lr": 1e-3, "weight_decay": 0.01,
         "betas": (0.9, 0.999), "eps": 1e-8},
        # Everything different, so a setting taken from the wrong group shows.
        {"name": "action", "params": ["a"], "lr": 5e-2, "weight_decay": 0.1,
         "betas": (0.8, 0.95), "eps": 1e-6},
    ]
    opt = torch.optim.AdamW(
        [{"params": [params[p] for p in gr["params"]], "lr": gr["lr"],
          "weight_decay": gr["weight_decay"], "betas": gr["betas"], "eps": gr["eps"]} for gr in groups],
        foreach=False, fused=False, amsgrad=False,
    )
    for n, p in params.items():
        out[f"adamw.init.{n}"] = p.detach().clone()
    lrs = []
    for k in range(1, STEPS + 1):
        # A schedule-like change of lr between steps (per group).
        step_lrs = {gr["name"]: gr["lr"] * (0.5 ** (k - 1)) for gr in groups}
        for pg, gr in zip(opt.param_groups, groups):
            pg["lr"] = step_lrs[gr["name"]]
        lrs.append(step_lrs)
        for n, p in params.items():
            if n == "s" and k == 2:
                p.grad = None  # skipped by torch: no decay, no step count
                continue
            # Mixed magnitudes, including tiny gradients where eps matters.
            scale = 1e-6 if n == "b" else 1.0
            p.grad = torch.randn(p.shape, generator=g) * scale
            out[f"adamw.grad.{k}.{n}"] = p.grad.clone()
        opt.step()
        for n, p in params.items():
            out[f"adamw.after.{k}.{n}"] = p.detach().clone()
    steps = {}
    for n, p in params.items():
        st = opt.state[p]
        out[f"adamw.exp_avg.{n}"] = st["exp_avg"].clone()
        out[f"adamw.exp_avg_sq.{n}"] = st["exp_avg_sq"].clone()
        steps[n] = int(st["step"].item())
    meta["adamw"] = {
        "groups": [{**gr, "betas": list(gr["betas"])} for gr in groups],
        "lrs": lrs,
        "steps": steps,
        "n_steps": STEPS,
    }


def clip_case(out: dict, meta: dict) -> None:
    g = torch.Generator().manual_seed(99)
    cases = {}
    for case, max_norm in (("clipped", 1.5), ("unclipped", 1e3)):
        ps = {"g1": torch.nn.Parameter(torch.zeros(3, 4)), "g2": torch.nn.Parameter(torch.zeros(7))}
        for n, p in ps.items():
            p.grad = torch.randn(p.shape, generator=g) * 2.0
            out[f"clip.{case}.in.{n}"] = p.grad.clone()
        total = torch.nn.utils.clip_grad_norm_(list(ps.values()), max_norm)
        for n, p in ps.items():
            out[f"clip.{case}.out.{n}"] = p.grad.clone()
        cases[case] = {"max_norm": max_norm, "total_norm": float(total)}
    meta["clip"] = cases


def lr_sequence(make_sched, base: float, total: int) -> torch.Tensor:
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=base)
    sched = make_sched(opt)
    seq = []
    for _ in range(total):
        seq.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return torch.tensor(seq, dtype=torch.float64)


def schedule_case(out: dict, meta: dict) -> None:
    from torch.optim.lr_scheduler import ConstantLR, CosineAnnealingLR, LinearLR, SequentialLR

    total, warm = 50, 5
    out["sched.cosine"] = lr_sequence(lambda o: CosineAnnealingLR(o, T_max=total, eta_min=0.0), 2e-4, total)
    out["sched.cosine_warmup"] = lr_sequence(
        lambda o: SequentialLR(
            o,
            [LinearLR(o, start_factor=1.0 / (warm + 1), end_factor=1.0, total_iters=warm),
             CosineAnnealingLR(o, T_max=total - warm, eta_min=0.0)],
            milestones=[warm],
        ),
        1e-3, total,
    )
    out["sched.constant_warmup"] = lr_sequence(
        lambda o: LinearLR(o, start_factor=1.0 / (warm + 1), end_factor=1.0, total_iters=warm), 1e-3, total
    )
    out["sched.constant"] = lr_sequence(lambda o: ConstantLR(o, factor=1.0, total_iters=0), 2e-4, total)
    # The closed form the Rust side uses, as a sanity check of the fixture itself.
    closed = torch.tensor([2e-4 * (1 + math.cos(math.pi * t / total)) / 2 for t in range(total)], dtype=torch.float64)
    assert torch.allclose(closed, out["sched.cosine"], rtol=0, atol=1e-15), "torch's cosine is not the closed form?"
    meta["sched"] = {
        "total": total,
        "warmup": warm,
        "base": {"cosine": 2e-4, "cosine_warmup": 1e-3, "constant_warmup": 1e-3, "constant": 2e-4},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    torch.set_default_dtype(torch.float32)
    out: dict[str, torch.Tensor] = {}
    meta: dict = {"torch": torch.__version__}
    adamw_case(out, meta)
    clip_case(out, meta)
    schedule_case(out, meta)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "optim.safetensors"
    save_file({k: v.contiguous() for k, v in out.items()}, str(path), metadata={"fixture": json.dumps(meta)})
    print(f"wrote {path} ({len(out)} tensors)")


if __name__ == "__main__":
    main()
