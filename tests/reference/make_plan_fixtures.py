"""Fixtures of the planning cost (docs/planning.md §5): for full-size predictors, random
histories, goals and candidate sequences, and what tests/reference/plan_ref.py computes for them in
float64 (the sequence and the cost), for every rollout variant the Rust side offers.

    python tests/reference/make_plan_fixtures.py --out fixtures/full_plan [--predictor NAME=PATH ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from pathlib import Path

import torch
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
from import_finetuned import load_model  # noqa: E402
from plan_ref import plan_cost  # noqa: E402

DEFAULT = {
    "pusht": ROOT / "fixtures/full/predictor/pusht/predictor.safetensors",
    "libero": ROOT / "fixtures/full/predictor/libero/predictor.safetensors",
}
# (case, T_h, H, mode, extra)
CASES = [
    ("public_h1", 1, 5, "replace", True),
    ("public_h2", 2, 5, "replace", True),
    ("keep_h3", 3, 4, "keep", True),
    ("last_action_h1", 1, 5, "replace", False),
]
K = 6
# float32 comparisons need matchings with a margin; with slot L2 normalisation the relative
# margins are small at D = 128, so those models are compared in float64 only (as the rollout
# fixtures of make_predictor_fixtures.py are) and need only a float64 margin
MIN_GAP = {False: 1e-4, True: 1e-8}


def goal_gap(seq, goal, n, l2):
    from cjepa_ref import assignment_gap
    from scipy.optimize import linear_sum_assignment
    g = torch.nn.functional.normalize(goal, dim=-1) if l2 else goal
    gaps = []
    for b in range(seq.shape[0]):
        cost = ((g[:, None] - seq[b, -1, :n][None]) ** 2).sum(-1).numpy()
        _, col = linear_sum_assignment(cost)
        gaps.append(assignment_gap(cost, col))
    return min(gaps)


def make(name: str, path: Path, out: Path, seed: int) -> dict:
    model, _ = load_model(path, dtype=torch.float64)
    model.eval()
    model32, _ = load_model(path, dtype=torch.float32)
    model32.eval()
    cfg = model.cfg
    n, d, a = cfg.num_slots, cfg.slot_dim, cfg.action_dim * cfg.action_block
    g = torch.Generator().manual_seed(seed)
    tensors, meta = {}, {}
    for case, th, h, mode, extra in CASES:
        if th > cfg.history:
            continue
        for _attempt in range(200):
            x = {
                "history_slots": torch.randn(th, n, d, generator=g, dtype=torch.float64) * 0.7 + 0.3,
                "history_actions": torch.randn(th, a, generator=g, dtype=torch.float64),
                "history_proprio": torch.randn(th, cfg.proprio_dim, generator=g, dtype=torch.float64),
                "goal_slots": torch.randn(n, d, generator=g, dtype=torch.float64) * 0.7 + 0.3,
                "goal_proprio": torch.randn(cfg.proprio_dim, generator=g, dtype=torch.float64),
                "candidates": torch.randn(K, h, a, generator=g, dtype=torch.float64),
            }
            gaps = []
            with torch.no_grad():
                cost, seq = plan_cost(model, x["history_slots"], x["history_actions"], x["history_proprio"],
                                      x["goal_slots"], x["goal_proprio"], x["candidates"], mode, extra, gaps=gaps)
            # near-tied matchings may legitimately flip in float32: redraw
            mg = MIN_GAP[cfg.slot_l2norm]
            if min(gaps + [1.0]) > mg and goal_gap(seq, x["goal_slots"], n, cfg.slot_l2norm) > mg:
                break
        else:
            raise RuntimeError(f"{name} {case}: could not draw inputs without near-tied matchings")
        # float64 inputs: at full size with random weights the rollout amplifies the rounding of
        # float32 inputs about 1e4-fold (2e-4 in the cost), so the float64 comparison needs the
        # exact float64 inputs; the float32 comparison is against the same reference run in
        # float32 on the float32-rounded inputs
        for k, v in x.items():
            tensors[f"{case}/{k}"] = v.contiguous()
        tensors[f"{case}/cost"] = cost.contiguous()
        tensors[f"{case}/sequence"] = seq.contiguous()
        x32 = {k: v.float() for k, v in x.items()}
        with torch.no_grad():
            c32, s32 = plan_cost(model32, x32["history_slots"], x32["history_actions"], x32["history_proprio"],
                                 x32["goal_slots"], x32["goal_proprio"], x32["candidates"], mode, extra)
        tensors[f"{case}/cost_f32"] = c32.contiguous()
        tensors[f"{case}/sequence_f32"] = s32.contiguous()
        meta[case] = {"history": th, "horizon": h, "mode": mode, "extra": extra, "float32_margin": not cfg.slot_l2norm}
    (out / name).mkdir(parents=True, exist_ok=True)
    (out / name / "predictor.txt").write_text(str(path) + "\n")
    save_file(tensors, str(out / name / "plan.safetensors"), metadata={"cases": json.dumps(meta)})
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--predictor", action="append", default=[], help="NAME=PATH (default: pusht, libero)")
    ap.add_argument("--seed", type=int, default=17)
    a = ap.parse_args(argv)
    preds = dict(p.split("=", 1) for p in a.predictor) if a.predictor else DEFAULT
    torch.set_num_threads(1)
    for name, path in preds.items():
        # a seed of its own per model name, so a model's fixture does not depend on the others
        meta = make(name, Path(path), a.out, a.seed + zlib.crc32(name.encode()) % 1000)
        print(name, "->", a.out / name, sorted(meta))


if __name__ == "__main__":
    main()
