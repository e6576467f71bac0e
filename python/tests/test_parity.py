"""The package computes the CLI's numbers, to the bit, on the same files, seeds and dtype; and
none of them depends on the batch a caller passes or on the thread count."""

import json
from pathlib import Path

import numpy as np
import pytest

import ljepa
from conftest import TINY_ENCODER, TINY_PREDICTOR, cli, load, manifest, save


def clip(t=5, size=48, seed=0):
    return np.random.RandomState(seed).randint(0, 256, (t, size, size, 3)).astype(np.uint8)


@pytest.mark.parametrize("dtype", ["f32", "bf16"])
def test_encode_is_the_cli_encode(tmp_path, dtype):
    rgb = clip()
    save(tmp_path / "clip.safetensors", {"rgb": rgb})
    cli("encode", "--encoder", TINY_ENCODER, "--input", tmp_path / "clip.safetensors",
        "--out", tmp_path / "out.safetensors", "--seed", 3, "--dtype", dtype, "--decoder")
    want = load(tmp_path / "out.safetensors")
    enc = ljepa.Encoder.load(TINY_ENCODER, dtype=dtype)
    # `ljepa encode` takes an rgb clip as it is: flip "none"
    got = enc.encode(rgb, seed=3, flip="none", masks=True, decoder_masks=True)
    for k in ("slots", "masks", "decoder_masks"):
        assert got[k].shape == want[k].shape, k
        assert np.array_equal(got[k], want[k]), f"{k}: max |diff| {np.abs(got[k] - want[k]).max()}"


def test_encode_batch_of_clips_is_each_clip_alone():
    enc = ljepa.Encoder.load(TINY_ENCODER)
    a, b = clip(seed=1), clip(seed=2)
    both = enc.encode(np.stack([a, b]), seed=7, frame_batch=3)
    # a batch of B clips draws noise [B,N,D] from one seed: clip 0 is the clip alone
    assert np.array_equal(both[0], enc.encode(a, seed=7, frame_batch=16))
    # the masks too, the decoder's included
    kw = dict(seed=7, masks=True, decoder_masks=True)
    batched, alone = enc.encode(np.stack([a, b]), **kw), enc.encode(a, **kw)
    for k in alone:
        assert np.array_equal(batched[k][0], alone[k]), k


def test_stream_is_extract(data):
    folder = ljepa.SlotFolder(data["slots"])
    enc = ljepa.Encoder.load(TINY_ENCODER)
    m = manifest(data["slots"])
    checked = 0
    for i in range(len(folder)):
        d = folder[i]
        src = ljepa.libero.open(Path(data["libero"]) / d["file"])
        demo = src.read(d["demo"], frameskip=m["frameskip"])
        seed = ljepa.demo_seed(m["seed"], Path(d["file"]).name, d["demo"])
        stream = enc.start(seed=seed)  # flip "vertical", as extract
        slots = np.stack([stream.step(f) for f in demo["rgb"]])
        assert stream.frames == len(demo["rgb"])
        assert slots.shape == d["slots"].shape
        assert np.array_equal(slots, d["slots"]), f"demo {i}: max |diff| {np.abs(slots - d['slots']).max()}"
        # the whole clip at once, the same scan
        assert np.array_equal(enc.encode(demo["rgb"], seed=seed), slots)
        checked += 1
        if checked == 3:
            break


def test_goal_encoding_starts_from_the_current_slots():
    enc = ljepa.Encoder.load(TINY_ENCODER)
    frames = clip(t=3)
    s = enc.start(seed=1, flip="none")
    with pytest.raises(ljepa.InputError, match="step"):
        s.encode_goal(frames[0])
    for f in frames[:2]:
        cur = s.step(f)
    goal = s.encode_goal(frames[2])
    assert s.frames == 2 and goal.shape == cur.shape
    # the goal's slot attention starts from `cur`, not from the seeded initialisation: a
    # different starting point gives a different goal; and it does not advance the stream
    other = enc.start(seed=1, flip="none")
    other.step(frames[2])
    assert not np.array_equal(goal, other.step(frames[2]))
    assert np.array_equal(s.encode_goal(frames[2]), goal)


def window_inputs(folder, pred, future):
    w = folder.windows(history=pred.history, future=future, split="test", seed=0)
    return w


@pytest.mark.parametrize("dtype", ["f32", "bf16"])
def test_predict_is_the_cli_predict(tmp_path, data, dtype):
    folder = ljepa.SlotFolder(data["slots"])
    p = ljepa.Predictor.load(TINY_PREDICTOR, dtype=dtype)
    w = folder.windows(history=p.history, future=2)
    th = p.history
    inputs = {"slots": w["history"], "actions": w["actions"][:, :th], "proprio": w["proprio"]}
    save(tmp_path / "in.safetensors", inputs)
    cli("predict", "--predictor", TINY_PREDICTOR, "--input", tmp_path / "in.safetensors",
        "--out", tmp_path / "out.safetensors", "--dtype", dtype)
    want = load(tmp_path / "out.safetensors")["pred"]
    got = p.predict(inputs["slots"], inputs["actions"], inputs["proprio"])
    assert np.array_equal(got, want)
    # each window alone, and without the batch axis: the same numbers
    for b in range(got.shape[0]):
        alone = p.predict(inputs["slots"][b], inputs["actions"][b], inputs["proprio"][b])
        assert np.array_equal(alone, got[b])


@pytest.mark.parametrize("condition", ["gt", "zero", "random", "shuffled"])
def test_rollout_is_the_cli_rollout(tmp_path, data, condition):
    steps, seed = 4, 11
    cli("rollout", "--slots", data["slots"], "--predictor", TINY_PREDICTOR, "--condition",
        condition, "--predict-frames", steps, "--seed", seed, "--out", tmp_path / "r.safetensors")
    want = load(tmp_path / "r.safetensors")
    folder = ljepa.SlotFolder(data["slots"])
    p = ljepa.Predictor.load(TINY_PREDICTOR)
    w = folder.windows(history=p.history, future=steps, seed=seed)
    assert np.array_equal(w["history"], want["history"]), "not the CLI's windows"
    assert np.array_equal(w["targets"], want["targets"])
    args = dict(actions=w["actions"], proprio=w["proprio"], steps=steps, condition=condition,
                seed=seed, action_stats=folder)
    got = p.rollout(w["history"], **args)
    assert np.array_equal(got, want["pred"]), f"max |diff| {np.abs(got - want['pred']).max()}"
    # windows per call change the speed only
    assert np.array_equal(p.rollout(w["history"], batch=1, **args), got)


def test_numbers_do_not_depend_on_the_thread_count(data):
    folder = ljepa.SlotFolder(data["slots"])
    p = ljepa.Predictor.load(TINY_PREDICTOR)
    w = folder.windows(history=p.history, future=4)
    enc = ljepa.Encoder.load(TINY_ENCODER)
    frames = clip(t=6)
    before = ljepa.get_num_threads()
    try:
        outs = []
        for n in (1, 2, 3):
            ljepa.set_num_threads(n)
            assert ljepa.get_num_threads() == n
            outs.append((p.rollout(w["history"], w["actions"], w["proprio"], steps=4),
                         enc.encode(frames, seed=2)))
    finally:
        ljepa.set_num_threads(before)
    for r, e in outs[1:]:
        assert np.array_equal(r, outs[0][0]) and np.array_equal(e, outs[0][1])


def plan_inputs(folder, p):
    w = folder.windows(history=p.history, future=3, seed=4)
    th = p.history
    history = {"slots": w["history"][0], "actions": w["actions"][0, :th], "proprio": w["proprio"][0]}
    goal = {"slots": w["targets"][0, -1], "proprio": w["proprio"][1, -1]}
    return history, goal


def test_plan_and_its_cost_are_the_cli_plan(tmp_path, data):
    folder = ljepa.SlotFolder(data["slots"])
    p = ljepa.Predictor.load(TINY_PREDICTOR)
    history, goal = plan_inputs(folder, p)
    save(tmp_path / "h.safetensors", history)
    save(tmp_path / "g.safetensors", goal)
    cem = dict(samples=16, iterations=3, elites=4, horizon=3, seed=9)
    cli("plan", "--predictor", TINY_PREDICTOR, "--history", tmp_path / "h.safetensors",
        "--goal", tmp_path / "g.safetensors", "--slots", data["slots"], "--no-progress",
        *[x for k, v in cem.items() for x in (f"--{k}", v)], "--out", tmp_path / "plan.safetensors")
    want = load(tmp_path / "plan.safetensors")
    planner = ljepa.Planner(p, action_stats=folder, **cem)
    got = planner.plan(history["slots"], goal["slots"], history["actions"], history["proprio"],
                       goal["proprio"])
    for k in ("plan", "plan_raw", "std"):
        assert np.array_equal(got[k], want[k]), k
    assert np.array_equal(np.float32(got["iteration_mean_cost"]), want["iteration_mean_cost"])

    cands = np.random.RandomState(0).randn(7, 3, p.action_width).astype(np.float32)
    save(tmp_path / "c.safetensors", {"actions": cands})
    cli("plan", "score", "--predictor", TINY_PREDICTOR, "--history", tmp_path / "h.safetensors",
        "--goal", tmp_path / "g.safetensors", "--candidates", tmp_path / "c.safetensors",
        "--out", tmp_path / "score.safetensors")
    want = load(tmp_path / "score.safetensors")
    got = planner.cost(history["slots"], goal["slots"], cands, history["actions"],
                       history["proprio"], goal["proprio"], predicted=True)
    # the CLI writes the f64 costs as f32
    for k in ("cost", "slot_cost", "proprio_cost"):
        assert np.array_equal(got[k].astype(np.float32), want[k]), k
    assert np.array_equal(got["predicted"], want["predicted"])
    # candidates per call change the speed only
    one = ljepa.Planner(p, batch=1, **cem).cost(history["slots"], goal["slots"], cands,
                                                 history["actions"], history["proprio"],
                                                 goal["proprio"])
    assert np.array_equal(one["cost"], got["cost"])


def test_report_is_the_cli_report(tmp_path, data):
    args = dict(horizons=[1, 2, 4], trajectories=4, seed=2, bootstrap=50)
    cli("report", "--slots", data["slots"], "--predictor", TINY_PREDICTOR, "--horizons", "1,2,4",
        "--trajectories", 4, "--seed", 2, "--bootstrap", 50, "--no-progress",
        "--out", tmp_path / "cli")
    want = json.loads((tmp_path / "cli" / "report.json").read_text())
    got = ljepa.report(data["slots"], [TINY_PREDICTOR], progress=False, **args)
    for k in ("results", "per_trajectory", "trajectories"):
        assert got[k] == want[k], k
    assert not (tmp_path / "py").exists()
    written = ljepa.report(data["slots"], [TINY_PREDICTOR], progress=False, out=tmp_path / "py",
                           **args)
    assert written["results"] == want["results"]
    assert (tmp_path / "py" / "report.md").read_text() == (tmp_path / "cli" / "report.md").read_text()


def test_finetune_is_the_cli_finetune_and_resumes(tmp_path, data):
    opts = dict(preset="v6e", steps=4, batch=4, eval_every=2, seed=1, mask=1)
    cli("finetune", "--init", TINY_PREDICTOR, "--slots", data["slots"], "--out", tmp_path / "cli",
        *[x for k, v in opts.items() for x in (f"--{k.replace('_', '-')}", v)], "--no-progress")
    seen = []
    evals = ljepa.finetune(TINY_PREDICTOR, data["slots"], tmp_path / "py", progress=False,
                           callback=seen.append, **opts)
    assert [s["step"] for s in seen] == [1, 2, 3, 4]
    assert [s["eval"] is not None for s in seen] == [False, True, False, True]
    assert [e["step"] for e in evals] == [0, 2, 4]  # the start is evaluated too
    want = load(tmp_path / "cli" / "checkpoint.safetensors")
    got = load(tmp_path / "py" / "checkpoint.safetensors")
    assert want.keys() == got.keys()
    for k in want:
        assert np.array_equal(want[k], got[k]), k

    # a callback that raises stops the run there; resume finishes it with the same weights
    class Stop(Exception):
        pass

    def stop_at_3(p):
        if p["step"] == 3:
            raise Stop("enough")

    with pytest.raises(Stop, match="enough"):
        ljepa.finetune(TINY_PREDICTOR, data["slots"], tmp_path / "killed", progress=False,
                       callback=stop_at_3, **opts)
    ljepa.finetune(TINY_PREDICTOR, data["slots"], tmp_path / "killed", progress=False,
                   resume=True, **opts)
    resumed = load(tmp_path / "killed" / "checkpoint.safetensors")
    for k in want:
        assert np.array_equal(resumed[k], want[k]), k
