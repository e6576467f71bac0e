#!/usr/bin/env python3
"""Recomputes an `ljepa report --dump-rollouts` run with NumPy/SciPy and compares every number.

cos@k: for each trajectory, the N x N cosine-distance matrix between target and predicted slots,
scipy's linear_sum_assignment, the mean matched cosine. Means and 95 % percentile-bootstrap
intervals use the same SplitMix64 resampling stream as src/report/stats.rs, reimplemented here
with Python integers. Exits non-zero (and prints the worst difference) when anything differs.

    python tests/reference/check_report_numpy.py OUT_DIR
"""

import json
import sys

import numpy as np
from safetensors.numpy import load_file
from scipy.optimize import linear_sum_assignment

M64 = (1 << 64) - 1


class SplitMix64:
    def __init__(self, seed):
        self.s = seed & M64

    def next(self):
        self.s = (self.s + 0x9E3779B97F4A7C15) & M64
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)

    def below(self, n):
        return ((self.next() >> 32) * n) >> 32


def bootstrap(values, resamples, seed):
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    rng = SplitMix64(seed)
    means = np.array([v[[rng.below(n) for _ in range(n)]].mean() for _ in range(resamples)])
    means.sort()
    return {"mean": v.mean(), "lo": np.percentile(means, 2.5), "hi": np.percentile(means, 97.5)}


def matched_cos(target, pred):
    out = []
    for t, p in zip(target, pred):
        tn = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-8)
        pn = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-8)
        cost = 1.0 - tn @ pn.T
        r, c = linear_sum_assignment(cost)
        out.append(float((1.0 - cost[r, c]).mean()))
    return np.array(out)


def main(out_dir):
    rep = json.load(open(f"{out_dir}/report.json"))
    roll = {k: v.astype(np.float64) for k, v in load_file(f"{out_dir}/rollouts.safetensors").items()}
    cfg = rep["config"]
    seed, resamples, horizons = cfg["seed"], cfg["bootstrap_resamples"], cfg["horizons"]
    tgt = roll["targets"]
    worst = 0.0

    def cmp(a, b, what):
        nonlocal worst
        d = float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))
        worst = max(worst, d)
        if d > 1e-5:
            print(f"MISMATCH {what}: {d:.3e}")

    per = {"persistence": {k: matched_cos(tgt[:, k - 1], roll["persistence"][:, k - 1]) for k in horizons}}
    for k in horizons:
        cmp(per["persistence"][k], rep["per_trajectory"]["persistence"][str(k)], f"persistence k={k}")
    for ci, ck in enumerate(rep["checkpoints"]):
        name = ck["name"]
        vals = {c: {k: matched_cos(tgt[:, k - 1], roll[f"{name}/{c}"][:, k - 1]) for k in horizons}
                for c in ("gt", "zero", "random", "shuffled")}
        for c in vals:
            for k in horizons:
                cmp(vals[c][k], rep["per_trajectory"]["checkpoints"][name][c][str(k)], f"{name} {c} k={k}")
        for hi, k in enumerate(horizons):
            tag = (ci << 32) | (hi << 8)
            base = (seed * 1000003) & M64
            want = {
                "gt": bootstrap(vals["gt"][k], resamples, base + tag),
                "zero": bootstrap(vals["zero"][k], resamples, base + tag + 1),
                "random": bootstrap(vals["random"][k], resamples, base + tag + 2),
                "shuffled": bootstrap(vals["shuffled"][k], resamples, base + tag + 3),
                "delta_zero": bootstrap(vals["gt"][k] - vals["zero"][k], resamples, base + tag + 4),
                "delta_random": bootstrap(vals["gt"][k] - vals["random"][k], resamples, base + tag + 5),
                "delta_shuffled": bootstrap(vals["gt"][k] - vals["shuffled"][k], resamples, base + tag + 6),
                "persistence": bootstrap(per["persistence"][k], resamples, base + tag + 7),
            }
            got = next(r["estimates"] for r in rep["results"] if r["checkpoint"] == name and r["horizon"] == k)
            for key, w in want.items():
                for f in ("mean", "lo", "hi"):
                    cmp(w[f], got[key][f], f"{name} k={k} {key}.{f}")
    print(f"report numbers vs NumPy/SciPy: max abs difference {worst:.3e}")
    return 0 if worst <= 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
