"""`ljepa plan closed-loop --protocol expert-final` in Python: the gymnasium environment
``ljepa/Tabletop-v0`` driven by ``ljepa.Encoder`` (streaming) and ``ljepa.Planner``, step for
step as the CLI runs its planner.
Its per-episode successes are the CLI's for the same models, seeds and CEM size.

    .venv/bin/python examples/closed_loop.py --encoder weights/videosaur_demo.safetensors \\
        --predictor out/demo/v6e/checkpoint.safetensors --slots out/demo/slots \\
        --episodes 10 --samples 64 --iterations 8 --elites 8 --seed 0

What the CLI does, and so this: the stream is seeded with seed + episode, and the first frame
is encoded at reset. Each plan starts from the current frame's slots (T_h = 1). The goal frame
is encoded once, at the first plan, with slot attention started from the current slots. The
proprio is normalised with the slot folder's statistics. Plan p of episode e uses the CEM seed
seed * 31 + e * 1000 + p and is warm-started from the previous plan shifted by the executed
blocks. The first ``receding`` blocks are executed in raw units, and a frame is observed after
each block. The episode ends at the first success (the env's ``terminated``) or at the budget.
"""

import argparse
import json

import numpy as np

import ljepa
from ljepa.env import TabletopEnv

U64 = (1 << 64) - 1


def shift_warm_start(mean, width, executed):
    """The next plan's initial mean: the unexecuted blocks moved to the front, zeros after."""
    out = np.zeros_like(mean)
    skip = min(executed * width, mean.size)
    out[: mean.size - skip] = mean[skip:]
    return out


def run_episode(env, enc, pred, folder, e, seed, cem, receding, dtype_batch=300):
    pmean, pstd = folder.proprio_stats

    def norm_proprio(p):
        return (np.asarray(p, np.float32) - pmean) / pstd

    obs, _ = env.reset(seed=seed, options={"episode": e})
    stream = enc.start(seed=(seed + e) & U64)  # flip "vertical": the env's frames are stored order
    cur = stream.step(obs["rgb"])
    block = pred.config["action_block"]
    width = pred.action_width
    planner_args = dict(cem, action_stats=folder, batch=dtype_batch)
    goal, warm, plans, t = None, None, 0, 0
    success_step = None
    budget = env._budget
    info = {"distance": env.unwrapped._world.distance()}
    while t < budget and success_step is None:
        if goal is None:
            goal = stream.encode_goal(obs["goal_rgb"])
        planner = ljepa.Planner(pred, **planner_args)
        p = planner.plan(cur[None], goal, history_proprio=norm_proprio(obs["proprio"])[None],
                         goal_proprio=norm_proprio(obs["goal_proprio"]),
                         init_mean=None if warm is None else warm.tolist(),
                         seed=(seed * 31 + e * 1000 + plans) & U64)
        plans += 1
        rows = p["plan_raw"].reshape(-1, 7)
        for b in range(receding):
            for k in range(block):
                if t >= budget or success_step is not None:
                    break
                obs, _, terminated, _, info = env.step(rows[b * block + k])
                t += 1
                if terminated:
                    success_step = t
            if t >= budget or success_step is not None:
                break
            cur = stream.step(obs["rgb"])
        warm = shift_warm_start(p["plan"].reshape(-1), width, receding)
    return {"success": success_step is not None, "success_step": success_step, "plans": plans,
            "final_distance": info["distance"]}


def run(encoder, predictor, slots, episodes, seed=0, samples=300, iterations=30, elites=30,
        horizon=5, receding=None, tasks=5, demo_steps=80, budget=80, tolerance=0.03,
        image_size=128, dtype="f32"):
    enc = ljepa.Encoder.load(encoder, dtype=dtype)
    pred = ljepa.Predictor.load(predictor, dtype=dtype)
    folder = ljepa.SlotFolder(slots)
    env = TabletopEnv(tasks=tasks, demo_steps=demo_steps, budget=budget, tolerance=tolerance,
                      image_size=image_size)
    cem = dict(samples=samples, iterations=iterations, elites=elites, horizon=horizon)
    receding = receding or horizon
    return [run_episode(env, enc, pred, folder, e, seed, cem, receding) for e in range(episodes)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--encoder", required=True)
    ap.add_argument("--predictor", required=True)
    ap.add_argument("--slots", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    for k, v in dict(samples=300, iterations=30, elites=30, horizon=5, tasks=5, demo_steps=80,
                     budget=80, image_size=128).items():
        ap.add_argument(f"--{k.replace('_', '-')}", type=int, default=v)
    ap.add_argument("--receding", type=int)
    ap.add_argument("--tolerance", type=float, default=0.03)
    ap.add_argument("--dtype", default="f32")
    a = vars(ap.parse_args())
    out = run(**a)
    rate = sum(o["success"] for o in out) / len(out)
    print(json.dumps({"success_rate": rate, "episodes": out}, indent=1))


if __name__ == "__main__":
    main()
