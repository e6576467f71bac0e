"""Why persistence is hard to beat: cos@k of a predictor and of persistence, split into the
slots that stay still and the slots that move.

Reads the `rollouts.safetensors` that `ljepa report --dump-rollouts` writes (targets [N,K,S,D],
persistence, and `<checkpoint>/<condition>` rollouts). For every trajectory and horizon k, the
last history frame (persistence) is Hungarian-matched to the ground truth on 1 − cos, as
`report` does; a ground-truth slot is *still* when its matched persistence slot has cosine ≥
--still (it is the same vector as in the last history frame), else *moving*. The predictor's
slots are matched to the ground truth the same way, and each group's mean cosine is reported
for both, with the share of still slots and the cos@k a predictor would reach by copying the
still slots and predicting the moving ones as well as this one does ("copy-still").

    python demo/analyse_persistence.py out/pretrain/report/rollouts.safetensors \
        --checkpoint checkpoint --out out/pretrain/report/persistence_split.md
"""

import argparse
import json
import os
import sys

import numpy as np
from safetensors.numpy import load_file
from scipy.optimize import linear_sum_assignment


def unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def matched_cos(pred, target):
    """Per ground-truth slot, the cosine of the prediction slot matched to it (1 − cos costs)."""
    c = unit(pred) @ unit(target).T  # [S_pred, S_target]
    rows, cols = linear_sum_assignment(1.0 - c)
    out = np.empty(target.shape[0])
    out[cols] = c[rows, cols]
    return out


def split(rollouts, checkpoint, condition, still, horizons):
    if "targets" not in rollouts or "persistence" not in rollouts:
        sys.exit("error: the file has no `targets`/`persistence` (was it written by `report --dump-rollouts`?)")
    key = f"{checkpoint}/{condition}"
    if key not in rollouts:
        names = sorted({k.split('/')[0] for k in rollouts if "/" in k})
        sys.exit(f"error: no rollout `{key}`; checkpoints in the file: {', '.join(names)}")
    tgt, pers, pred = rollouts["targets"], rollouts["persistence"], rollouts[key]
    if not (tgt.shape == pers.shape == pred.shape):
        sys.exit(f"error: shapes differ: targets {tgt.shape}, persistence {pers.shape}, {key} {pred.shape}")
    n, kmax = tgt.shape[:2]
    rows = []
    for k in horizons:
        if not 1 <= k <= kmax:
            sys.exit(f"error: horizon {k} outside 1..{kmax}")
        p_cos, g_cos = [], []
        for i in range(n):
            p_cos.append(matched_cos(pers[i, k - 1], tgt[i, k - 1]))
            g_cos.append(matched_cos(pred[i, k - 1], tgt[i, k - 1]))
        p_cos, g_cos = np.stack(p_cos), np.stack(g_cos)  # [N, S]
        is_still = p_cos >= still
        # an empty group has no mean: None (null in the JSON, which has no NaN)
        mean = lambda a, m: float(a[m].mean()) if m.any() else None
        rows.append({
            "k": k,
            "still_share": float(is_still.mean()),
            "persistence": {"all": float(p_cos.mean()), "still": mean(p_cos, is_still), "moving": mean(p_cos, ~is_still)},
            "predictor": {"all": float(g_cos.mean()), "still": mean(g_cos, is_still), "moving": mean(g_cos, ~is_still)},
            "copy_still": float(np.where(is_still, p_cos, g_cos).mean()),
        })
    return {"trajectories": int(n), "checkpoint": checkpoint, "condition": condition, "still_threshold": still, "horizons": rows}


def markdown(r):
    lines = [
        f"cos@k by ground-truth slot group, `{r['checkpoint']}` ({r['condition']} actions), {r['trajectories']} trajectories;",
        f"still = matched persistence cosine ≥ {r['still_threshold']}. Slots matched on 1 − cos as `report` does.",
        "",
        "| k | still share | persistence: all / still / moving | predictor: all / still / moving | copy-still |",
        "|---|---|---|---|---|",
    ]
    v = lambda x: "–" if x is None else f"{x:.3f}"
    f = lambda d: f"{v(d['all'])} / {v(d['still'])} / {v(d['moving'])}"
    for h in r["horizons"]:
        lines.append(f"| {h['k']} | {h['still_share']:.2f} | {f(h['persistence'])} | {f(h['predictor'])} | {h['copy_still']:.3f} |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rollouts", help="rollouts.safetensors of `ljepa report --dump-rollouts`")
    ap.add_argument("--checkpoint", required=True, help="the checkpoint's name in the report")
    ap.add_argument("--condition", default="gt", choices=["gt", "zero", "random", "shuffled"])
    ap.add_argument("--still", type=float, default=0.95, help="persistence cosine at which a slot counts as still")
    ap.add_argument("--horizons", default="1,3,5,10")
    ap.add_argument("--out", help="also write this markdown file (and its .json beside it)")
    a = ap.parse_args()
    if not os.path.exists(a.rollouts):
        sys.exit(f"error: {a.rollouts}: no such file")
    try:
        rollouts = load_file(a.rollouts)
    except Exception as e:  # a truncated or foreign file
        sys.exit(f"error: {a.rollouts}: not a readable safetensors file ({e})")
    horizons = [int(h) for h in a.horizons.split(",")]
    r = split(rollouts, a.checkpoint, a.condition, a.still, horizons)
    md = markdown(r)
    print(md, end="")
    if a.out:
        base = os.path.splitext(a.out)[0]
        for path, text in [(a.out, md), (base + ".json", json.dumps(r, indent=1) + "\n")]:
            tmp = path + ".tmp"
            with open(tmp, "w") as fh:
                fh.write(text)
            os.replace(tmp, path)


if __name__ == "__main__":
    main()
