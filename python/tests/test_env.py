"""The gymnasium environment ``ljepa/Tabletop-v0`` and the closed loop written in Python on it
(examples/closed_loop.py): gymnasium's own checker, reproducible episodes, the CLI's episodes, and
the example's outcomes equal to ``ljepa plan closed-loop``'s for the same models and seeds."""

import importlib.util
import json

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import ljepa  # noqa: E402
import ljepa.env  # noqa: E402,F401  (registers the id)
from conftest import ROOT, TINY_ENCODER, cli  # noqa: E402

TINY_PLAN_PREDICTOR = ROOT / "fixtures" / "report" / "tiny" / "predictor.safetensors"


def example():
    spec = importlib.util.spec_from_file_location("closed_loop", ROOT / "examples" / "closed_loop.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("protocol", ["expert-final", "dataset"])
def test_gymnasium_env_checker_passes(protocol):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("ljepa/Tabletop-v0", image_size=64, protocol=protocol)
    check_env(env.unwrapped)


def test_an_episode_is_a_function_of_its_seed_and_index():
    env = gym.make("ljepa/Tabletop-v0", image_size=64)
    a, ia = env.reset(seed=7, options={"episode": 3})
    b, ib = env.reset(seed=7, options={"episode": 3})
    c, _ = env.reset(seed=7, options={"episode": 4})
    assert ia == ib and ia["task"] == 3 % 5
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["rgb"], c["rgb"])
    act = np.array([0.5, -0.2, 0.0, 0.0, 0.0, 0.0, 1.0], np.float32)
    env.reset(seed=7, options={"episode": 3})
    o1 = [env.step(act)[0]["proprio"] for _ in range(3)]
    env.reset(seed=7, options={"episode": 3})
    o2 = [env.step(act)[0]["proprio"] for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(o1, o2))
    # the gripper moved, the goal did not
    assert not np.array_equal(o1[0], a["proprio"])


def test_bad_reset_options_and_step_before_reset_are_python_errors():
    env = ljepa.env.TabletopEnv(image_size=64)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"episodes": 2})
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.zeros(3))


def test_the_closed_loop_in_python_is_the_clis(data, tmp_path):
    """examples/closed_loop.py on the env, and `ljepa plan closed-loop`, on the same tiny models:
    every episode's initial distance, success step, and (where it ran its whole budget) final
    distance are the same numbers."""
    settings = dict(episodes=6, seed=2, samples=16, iterations=2, elites=4, horizon=3, receding=2,
                    tasks=5, demo_steps=40, budget=80, tolerance=0.045, image_size=64)
    out = tmp_path / "cl"
    # the environment's episodes are the CLI's expert-final protocol (docs/planning.md §4.1)
    args = ["plan", "closed-loop", "--protocol", "expert-final", "--no-true-state",
            "--encoder", TINY_ENCODER, "--slots", data["slots"],
            "--predictor", TINY_PLAN_PREDICTOR, "--no-progress", "--out", out]
    flag = {"seed": "seeds", "budget": "eval-budget"}
    for k, v in settings.items():
        args += [f"--{flag.get(k, k.replace('_', '-'))}", v]
    cli(*args)
    report = json.loads((out / "closed_loop.json").read_text())
    (cli_run,) = [o for o in report["outcomes"] if o["policy"] == "predictor"]
    py_run = example().run(TINY_ENCODER, TINY_PLAN_PREDICTOR, data["slots"], **settings)
    assert len(py_run) == len(cli_run["episodes"]) == settings["episodes"]
    env = ljepa.env.TabletopEnv(tasks=5, demo_steps=40, image_size=64)
    for e, (p, c) in enumerate(zip(py_run, cli_run["episodes"])):
        _, info = env.reset(seed=settings["seed"], options={"episode": e})
        assert info["distance"] == c["initial_distance"], e
        assert (p["success"], p["success_step"]) == (c["success"], c["success_step"]), e
        if not c["success"]:
            # the example stops at success, the CLI runs on: compare where both used the budget
            assert p["final_distance"] == c["final_distance"], e
    # the comparison is not vacuous: some episode acted and moved the object
    assert any(c["final_distance"] != c["initial_distance"] for c in cli_run["episodes"])


def test_the_public_protocol_episodes_are_the_clis(data, tmp_path):
    """``protocol="dataset"``: each reset is the CLI's episode of the same seed and index (its
    start step, demo, redraws and initial distance), and stepping a ``closed_loop.json`` row's
    recorded ``actions`` through the env gives that row's success step and final distance to the
    bit; the expert-replay row's actions are the env's ``expert_actions``."""
    out = tmp_path / "a"
    budget, seed = 24, 3
    cli("plan", "closed-loop", "--slots", data["slots"], "--episodes", 4, "--seeds", seed,
        "--sim-samples", 32, "--sim-iterations", 3, "--sim-elites", 4, "--eval-budget", budget,
        "--horizon", 3, "--receding", 2, "--image-size", 64, "--no-progress", "--out", out)
    report = json.loads((out / "closed_loop.json").read_text())
    env = ljepa.env.TabletopEnv(protocol="dataset", budget=budget, image_size=64)
    rows = {o["policy"]: o["episodes"] for o in report["outcomes"]}
    assert set(rows) == {"expert replay", "random actions", "true simulator, true-state cost"}
    for e, ep in enumerate(report["episodes"]):
        for name, outcomes in rows.items():
            rec = outcomes[e]
            _, info = env.reset(seed=seed, options={"episode": e})
            got = (info["start_step"], info["demo_steps"], info["redraws"], info["task"])
            assert got == (ep["start_step"], ep["demo_steps"], ep["redraws"], ep["task"]), e
            assert info["distance"] == rec["initial_distance"], (name, e)
            if name == "expert replay":
                assert np.array_equal(info["expert_actions"], np.asarray(rec["actions"])), e
            first = None
            for t, a in enumerate(rec["actions"]):
                _, reward, _, _, info = env.step(a)
                if reward == 1.0 and first is None:
                    first = t + 1
            assert len(rec["actions"]) == budget
            assert first == rec["success_step"], (name, e)
            assert info["distance"] == rec["final_distance"], (name, e)
    # not vacuous: the planner solved some episode that random actions did not
    solved = lambda n: {i for i, r in enumerate(rows[n]) if r["success"]}  # noqa: E731
    assert solved("true simulator, true-state cost") - solved("random actions")


def test_the_dataset_protocol_refuses_bad_settings():
    with pytest.raises(ValueError, match="protocol"):
        ljepa.env.TabletopEnv(protocol="public")
    env = ljepa.env.TabletopEnv(protocol="dataset", image_size=64)
    # a goal further on than every held-out demo is long: the CLI's message, as a Python error
    with pytest.raises(ljepa.InputError, match="longer than every demo"):
        env.reset(seed=0, options={"goal_offset": 89})
    # an image size the world cannot render, under either protocol
    from ljepa._native import SynthEpisode
    for make in (SynthEpisode, SynthEpisode.dataset):
        with pytest.raises(ljepa.InputError, match="image_size must be in"):
            make(image_size=1)
