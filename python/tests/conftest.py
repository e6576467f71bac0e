"""Shared set-up of the package's tests: the `ljepa` binary (the CLI the package must match),
the committed tiny fixtures, and one small synthetic LIBERO folder extracted with the tiny
encoder (made once per session)."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

ROOT = Path(__file__).resolve().parents[2]
LJEPA = ROOT / "target" / "release" / "ljepa"
TINY_ENCODER = ROOT / "fixtures" / "encoder" / "tiny" / "encoder_hf.safetensors"
TINY_PREDICTOR = ROOT / "fixtures" / "finetune" / "tiny" / "predictor.safetensors"


def cli(*args, check=True):
    """Runs the `ljepa` binary; returns the finished process."""
    if not LJEPA.exists():
        pytest.fail(f"{LJEPA} is missing: run `cargo build --release` first")
    p = subprocess.run(
        [str(LJEPA), *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, "RUST_LOG": "warn"},
    )
    if check and p.returncode != 0:
        pytest.fail(f"ljepa {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr}")
    return p


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    """A synthetic LIBERO folder (2 tasks × 6 demos) and its slots from the tiny encoder."""
    root = tmp_path_factory.mktemp("data")
    libero, slots = root / "libero", root / "slots"
    cli("synth", "--out", libero, "--tasks", 2, "--demos", 6, "--min-steps", 56,
        "--max-steps", 64, "--seed", 3, "--image-size", 64, "--no-truth")
    cli("extract", "--encoder", TINY_ENCODER, "--data", libero, "--out", slots, "--seed", 5)
    return {"libero": libero, "slots": slots}


def load(path):
    return load_file(str(path))


def save(path, tensors):
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(path))


def manifest(slots):
    return json.loads((Path(slots) / "manifest.json").read_text())
