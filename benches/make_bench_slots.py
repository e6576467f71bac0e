#!/usr/bin/env python3
"""A large `ljepa extract`-shaped slot folder with random contents, to time `ljepa report` at the
issue's size (100 test trajectories) without encoding 1,000 demos first. Same layout as the real
output (src/data/extract.rs): per task `data/demo_<i>/{slots, actions, proprio}` with a `split`
attribute, and a manifest with the split, training-split statistics and each task's instruction
(a distinct LIBERO instruction per task, from src/data/libero_tasks.tsv, for the task-match
benchmark). Values are random; only the timing means anything.

    python benches/make_bench_slots.py --out /tmp/bench-slots [--tasks 10] [--demos 100] [--frames 30]
"""

import argparse
import json
import math
from pathlib import Path

import h5py
import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--tasks", type=int, default=10)
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--slots", type=int, default=7)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--frameskip", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    adim = 7 * a.frameskip
    tsv = Path(__file__).resolve().parent.parent / "src/data/libero_tasks.tsv"
    rows = [line.split("\t") for line in tsv.read_text().splitlines()[1:]]
    instructions = sorted({r[6].strip() for r in rows})
    if a.tasks > len(instructions):
        raise SystemExit(f"--tasks {a.tasks}: LIBERO has {len(instructions)} distinct instructions")
    tasks, acts, props = [], [], []
    n_test = min(math.ceil(0.1 * a.demos), a.demos - 1)
    for t in range(a.tasks):
        name = f"KITCHEN_SCENE{t + 1}_bench_task_{t}"
        rel = f"libero_90/{name}_demo.hdf5"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        demos, train, test = [], [], []
        with h5py.File(out / rel, "w") as f:
            f.attrs["format"] = "ljepa-slots"
            g = f.create_group("data")
            for d in range(a.demos):
                split = "test" if d >= a.demos - n_test else "train"
                s = (rng.standard_normal((a.frames, a.slots, a.dim)) * 0.5).astype(np.float32)
                s = np.cumsum(s * 0.1, axis=0) + s[:1]  # slowly drifting slots
                ac = rng.uniform(-1, 1, (a.frames, adim)).astype(np.float32)
                pr = rng.standard_normal((a.frames, 8)).astype(np.float32)
                dg = g.create_group(f"demo_{d}")
                dg.create_dataset("slots", data=s)
                dg.create_dataset("actions", data=ac)
                dg.create_dataset("proprio", data=pr)
                dg.attrs["split"] = split
                dg.attrs["num_frames"] = a.frames
                demos.append({"index": d, "key": f"demo_{d}", "frames": a.frames, "split": split})
                (train if split == "train" else test).append(d)
                if split == "train":
                    acts.append(ac)
                    props.append(pr)
        tasks.append({"task": name, "language": instructions[t], "output_file": rel, "train": train, "test": test, "demos": demos})
    acts, props = np.concatenate(acts), np.concatenate(props)
    manifest = {
        "format": "ljepa-slots-manifest", "format_version": 1, "note": "random benchmark data (make_bench_slots.py)",
        "num_slots": a.slots, "slot_dim": a.dim, "action_dim": adim, "proprio_dim": 8, "frameskip": a.frameskip,
        "tasks": tasks,
        "stats": {"split": "train",
                  "action": {"mean": acts.mean(0).tolist(), "std": acts.std(0).tolist(), "count": len(acts)},
                  "proprio": {"mean": props.mean(0).tolist(), "std": props.std(0).tolist(), "count": len(props)}},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"wrote {a.tasks} x {a.demos} demos to {out} ({a.tasks * n_test} test)")


if __name__ == "__main__":
    main()
