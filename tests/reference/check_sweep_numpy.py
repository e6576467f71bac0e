#!/usr/bin/env python3
"""Recomputes an `ljepa sweep --dump` run independently and compares every number.

From the slot files (h5py) and the sweep's own record of each trajectory: the observed frame
count round(f T) (half away from zero), the resampling to the head's frames
round(n (T - 1) / (F - 1)), and that every head input holds the ground-truth slots at the
observed frames (and nothing but ground truth in the upper bound). From the logits: which
trajectories are right (the answer's logit strictly above the others), the accuracies, and
their 95 % percentile-bootstrap intervals with the SplitMix64 stream of src/report/stats.rs
(reused from check_report_numpy.py). With torch present, the logits themselves are recomputed
with the PyTorch reference of SlotFormer's ALOE (aloe_ref.py, in float64) on the dumped inputs.

    python tests/reference/check_sweep_numpy.py OUT_DIR SLOTS_DIR
"""

import json
import math
import os
import sys
from pathlib import Path

import h5py
import numpy as np
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
from check_report_numpy import bootstrap  # noqa: E402

CHOICES = 4


def observed(t, f):
    return min(int(math.floor(f * t + 0.5)), t)


def resample(t, frames):
    if frames == 1:
        return [0]
    return [int(math.floor(n * (t - 1) / (frames - 1) + 0.5)) for n in range(frames)]


def correct(logits, answer):
    lg = np.asarray(logits, dtype=np.float32)
    return float(all(lg[i] < lg[answer] for i in range(len(lg)) if i != answer))


def close(a, b, what, tol=1e-12):
    if not (abs(a - b) <= tol):
        raise SystemExit(f"MISMATCH {what}: ljepa {a!r}, numpy {b!r}")


def torch_logits(sweep, out_dir, inputs):
    """The reference module's logits on the dumped inputs, or None without torch/aloe_ref."""
    try:
        import torch
        from aloe_ref import AloeHead
        from export_aloe import read_file
    except ImportError as e:
        print(f"(logits not recomputed: {e})")
        return None
    head = sweep["inputs"]["head"]
    ref_cfg, sd = read_file(head["file"])
    model = AloeHead(ref_cfg).double().eval()
    model.load_state_dict({k: v.double() for k, v in sd.items()}, strict=True)
    vocab = ref_cfg.vocab
    cfg = head["config"]
    q_len, c_len = cfg["question_len"], cfg["choice_len"]
    ids = {w: i for i, w in enumerate(vocab)}

    def encode(text, n):
        words = text.lower().replace("?", "").split()
        return [ids[w] for w in words] + [0] * (n - len(words))

    question = encode(head["task_match"]["question"], q_len)
    out = {}
    with torch.inference_mode():
        for key, x in inputs.items():
            rows = []
            for i, t in enumerate(sweep["trajectories"]):
                slots = torch.from_numpy(np.repeat(x[i][None], CHOICES, 0)).double()
                q = torch.tensor([question] * CHOICES)
                c = torch.tensor([encode(ch, c_len) for ch in t["choices"]])
                rows.append(model.mc_logits(slots, q, c).double().numpy())
            out[key] = np.stack(rows)
    return out


def main(out_dir, slots_dir):
    sweep = json.load(open(f"{out_dir}/sweep.json"))
    inputs = load_file(f"{out_dir}/sweep_inputs.safetensors")
    cfg = sweep["config"]
    frames = sweep["inputs"]["head"]["config"]["frames"]
    trajs = sweep["trajectories"]
    gt_slots = []
    for t in trajs:
        with h5py.File(f"{slots_dir}/{t['file']}", "r") as f:
            s = f[f"data/demo_{t['demo']}/slots"][()]
        assert s.shape[0] == t["frames"], (t, s.shape)
        gt_slots.append(s)
        idx = resample(t["frames"], frames)
        assert idx == t["resampled_frames"], (idx, t["resampled_frames"])
    checked = 0
    for i, t in enumerate(trajs):
        idx = resample(t["frames"], frames)
        if not np.array_equal(inputs["gt"][i], gt_slots[i][idx]):
            raise SystemExit(f"MISMATCH: the upper bound's input of trajectory {i} is not its slots")
        for f in cfg["fractions"]:
            seen = observed(t["frames"], f)
            assert t["observed"][str(f)] == seen, (t["observed"], f, seen)
            for ck in sweep["checkpoints"]:
                x = inputs[f"{ck['name']}/{f}"][i]
                for n, j in enumerate(idx):
                    if j < seen:
                        if not np.array_equal(x[n], gt_slots[i][j]):
                            raise SystemExit(f"MISMATCH: {ck['name']} f={f} trajectory {i} frame {j} is observed but not ground truth")
                        checked += 1
    print(f"observed frames: {checked} head-input frames equal the ground truth")

    answers = [t["answer"] for t in trajs]
    tag = 0
    seed = cfg["seed"] * 1000003
    gt = [correct(lg, a) for lg, a in zip(sweep["logits"]["ground_truth"], answers)]
    ref = bootstrap(gt, cfg["bootstrap_resamples"], (seed + tag) % (1 << 64))
    for k in ("mean", "lo", "hi"):
        close(sweep["ground_truth"][k], ref[k], f"ground truth {k}")
    nf = len(cfg["fractions"])
    for r in sweep["results"]:
        ci = [c["name"] for c in sweep["checkpoints"]].index(r["checkpoint"])
        fi = cfg["fractions"].index(r["fraction"])
        lg = sweep["logits"]["checkpoints"][r["checkpoint"]][str(r["fraction"])]
        v = [correct(l, a) for l, a in zip(lg, answers)]
        ref = bootstrap(v, cfg["bootstrap_resamples"], (seed + 1 + ci * nf + fi) % (1 << 64))
        for k in ("mean", "lo", "hi"):
            close(r["accuracy"][k], ref[k], f"{r['checkpoint']} f={r['fraction']} {k}")
        close(r["predicted_percent"], round((1 - r["fraction"]) * 100, 1), "predicted percent", 1e-9)
    print(f"accuracies and intervals: {len(sweep['results']) + 1} estimates agree")

    recomputed = torch_logits(sweep, out_dir, inputs)
    if recomputed is not None:
        worst = 0.0
        for key, lg in recomputed.items():
            mine = np.asarray(
                sweep["logits"]["ground_truth"] if key == "gt"
                else sweep["logits"]["checkpoints"][key.rsplit("/", 1)[0]][key.rsplit("/", 1)[1]],
                dtype=np.float64,
            )
            worst = max(worst, float(np.abs(mine - lg).max()))
        print(f"logits against the PyTorch reference: max abs error {worst:.2e}")
        if worst > 1e-4:
            raise SystemExit(f"MISMATCH: logits differ from the PyTorch reference by {worst}")
    print("OK")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
