#!/usr/bin/env python3
"""Fine-tuning steps/s of the PyTorch reference (tests/reference/finetune_ref.py on the C-JEPA module,
stock torch modules with dropout on, torch.optim.AdamW with two groups, an EMA), the same step
as examples/finetune_bench.rs, for the Rust/PyTorch ratio:

    python benches/bench_finetune.py weights/predictor_demo.safetensors --batch 64 --variant v6e --threads 2
"""

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from finetune_ref import losses  # noqa: E402
from import_finetuned import load_model  # noqa: E402


def make_step(predictor, batch=64, variant="v6e", bf16=False):
    """The step as a closure (no arguments; returns (loss, grad norm)), on a fixed random batch."""
    torch.manual_seed(0)
    model, _ = load_model(predictor)
    model.train()
    c = model.cfg
    d, n, act = c.slot_dim, c.num_slots, c.action_dim * c.action_block
    inv = None
    if variant == "v6f":
        inv = torch.nn.Sequential(torch.nn.Linear(2 * d, 256), torch.nn.GELU(), torch.nn.Linear(256, act))
    loss_cfg = {"pred_loss": "hmse", "margin": 0.5, "contrastive": 0.1 if variant == "v6e" else 0.0,
                "inverse_dynamics": 0.05 if variant == "v6f" else 0.0}
    act_params = list(model.action_encoder.parameters())
    ids = {id(p) for p in act_params}
    rest = [p for p in model.parameters() if id(p) not in ids] + (list(inv.parameters()) if inv else [])
    opt = torch.optim.AdamW([{"params": rest, "lr": 2e-4}, {"params": act_params, "lr": 1e-3}],
                            weight_decay=0.01)
    ema = [p.detach().clone() for p in model.parameters()]
    t = c.history + c.num_preds
    slots = torch.randn(batch, t, n, d)
    actions = torch.randn(batch, t, act)
    proprio = torch.randn(batch, t, c.proprio_dim)

    def step():
        masked = torch.randperm(n)[:c.mask_k].tolist()
        order = torch.randperm(batch)
        perm = torch.empty(batch, dtype=torch.long)
        perm[order] = torch.roll(order, 1)
        # bf16 autocast: what a PyTorch user turns on for speed (oneDNN's AMX kernels for the
        # matmuls, f32 master weights and optimiser), around the forward and the loss only
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        with ctx:
            total, _ = losses(model, inv, slots, actions, proprio, masked, perm, loss_cfg)
        total = total.float()
        opt.zero_grad()
        total.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), float("inf"))
        opt.step()
        with torch.no_grad():
            for e, p in zip(ema, model.parameters()):
                e.mul_(0.996).add_(p, alpha=0.004)
        return total.item(), float(gn)

    return step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("predictor")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--variant", choices=["v6b", "v6e", "v6f"], default="v6e")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16", action="store_true", help="under torch.autocast(\"cpu\", bfloat16)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    step = make_step(a.predictor, a.batch, a.variant, a.bf16)
    times = []
    for i in range(a.steps + 1):
        t0 = time.perf_counter()
        loss, gn = step()
        dt = time.perf_counter() - t0
        print(f"step {i}: {dt:.3f} s, loss {loss:.4f}, grad norm {gn:.3f}", file=sys.stderr)
        if i > 0:
            times.append(dt)
    mean = sum(times) / len(times)
    print(f"torch {'bf16 autocast ' if a.bf16 else ''}{a.variant} batch {a.batch}: {1 / mean:.3f} steps/s ({mean:.3f} s/step over {len(times)} steps, "
          f"threads {torch.get_num_threads()}, torch {torch.__version__})")


if __name__ == "__main__":
    main()
