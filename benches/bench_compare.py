#!/usr/bin/env python3
"""Same-run comparison of the Rust build against PyTorch (the same thread count), at full model
size, printed as a table. Two baselines:

* `--baseline public` (the default, `just bench-compare`): the modules a PyTorch user runs —
  transformers' `Dinov2Model` with sdpa attention for the backbone, and the C-JEPA predictor
  built from `nn.MultiheadAttention` (batch_first, called with need_weights=False, its fused
  fast path), `nn.LayerNorm`, `nn.GELU` and `nn.Linear`, under `inference_mode` — each in
  float32 and under `torch.autocast("cpu", dtype=torch.bfloat16)` (oneDNN's AMX path), against
  ours with `--dtype f32` and `--dtype bf16`. The four run interleaved, round by round
  (`--rounds`), so the shared host's swings hit them alike; each column takes its best round.
* `--baseline reference`: the reference modules tests/reference/cjepa_ref.py and tests/reference/videosaur_ref.py
  (eager float32, written for numerics, slower than the public code), on the issue-6
  workloads (rollouts, CEM, the whole encoder, the fine-tuning step) as before.

    python benches/bench_compare.py --threads 2 --reps 3 [--baseline public|reference] [--rounds 3]
        [--only predictor,rollout] [--json out.json]

The Rust side is `examples/bench_workloads.rs` (built here with `cargo build --release`); the
PyTorch side runs the same shapes through tests/reference/cjepa_ref.py and tests/reference/videosaur_ref.py. Both
report the best (and the median) wall time of `reps` timed repeats after one warm-up (batch 1:
30 × reps), and CPU seconds per repeat (process CPU time: the number to trust when other work
shares the machine). Inputs are seeded
random tensors of the right shapes (speed does not depend on their values; the Hungarian
matching's cost varies a little with them).

GFLOP/s counts the matmul FLOPs of the model (2·m·n·k per product, attention's two products
included), not element-wise work; the encoder counts the DINOv2 backbone only (97 % of its time).
The f32 peak of this 2-core AVX-512 CPU is ≈ 300 GFLOP/s (docs/candle.md §5).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("benches", "export", "tests/reference",)]
PEAK = 300.0


def predictor_flops(cfg, th):
    """Matmul FLOPs of one predictor inference forward for one sample with th history frames."""
    d, m, s = cfg["slot_dim"], cfg["mlp_dim"], cfg["tokens_per_frame"]
    l = (th + cfg["num_preds"]) * s
    per_layer = 2 * l * d * 3 * d + 2 * l * d * d + 2 * 2 * l * d * m + 2 * 2 * l * l * d
    return cfg["depth"] * per_layer + 2 * l * d * d + 2 * s * d * d  # + to_out, id_projector


def rollout_flops(cfg, th, steps):
    """Predictor calls of a stride-1 rollout: the window grows to T_h frames, then slides."""
    return sum(predictor_flops(cfg, min(th + k, cfg["history"])) for k in range(steps))


def dinov2_flops(bb, image_size):
    n_p = (image_size // bb["patch_size"]) ** 2
    n, d, m = n_p + 1, bb["hidden_size"], bb["mlp_dim"]
    per_layer = 2 * n * (4 * d * d + 2 * d * m) + 2 * 2 * n * n * d
    return bb["num_layers"] * per_layer + 2 * n_p * 3 * bb["patch_size"] ** 2 * d


def workloads(pcfg, vcfg):
    """name -> (items per call, unit, FLOPs per call)."""
    w = {f"predictor_forward_b{b}": (b, "forwards/s", b * predictor_flops(pcfg, pcfg["history"]))
         for b in (1, 32, 300)}
    for c in ("gt", "random", "shuffled"):
        w[f"rollout_100x10_{c}"] = (100, "rollouts/s", 100 * rollout_flops(pcfg, pcfg["history"], 10))
    w["cem_300x5_gt"] = (300, "rollouts/s", 300 * rollout_flops(pcfg, 1, 5))
    w["encode_16_frames"] = (16, "frames/s", 16 * dinov2_flops(vcfg["backbone"], vcfg["image_size"]))
    w["backbone_16_frames"] = (16, "frames/s", 16 * dinov2_flops(vcfg["backbone"], vcfg["image_size"]))
    # a v6e step: two training forwards (positive, contrastive negative) over T_h + T_p frames,
    # each with a backward of twice its matmul FLOPs
    w["finetune_step_b64_v6e"] = (1, "steps/s", 64 * 2 * 3 * predictor_flops(pcfg, pcfg["history"]))
    return w


def repeat_factor(batch):
    """Batch 1 takes 30× the repeats (as in bench_workloads.rs): one forward lasts ~5-10 ms, and a
    best of three that short is mostly the shared host's noise."""
    return 30 if batch == 1 else 1


def measure(fn, reps):
    fn()
    c0 = time.process_time()
    walls = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return walls, (time.process_time() - c0) / reps


def run_torch(names, reps, threads):
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file
    from cjepa_ref import CJepaModel, PredictorConfig, rollout

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    path = ROOT / "weights/predictor_demo.safetensors"
    with safe_open(str(path), "pt") as f:
        c = json.loads(f.metadata()["ljepa.config"])
    cfg = PredictorConfig(num_slots=c["num_slots"], slot_dim=c["slot_dim"], history=c["history"],
                          num_preds=c["num_preds"], depth=c["depth"], heads=c["heads"], mlp_dim=c["mlp_dim"],
                          dropout=c["dropout"], ln_eps=c["ln_eps"], action_encoder=c["action_encoder"],
                          action_dim=c["action_dim"], action_block=c["action_block"],
                          action_mlp_hidden=c["action_mlp_hidden"], proprio=c["proprio"],
                          proprio_dim=c["proprio_dim"], fac=c["fac"], slot_l2norm=c["slot_l2norm"])
    model = CJepaModel(cfg)
    model.load_state_dict(load_file(str(path)))
    model.eval()
    th, s, n, d = cfg.history, cfg.tokens_per_frame, cfg.num_slots, cfg.slot_dim
    a_w = cfg.action_dim * cfg.action_block
    out = {}
    with torch.inference_mode():
        for b in (1, 32, 300):
            name = f"predictor_forward_b{b}"
            if name in names:
                x = torch.randn(b, th, s, d)
                out[name] = measure(lambda: model.predictor.inference(x), reps * repeat_factor(b))
        for base, b, h, steps, conds in (("rollout_100x10", 100, th, 10, ("gt", "random", "shuffled")),
                                         ("cem_300x5", 300, 1, 5, ("gt",))):
            slots = torch.randn(b, h, n, d)
            proprio = torch.randn(b, h, cfg.proprio_dim)
            gt = torch.randn(b, h + steps - 1, a_w)
            for cname in conds:
                name = f"{base}_{cname}"
                if name not in names:
                    continue
                a = gt.clone()
                if cname == "random":
                    a[:, h - 1:] = torch.rand_like(a[:, h - 1:]) * 2 - 1
                elif cname == "shuffled":
                    a[:, h - 1:] = gt[torch.roll(torch.arange(b), 1), h - 1:]
                out[name] = measure(lambda: rollout(model, slots, a, proprio, steps, 1, True), reps)
        if "encode_16_frames" in names:
            from bench_encoder import load_reference
            enc, vcfg = load_reference(str(ROOT / "weights/videosaur_demo.safetensors"))
            enc.decoder = None  # the Rust workload encodes without the decoder
            frames = torch.randn(1, 16, 3, vcfg.image_size, vcfg.image_size)
            noise = torch.randn(1, vcfg.num_slots, vcfg.slot_dim)
            out["encode_16_frames"] = measure(lambda: enc(frames, noise), min(reps, 3))
    if "finetune_step_b64_v6e" in names:
        from bench_finetune import make_step
        out["finetune_step_b64_v6e"] = measure(make_step(str(path), 64, "v6e"), min(reps, 3))
    return {k: {"wall_s": w, "cpu_s": c} for k, (w, c) in out.items()}


PUBLIC = ["backbone_16_frames", "predictor_forward_b1", "predictor_forward_b32", "predictor_forward_b300"]


def public_models(pcfg, vcfg):
    """transformers' Dinov2Model (sdpa) at the demo encoder's backbone shape, and the predictor as
    C-JEPA builds it (torch modules only), with the demo predictor's weights."""
    import torch
    from torch import nn
    from safetensors.torch import load_file
    from transformers import Dinov2Config, Dinov2Model
    bb = vcfg["backbone"]
    # random weights: speed does not depend on the values
    cfg = Dinov2Config(hidden_size=bb["hidden_size"], num_hidden_layers=bb["num_layers"],
                       num_attention_heads=bb["num_heads"], mlp_ratio=bb["mlp_dim"] / bb["hidden_size"],
                       patch_size=bb["patch_size"], image_size=vcfg["image_size"], attn_implementation="sdpa")
    dino = Dinov2Model(cfg).eval()

    class Predictor(nn.Module):
        """C-JEPA's masked-slot predictor at inference: x + MHA(x), x + FFN(LN(x)), final LN."""

        def __init__(self, c):
            super().__init__()
            d, t = c["slot_dim"], c["history"] + c["num_preds"]
            self.tp = c["num_preds"]
            self.mask_token = nn.Parameter(torch.zeros(1, 1, d))
            self.time_pos_embed = nn.Parameter(torch.randn(1, t, 1, d))
            self.id_projector = nn.Linear(d, d)
            self.layers = nn.ModuleList([nn.ModuleList([
                nn.MultiheadAttention(d, c["heads"], dropout=c["dropout"], batch_first=True),
                nn.Sequential(nn.LayerNorm(d, eps=c["ln_eps"]), nn.Linear(d, c["mlp_dim"]), nn.GELU(),
                              nn.Dropout(c["dropout"]), nn.Linear(c["mlp_dim"], d), nn.Dropout(c["dropout"]))])
                for _ in range(c["depth"])])
            self.norm = nn.LayerNorm(d, eps=c["ln_eps"])
            self.to_out = nn.Linear(d, d)

        def inference(self, x):
            b, th, s, d = x.shape
            pe = self.time_pos_embed[:, -(th + self.tp):]                         # [1,T,1,D]
            anchor = self.id_projector(x[:, :1])                                   # [B,1,S,D]
            q = self.mask_token.reshape(1, 1, 1, d) + pe[:, th:] + anchor          # [B,T_p,S,D]
            grid = torch.cat([x + pe[:, :th], q], 1).reshape(b, -1, d)
            for attn, ff in self.layers:
                grid = grid + attn(grid, grid, grid, need_weights=False)[0]
                grid = grid + ff(grid)
            out = self.to_out(self.norm(grid)).reshape(b, th + self.tp, s, d)
            return out[:, th:]

    pred = Predictor(pcfg).eval()
    state = load_file(str(ROOT / "weights/predictor_demo.safetensors"))
    mine = {}
    for k, v in state.items():
        if k.startswith("predictor."):
            k = k[len("predictor."):].replace("transformer.layers.", "layers.").replace("transformer.norm.", "norm.")
            mine[k] = v
    missing = pred.load_state_dict(mine, strict=False)
    assert not missing.missing_keys, missing.missing_keys
    return dino, pred


def run_torch_public(names, reps, threads, pcfg, vcfg, models, bf16):
    import contextlib
    import torch
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dino, pred = models
    th, s, d = pcfg["history"], pcfg["tokens_per_frame"], pcfg["slot_dim"]
    ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    out = {}
    with torch.inference_mode(), ctx:
        if "backbone_16_frames" in names:
            frames = torch.randn(16, 3, vcfg["image_size"], vcfg["image_size"])
            out["backbone_16_frames"] = measure(lambda: dino(pixel_values=frames), min(reps, 3))
        for b in (1, 32, 300):
            name = f"predictor_forward_b{b}"
            if name in names:
                x = torch.randn(b, th, s, d)
                out[name] = measure(lambda: pred.inference(x), reps * repeat_factor(b))
    return {k: {"wall_s": w, "cpu_s": c} for k, (w, c) in out.items()}


def run_rust(names, reps, threads, binary=None, dtype="f32"):
    if binary is None:
        subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "bench_workloads"], cwd=ROOT,
                       check=True)
        binary = ROOT / "target/release/examples/bench_workloads"
    env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
    extra = [] if dtype == "f32" else ["--dtype", dtype]
    res = subprocess.run([str(binary), "--reps", str(reps), *extra,
                          "--only", ",".join(names)], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
    out = {}
    for line in res.stdout.splitlines():
        r = json.loads(line)
        out[r["workload"]] = {"wall_s": r["wall_s"], "cpu_s": r["cpu_s"]}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", default="", help="comma-separated workload name prefixes")
    ap.add_argument("--json", help="also write the raw numbers here")
    ap.add_argument("--skip-torch", action="store_true")
    ap.add_argument("--rust-bin", help="a prebuilt bench_workloads binary (e.g. of an older commit)")
    ap.add_argument("--baseline", choices=["public", "reference"], default="public")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the public comparison")
    a = ap.parse_args()
    from safetensors import safe_open
    with safe_open(str(ROOT / "weights/predictor_demo.safetensors"), "np") as f:
        pcfg = json.loads(f.metadata()["ljepa.config"])
    with safe_open(str(ROOT / "weights/videosaur_demo.safetensors"), "np") as f:
        vcfg = json.loads(f.metadata()["ljepa.config"])
    wl = workloads(pcfg, vcfg)
    prefixes = [p for p in a.only.split(",") if p]
    if a.baseline == "public":
        return public(a, pcfg, vcfg, wl, [k for k in PUBLIC if not prefixes or any(k.startswith(p) for p in prefixes)])
    names = [k for k in wl if not prefixes or any(k.startswith(p) for p in prefixes)]
    rust = run_rust(names, a.reps, a.threads, a.rust_bin)
    torch_r = {} if a.skip_torch else run_torch(names, a.reps, a.threads)

    print(f"threads {a.threads}, reps {a.reps}; rate = items / best wall s; cpu = CPU-s per item; "
          f"ratio = ours / PyTorch (>1: we are faster); GFLOP/s at the best wall time, % of {PEAK:.0f}")
    print("| workload | unit | ours | PyTorch | ratio (wall) | ratio (median wall) | ratio (CPU) | ours GFLOP/s | PyTorch GFLOP/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for k in names:
        items, unit, flops = wl[k]
        r, t = rust.get(k), torch_r.get(k)

        def rate(x):
            return items / min(x["wall_s"]) if x else float("nan")

        def gf(x):
            return flops / min(x["wall_s"]) / 1e9 if x else float("nan")

        def median(x):
            w = sorted(x["wall_s"])
            return w[len(w) // 2]

        rr, tr = rate(r), rate(t)
        mr = median(t) / median(r) if (r and t) else float("nan")
        cr = (t["cpu_s"] / r["cpu_s"]) if (r and t and r["cpu_s"] > 0) else float("nan")
        fmt = lambda x: "–" if x != x else f"{x:.3g}"  # noqa: E731
        print(f"| {k} | {unit} | {fmt(rr)} | {fmt(tr)} | {fmt(rr / tr) if t else '–'} | {fmt(mr)} | {fmt(cr)} | "
              f"{fmt(gf(r))} ({fmt(100 * gf(r) / PEAK)} %) | {fmt(gf(t))} ({fmt(100 * gf(t) / PEAK)} %) |")
    if a.json:
        Path(a.json).write_text(json.dumps({"threads": a.threads, "reps": a.reps, "rust": rust, "torch": torch_r,
                                            "flops": {k: wl[k][2] for k in names}}, indent=1))


def per_round(runs, ours, torch, k):
    """The median over rounds of the round's ratio (torch's best wall ÷ ours), and the rounds
    ours was faster in: steadier than best ÷ best, which rewards whichever side caught the host's
    fastest minute."""
    pairs = [(t[k], o[k]) for t, o in zip(runs[torch], runs[ours]) if k in t and k in o]
    if not pairs:
        return "–"
    r = sorted(min(t["wall_s"]) / min(o["wall_s"]) for t, o in pairs)
    mid = len(r) // 2
    med = r[mid] if len(r) % 2 else (r[mid - 1] + r[mid]) / 2
    return f"{med:.3g} ({sum(x > 1 for x in r)} of {len(r)})"


def public(a, pcfg, vcfg, wl, names):
    """The four columns, interleaved by round; each takes its best wall time and its least CPU."""
    models = None if a.skip_torch else public_models(pcfg, vcfg)
    cols = ["torch f32", "torch bf16", "ours f32", "ours bf16"]
    runs = {c: [] for c in cols}
    for _ in range(a.rounds):
        if models is not None:
            runs["torch f32"].append(run_torch_public(names, a.reps, a.threads, pcfg, vcfg, models, False))
            runs["torch bf16"].append(run_torch_public(names, a.reps, a.threads, pcfg, vcfg, models, True))
        runs["ours f32"].append(run_rust(names, a.reps, a.threads, a.rust_bin, "f32"))
        runs["ours bf16"].append(run_rust(names, a.reps, a.threads, a.rust_bin, "bf16"))
    best = {c: {k: (min(min(r[k]["wall_s"]) for r in runs[c]), min(r[k]["cpu_s"] for r in runs[c]))
                for k in names if runs[c]} for c in cols}
    print(f"threads {a.threads}, {a.rounds} interleaved rounds of {a.reps} reps; rate = items / best wall s; "
          "ratios: ours / PyTorch (>1: we are faster), wall = best-wall rates, CPU = PyTorch CPU-s / ours; "
          "per round = the median over rounds of each round's best-wall ratio, and in how many rounds ours "
          "was faster (a round's columns ran minutes apart at most, so they share the host's phase)")
    print("| workload | unit | torch f32 | torch bf16 | ours f32 | ours bf16 | f32/f32 wall (CPU) "
          "| bf16/bf16 wall (CPU) | bf16/bf16 per round | ours bf16 / torch f32 wall (CPU) | ours bf16 GFLOP/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda x: "–" if x != x else f"{x:.3g}"  # noqa: E731
    for k in names:
        items, unit, flops = wl[k]
        rate = {c: items / best[c][k][0] if k in best.get(c, {}) else float("nan") for c in cols}
        cpu = {c: best[c][k][1] if k in best.get(c, {}) else float("nan") for c in cols}

        def ratio(o, t):
            return f"{fmt(rate[o] / rate[t])} ({fmt(cpu[t] / cpu[o])})"
        gf = flops * rate["ours bf16"] / items / 1e9
        print(f"| {k} | {unit} | {fmt(rate['torch f32'])} | {fmt(rate['torch bf16'])} | {fmt(rate['ours f32'])} "
              f"| {fmt(rate['ours bf16'])} | {ratio('ours f32', 'torch f32')} | {ratio('ours bf16', 'torch bf16')} "
              f"| {per_round(runs, 'ours bf16', 'torch bf16', k)} | {ratio('ours bf16', 'torch f32')} | {fmt(gf)} |")
    if a.json:
        Path(a.json).write_text(json.dumps({"threads": a.threads, "reps": a.reps, "rounds": runs,
                                            "flops": {k: wl[k][2] for k in names}}, indent=1))


if __name__ == "__main__":
    main()
