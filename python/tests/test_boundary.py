"""The boundary behaves: every failure is an `ljepa.Error` with the CLI's message (and the
built-in class a caller would catch), compute releases the GIL, and no floating-point state of
the caller's thread changes."""

import threading
import time

import numpy as np
import pytest

import ljepa
from conftest import TINY_ENCODER, TINY_PREDICTOR, cli


@pytest.fixture(scope="module")
def enc():
    return ljepa.Encoder.load(TINY_ENCODER)


@pytest.fixture(scope="module")
def pred():
    return ljepa.Predictor.load(TINY_PREDICTOR)


def frames(t=4, size=40):
    return np.random.RandomState(0).randint(0, 256, (t, size, size, 3)).astype(np.uint8)


def slots_input(p, b=2):
    rs = np.random.RandomState(1)
    return (rs.randn(b, p.history, p.num_slots, p.slot_dim).astype(np.float32),
            rs.randn(b, p.history, p.action_width).astype(np.float32),
            rs.randn(b, p.history, p.proprio_dim).astype(np.float32))


def test_a_missing_file_is_a_file_not_found_error_with_the_cli_message(tmp_path):
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(ljepa.NotFoundError) as e:
        ljepa.Predictor.load(missing)
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ljepa.Error)
    p = cli("plan", "score", "--predictor", missing, "--history", missing, "--goal", missing,
            "--candidates", missing, "--out", tmp_path / "o.safetensors", check=False)
    assert p.returncode == 1
    assert f"error: {e.value}" in p.stderr
    with pytest.raises(FileNotFoundError):
        ljepa.SlotFolder(tmp_path)


def test_a_truncated_file_is_an_input_error(tmp_path):
    data = TINY_PREDICTOR.read_bytes()
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ljepa.InputError, match="truncated"):
        ljepa.Predictor.load(bad)


def test_the_wrong_kind_of_file_names_the_file(tmp_path):
    with pytest.raises(ljepa.InputError, match="encoder_hf.safetensors"):
        ljepa.Predictor.load(TINY_ENCODER)


def test_a_wrong_dtype_is_a_type_error(enc, pred):
    with pytest.raises(ljepa.DtypeError, match="dtype float32") as e:
        enc.encode(frames().astype(np.float32))
    assert isinstance(e.value, TypeError)
    s, a, p = slots_input(pred)
    with pytest.raises(TypeError, match="slots: got an array of dtype float64"):
        pred.predict(s.astype(np.float64), a, p)
    with pytest.raises(TypeError, match="slots: got a list"):
        pred.predict(s.tolist(), a, p)


def test_a_wrong_rank_is_a_value_error(enc, pred):
    with pytest.raises(ValueError, match=r"frames: shape \[40, 40, 3\]"):
        enc.encode(frames()[0])
    s, a, p = slots_input(pred)
    with pytest.raises(ljepa.InputError):
        pred.predict(s[0, 0], a, p)
    with pytest.raises(ljepa.InputError, match="history: shape"):
        pred.rollout(s[0], a, p)


def test_nan_is_refused_naming_the_input(pred):
    s, a, p = slots_input(pred)
    a[1, 0, 3] = np.nan
    with pytest.raises(ljepa.InputError, match="actions: holds a non-finite value"):
        pred.predict(s, a, p)


def test_a_slot_count_that_is_not_the_models(pred):
    s, a, p = slots_input(pred)
    wrong = np.concatenate([s, s[:, :, :1]], axis=2)
    with pytest.raises(ljepa.InputError, match="slot"):
        pred.predict(wrong, a, p)
    with pytest.raises(ljepa.InputError, match="history: shape"):
        pred.rollout(wrong, a, p)


def test_unknown_names_are_refused(enc, pred):
    s, a, p = slots_input(pred)
    with pytest.raises(ljepa.InputError, match="condition"):
        pred.rollout(s, a, p, condition="sideways")
    with pytest.raises(ljepa.InputError, match="flip"):
        enc.encode(frames(), flip="upside")
    with pytest.raises(ljepa.InputError, match="dtype"):
        ljepa.Encoder.load(TINY_ENCODER, dtype="f16")
    with pytest.raises(ljepa.InputError, match="elites"):
        ljepa.Planner(pred, samples=8, elites=9)
    with pytest.raises(ljepa.InputError, match="device"):
        ljepa.Encoder.load(TINY_ENCODER, device="tpu")


def test_non_contiguous_arrays_are_read_in_their_logical_order(enc, pred):
    f = frames(t=4)
    strided = np.ascontiguousarray(np.concatenate([f, f], axis=2))[:, :, ::2]
    assert not strided.flags["C_CONTIGUOUS"]
    assert np.array_equal(enc.encode(strided), enc.encode(np.ascontiguousarray(strided)))
    s, a, p = slots_input(pred)
    # Fortran order is contiguous too, but not in the logical order
    sf = np.asfortranarray(s)
    assert np.array_equal(pred.predict(sf, a, p), pred.predict(s, a, p))
    assert np.array_equal(enc.encode(np.asfortranarray(f)), enc.encode(f))


def test_compute_releases_the_gil(enc):
    clip = frames(t=120, size=64)
    enc.encode(clip[:2])  # warm
    ticks, stop = [0], threading.Event()

    def count():
        while not stop.is_set():
            ticks[0] += 1

    t = threading.Thread(target=count)
    t.start()
    try:
        time.sleep(0.05)
        before = ticks[0]
        t0 = time.perf_counter()
        enc.encode(clip)
        inside = ticks[0] - before
        seconds = time.perf_counter() - t0
    finally:
        stop.set()
        t.join()
    # holding the GIL, the counting thread would not run at all during the call
    assert seconds > 0.02, "the call was too short to tell"
    assert inside > 1000, f"the other thread counted {inside} in {seconds:.3f} s"


def test_the_callers_floating_point_state_is_left_as_it_was(enc, pred):
    tiny32 = np.array([1e-39], dtype=np.float32)
    assert tiny32[0] != 0  # a subnormal float32
    enc.encode(frames())
    s, a, p = slots_input(pred)
    rows = pred.required_action_rows(2)
    pred.rollout(s, np.concatenate([a] * rows, axis=1)[:, :rows], p, steps=2)
    ljepa.set_num_threads(2)
    enc.encode(frames())
    # with flush-to-zero / denormals-are-zero set on this thread both would be 0
    assert (tiny32 * np.float32(1.0))[0] == np.float32(1e-39)
    assert 1e-310 * 1.0 == 1e-310
    assert np.float64(5e-324) > 0
