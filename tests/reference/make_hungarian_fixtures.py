#!/usr/bin/env python3
"""Random assignment problems solved by scipy's linear_sum_assignment, for tests/hungarian.rs.

    python tests/reference/make_hungarian_fixtures.py --out fixtures/hungarian/cases.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    cases = []
    shapes = [(1, 1), (2, 2), (3, 3), (4, 4), (7, 7), (8, 8), (16, 16), (40, 40),
              (3, 5), (5, 3), (1, 4), (7, 9), (9, 7)]
    for rows, cols in shapes:
        for dist in ("uniform", "normal", "sqdist"):
            if dist == "uniform":
                c = rng.uniform(0, 1, (rows, cols))
            elif dist == "normal":
                c = rng.normal(0, 10, (rows, cols))
            else:  # squared L2 between random slot sets, as the rollout uses
                x, y = rng.normal(size=(rows, 16)), rng.normal(size=(cols, 16))
                c = ((x[:, None] - y[None]) ** 2).sum(-1)
            r, k = linear_sum_assignment(c)
            cases.append({"rows": rows, "cols": cols, "dist": dist, "cost": c.ravel().tolist(),
                          "row_ind": r.tolist(), "col_ind": k.tolist(), "total": float(c[r, k].sum())})
    # ties: the optimum is not unique, so only the total is compared
    for rows, cols in [(4, 4), (6, 6), (5, 3)]:
        c = rng.integers(0, 3, (rows, cols)).astype(float)
        r, k = linear_sum_assignment(c)
        cases.append({"rows": rows, "cols": cols, "dist": "ties", "cost": c.ravel().tolist(),
                      "row_ind": r.tolist(), "col_ind": k.tolist(), "total": float(c[r, k].sum())})
    c = np.zeros((5, 5))
    cases.append({"rows": 5, "cols": 5, "dist": "ties", "cost": c.ravel().tolist(), "row_ind": list(range(5)),
                  "col_ind": list(range(5)), "total": 0.0})
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"generator": "scipy.optimize.linear_sum_assignment", "cases": cases}))
    print(f"{len(cases)} cases written to {out}")


if __name__ == "__main__":
    main()
