"""Times one CEM plan (default 300 samples x 30 iterations x horizon 5, the public setting) through
`ljepa plan` and through the PyTorch reference of the public cost (tests/reference/plan_ref.py) in the same
run, and prints wall and CPU seconds of each and their ratio (docs/planning.md §6).

    python benches/bench_plan.py [--predictor weights/predictor_demo.safetensors] [--threads 2]

The host this project runs on is a shared 2-vCPU VM: compare the ratio of one run, not absolute
times across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from import_finetuned import load_model  # noqa: E402
from plan_ref import cem, plan_cost  # noqa: E402



def child_cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--predictor", default=str(ROOT / "weights/predictor_demo.safetensors"))
    ap.add_argument("--binary", default=str(ROOT / "target/release/ljepa"))
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--elites", type=int, default=30)
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the numbers here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, _ = load_model(a.predictor, dtype=torch.float32)
    model.eval()
    cfg = model.cfg
    g = torch.Generator().manual_seed(a.seed)
    n, d, w = cfg.num_slots, cfg.slot_dim, cfg.action_dim * cfg.action_block
    hist = {"slots": torch.randn(1, n, d, generator=g), "proprio": torch.randn(1, cfg.proprio_dim, generator=g),
            "actions": torch.randn(1, w, generator=g)}
    goal = {"slots": torch.randn(n, d, generator=g), "proprio": torch.randn(cfg.proprio_dim, generator=g)}
    if not cfg.proprio:
        hist.pop("proprio")
        goal.pop("proprio")
    tmp = Path(tempfile.mkdtemp(prefix="ljepa-bench-plan-"))
    save_file(hist, str(tmp / "history.safetensors"))
    save_file(goal, str(tmp / "goal.safetensors"))
    # ours, in f32 and bf16 (`ljepa plan --dtype`)
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    runs = {}
    for dtype in ["f32", "bf16"]:
        cmd = [a.binary, "plan", "--predictor", a.predictor, "--history", str(tmp / "history.safetensors"),
               "--goal", str(tmp / "goal.safetensors"), "--samples", str(a.samples), "--iterations", str(a.iterations),
               "--elites", str(a.elites), "--horizon", str(a.horizon), "--seed", str(a.seed), "--no-progress",
               "--dtype", dtype, "--out", str(tmp / f"plan_{dtype}.safetensors")]
        c0, t0 = child_cpu(), time.perf_counter()
        subprocess.run(cmd, check=True, env=env, stderr=subprocess.DEVNULL)
        runs[dtype] = {"wall_s": time.perf_counter() - t0, "cpu_s": child_cpu() - c0}
    ours, ours_bf16 = runs["f32"], runs["bf16"]
    # PyTorch reference, the same plan shape (its own noise stream)
    def cost_fn(c):
        with torch.inference_mode():
            cost, _ = plan_cost(model, hist["slots"], hist["actions"], hist.get("proprio"), goal["slots"],
                                goal.get("proprio"), c)
        return cost
    p0, t0 = time.process_time(), time.perf_counter()
    cem(cost_fn, a.horizon, w, a.samples, a.iterations, a.elites, 1.0, seed=a.seed)
    ref = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - p0}
    res = {"predictor": a.predictor, "plan": f"{a.samples}x{a.iterations}xH{a.horizon}", "threads": a.threads,
           "ljepa": ours, "ljepa_bf16": ours_bf16, "pytorch": ref, "ratio_wall": ref["wall_s"] / ours["wall_s"],
           "ratio_cpu": ref["cpu_s"] / ours["cpu_s"], "ratio_wall_bf16": ref["wall_s"] / ours_bf16["wall_s"],
           "ratio_cpu_bf16": ref["cpu_s"] / ours_bf16["cpu_s"], "load_average": os.getloadavg()}
    print(f"one plan {res['plan']} on {Path(a.predictor).name}, {a.threads} threads "
          f"(load average {res['load_average'][0]:.2f}: a shared host, compare the ratio)")
    print(f"| | wall s | CPU s |\n|---|---|---|\n| ljepa f32 | {ours['wall_s']:.1f} | {ours['cpu_s']:.1f} |\n"
          f"| ljepa bf16 | {ours_bf16['wall_s']:.1f} | {ours_bf16['cpu_s']:.1f} |\n"
          f"| PyTorch reference (f32) | {ref['wall_s']:.1f} | {ref['cpu_s']:.1f} |\n"
          f"| ratio PyTorch / ljepa f32 | {res['ratio_wall']:.2f}x | {res['ratio_cpu']:.2f}x |\n"
          f"| ratio PyTorch / ljepa bf16 | {res['ratio_wall_bf16']:.2f}x | {res['ratio_cpu_bf16']:.2f}x |")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
