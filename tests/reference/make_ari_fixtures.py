#!/usr/bin/env python3
"""Adjusted Rand index cases scored by scikit-learn's adjusted_rand_score, for tests/eval_ari.rs.

    python tests/reference/make_ari_fixtures.py --out fixtures/ari/cases.json

Three kinds of case:
- "ari": two labelings and adjusted_rand_score(labels_true, labels_pred): random ones of many
  sizes and cluster counts, and the degenerate ones scikit-learn special-cases;
- "fg": one frame, a true mask [H, W] (0 = background) and per-slot masks [N, H, W]; the value is
  adjusted_rand_score over the foreground pixels, the predicted label being numpy.argmax over the
  slots (first maximum on ties);
- "frames": T such frames and the mean of their values.
Mask values are multiples of 2^-20 (of 1/8, for ties), stored as the integers they are multiples
of (`slot_masks` times `mask_scale` = 2^-20 is the mask), so that float32 holds them exactly and
the arg-max cannot depend on a rounding.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import sklearn
from sklearn.metrics import adjusted_rand_score


def ari(t, p) -> float:
    return float(adjusted_rand_score(np.asarray(t), np.asarray(p)))


def fg_ari(true_mask: np.ndarray, slot_masks: np.ndarray) -> float:
    fg = true_mask != 0
    pred = np.argmax(slot_masks, axis=0)
    return ari(true_mask[fg], pred[fg])


MASK_SCALE = 2.0**-20


def quantised(rng, shape, ties: bool) -> np.ndarray:
    if ties:
        return rng.integers(0, 8, shape) / 8.0
    return rng.integers(0, 2**20, shape) * MASK_SCALE


def numerators(masks: np.ndarray) -> list:
    q = masks / MASK_SCALE
    assert np.all(q == np.round(q)) and np.all(np.abs(q) < 2**24), "masks must be exact in float32"
    return q.astype(np.int64).ravel().tolist()


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)

    labelings = []
    # degenerate and textbook cases (scikit-learn's documentation has the last four)
    labelings += [
        ("empty", [], []),
        ("one point", [5], [7]),
        ("one cluster both sides", [0, 0, 0, 0], [1, 1, 1, 1]),
        ("all singletons both sides", [0, 1, 2, 3], [3, 2, 1, 0]),
        ("one cluster vs singletons", [0, 0, 0, 0], [0, 1, 2, 3]),
        ("singletons vs one cluster", [0, 1, 2, 3], [0, 0, 0, 0]),
        ("renamed labels", [0, 0, 1, 1, 2], [9, 9, 4, 4, 1]),
        ("split cluster", [0, 0, 1, 1], [0, 0, 1, 2]),
        ("merged clusters", [0, 0, 1, 2], [0, 0, 1, 1]),
        ("discordant", [0, 0, 1, 1], [0, 1, 0, 1]),
        ("sparse label values", [1000, 1000, 7, 255, 255, -3], [-1, -1, 2, 2, 40000, 40000]),
        ("two points apart vs together", [0, 1], [0, 0]),
    ]
    for n in [2, 3, 5, 10, 31, 100, 500, 2000]:
        for kt, kp in [(1, 3), (2, 2), (3, 7), (7, 7), (10, 4)]:
            t = rng.integers(0, kt, n)
            p = rng.integers(0, kp, n)
            labelings.append((f"random n={n} {kt}x{kp}", t.tolist(), p.tolist()))
        # a prediction close to the truth: high, but not 1
        t = rng.integers(0, 5, n)
        p = np.where(rng.random(n) < 0.1, rng.integers(0, 5, n), t)
        labelings.append((f"noisy copy n={n}", t.tolist(), p.tolist()))
    # one frame's worth of pixels (128 x 128), where the pair counts exceed 2^53
    t = rng.integers(0, 6, 16384)
    p = np.where(rng.random(16384) < 0.3, rng.integers(0, 7, 16384), t)
    labelings.append(("noisy copy n=16384", t.tolist(), p.tolist()))
    ari_cases = [{"name": name, "labels_true": t, "labels_pred": p, "ari": ari(t, p)} for name, t, p in labelings]

    def frame(h, w, k, n, ties=False, fg_fraction=0.6):
        m = np.where(rng.random((h, w)) < fg_fraction, rng.integers(1, k + 1, (h, w)), 0)
        return m.astype(np.uint8), quantised(rng, (n, h, w), ties)

    fg_cases = []

    def add_fg(name, m, s):
        fg_cases.append({"name": name, "h": int(m.shape[0]), "w": int(m.shape[1]), "n": int(s.shape[0]),
                         "true_mask": m.ravel().tolist(), "slot_masks": numerators(s),
                         "fg_ari": fg_ari(m, s)})

    for h, w, k, n in [(4, 4, 2, 3), (8, 8, 3, 4), (8, 12, 4, 7), (16, 16, 4, 7), (24, 20, 5, 7)]:
        add_fg(f"random {h}x{w} k={k} n={n}", *frame(h, w, k, n))
        add_fg(f"random {h}x{w} k={k} n={n}, tied values", *frame(h, w, k, n, ties=True))
    # slots that mostly follow the objects: values between 0 and 1
    for h, w, k, n, noise in [(12, 12, 3, 5, 0.2), (20, 16, 4, 7, 0.5)]:
        m, s = frame(h, w, k, n)
        slot_of = rng.permutation(n)[:k]
        for obj in range(1, k + 1):
            s[slot_of[obj - 1]][(m == obj) & (rng.random((h, w)) > noise)] += 1.0
        add_fg(f"slots following the objects {h}x{w}, {noise} of pixels random", m, s)
    # a perfect segmentation of the objects (slots permuted) with the background given to any
    # slot: 1.0, since the background is left out
    m, _ = frame(16, 16, 3, 5)
    s = rng.integers(0, 2**19, (5, 16, 16)) * MASK_SCALE  # below 0.5
    perm = [3, 0, 4]
    for obj in range(1, 4):
        s[perm[obj - 1]][m == obj] += 0.75
    add_fg("perfect on the foreground, random background", m, s)
    # everything in one object, split between two slots: 0.0
    m = np.full((6, 6), 2, np.uint8)
    s = np.zeros((3, 6, 6))
    s[0, :3] = 1.0
    s[1, 3:] = 1.0
    add_fg("one object split in two", m, s)
    # all slot values equal: every pixel goes to slot 0 (first maximum), so several objects
    # merge into one cluster: 0.0
    m, _ = frame(8, 8, 3, 4, fg_fraction=0.9)
    add_fg("all slots tied", m, np.full((4, 8, 8), 0.25))
    # no foreground: scikit-learn scores two empty labelings 1.0
    add_fg("no foreground", np.zeros((5, 7), np.uint8), quantised(rng, (3, 5, 7), False))
    # one foreground pixel
    m = np.zeros((4, 4), np.uint8)
    m[2, 1] = 9
    add_fg("one foreground pixel", m, quantised(rng, (2, 4, 4), False))
    # the gripper's id (255) as a label among objects
    m, s = frame(10, 10, 3, 4)
    m[m == 3] = 255
    add_fg("object ids 1, 2 and 255", m, s)

    frames_cases = []
    for t, h, w, k, n, empty in [(3, 8, 8, 3, 4, None), (5, 12, 10, 4, 6, 2), (2, 16, 16, 2, 3, None)]:
        ms, ss = zip(*[frame(h, w, k, n, ties=(i % 2 == 1)) for i in range(t)])
        ms, ss = np.stack(ms), np.stack(ss)
        if empty is not None:
            ms[empty] = 0
        per = [fg_ari(ms[i], ss[i]) for i in range(t)]
        frames_cases.append({"name": f"{t} frames {h}x{w} k={k} n={n}" + (f", frame {empty} empty" if empty is not None else ""),
                             "t": t, "h": h, "w": w, "n": n, "true_masks": ms.ravel().tolist(),
                             "slot_masks": numerators(ss), "per_frame": per, "mean": float(np.mean(per))})

    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"generator": f"sklearn.metrics.adjusted_rand_score (scikit-learn {sklearn.__version__})",
                               "seed": a.seed, "mask_scale": MASK_SCALE, "ari": ari_cases, "fg": fg_cases, "frames": frames_cases}))
    print(f"{len(ari_cases)} + {len(fg_cases)} + {len(frames_cases)} cases written to {out}")


if __name__ == "__main__":
    main()
