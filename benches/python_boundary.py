"""What the Python boundary costs: the same work through `import ljepa` and through the Rust
library directly (examples/bench_workloads.rs, the same calls), interleaved, on one machine.

    .venv/bin/python benches/python_boundary.py [--threads 2] [--reps 5] [--rounds 2]

Workloads (full-size demo weights, `just demo-weights`): `Predictor.predict` at batch 1 and 32
(`Cjepa::predict` on slots, normalised actions and proprio), a 16-frame uint8 clip through
`Encoder.encode` (flip, preprocessing, the encoder), and one CEM plan of 64 × 4 with 8 elites
over 5 blocks (`Planner.plan`). Each: one warm-up call, then `reps` timed calls (30× at batch 1);
the best wall time of every round is kept, and the CPU seconds per call (this process's, all its
threads). Prints one row per workload: Rust and Python best wall, their ratio, and the CPU ratio.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "target" / "release" / "examples" / "bench_workloads"
WORKLOADS = ["predict_b1", "predict_b32", "encode_rgb_16_frames", "plan_cem_64x4"]


def rust_round(threads, reps):
    env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
    out = subprocess.run(
        [str(BENCH), "--reps", str(reps), "--only", ",".join(WORKLOADS)],
        env=env, capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout
    rows = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    return {r["workload"]: (min(r["wall_s"]), r["cpu_s"]) for r in rows}


def measure(reps, f):
    f()
    c0 = time.process_time()
    walls = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        walls.append(time.perf_counter() - t)
    return min(walls), (time.process_time() - c0) / reps


def python_round(ljepa, models, reps):
    enc, pred = models
    rs = np.random.RandomState(0)
    th, n, d = pred.history, pred.num_slots, pred.slot_dim
    out = {}
    for b in (1, 32):
        slots = rs.randn(b, th, n, d).astype(np.float32)
        acts = rs.randn(b, th, pred.action_width).astype(np.float32)
        prop = rs.randn(b, th, pred.proprio_dim).astype(np.float32)
        r = reps * 30 if b == 1 else reps
        out[f"predict_b{b}"] = measure(r, lambda: pred.predict(slots, acts, prop))
    rgb = (np.arange(16 * 128 * 128 * 3) * 7919 % 251).astype(np.uint8).reshape(16, 128, 128, 3)
    out["encode_rgb_16_frames"] = measure(min(reps, 3), lambda: enc.encode(rgb, seed=0))
    planner = ljepa.Planner(pred, samples=64, iterations=4, elites=8, horizon=5)
    hist = rs.randn(1, n, d).astype(np.float32)
    hprop = rs.randn(1, pred.proprio_dim).astype(np.float32)
    goal = rs.randn(n, d).astype(np.float32)
    gprop = rs.randn(pred.proprio_dim).astype(np.float32)
    out["plan_cem_64x4"] = measure(
        min(reps, 3), lambda: planner.plan(hist, goal, None, hprop, gprop))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    if not BENCH.exists():
        sys.exit(f"{BENCH} is missing: cargo build --release --example bench_workloads")
    for w in ("videosaur_demo.safetensors", "predictor_demo.safetensors"):
        if not (ROOT / "weights" / w).exists():
            sys.exit(f"weights/{w} is missing: just demo-weights")
    import ljepa

    ljepa.set_num_threads(a.threads)
    models = (ljepa.Encoder.load(ROOT / "weights" / "videosaur_demo.safetensors"),
              ljepa.Predictor.load(ROOT / "weights" / "predictor_demo.safetensors"))
    best = {w: {"rust": (float("inf"), 0.0), "python": (float("inf"), 0.0)} for w in WORKLOADS}
    for _ in range(a.rounds):
        for side, run in (("rust", lambda: rust_round(a.threads, a.reps)),
                          ("python", lambda: python_round(ljepa, models, a.reps))):
            for w, (wall, cpu) in run().items():
                if wall < best[w][side][0]:
                    best[w][side] = (wall, cpu)
    print(f"threads {a.threads}, reps {a.reps}, rounds {a.rounds}, kernel {ljepa.kernel_name()}")
    print(f"{'workload':24} {'rust wall':>12} {'python wall':>12} {'wall ratio':>11} {'cpu ratio':>10}")
    for w in WORKLOADS:
        (rw, rc), (pw, pc) = best[w]["rust"], best[w]["python"]
        print(f"{w:24} {rw * 1e3:10.2f}ms {pw * 1e3:10.2f}ms {pw / rw:11.3f} {pc / rc:10.3f}")


if __name__ == "__main__":
    main()
