#!/usr/bin/env python3
"""Loads every synthetic task file under DIR with LIBERO's own data path: robomimic 0.2.0's
SequenceDataset, built exactly as LIBERO's `libero/lifelong/datasets.py` (`get_dataset`) builds
it for `libero/lifelong/main.py`, with the observation keys and sequence length of LIBERO's
`configs/data/default.yaml`. Reads a few items of each and checks their shapes and values
against the file (read with h5py). Run by tests/synth_truth.rs, with the ground-truth side files
(`*_demo.truth.h5`) in the folder: it also checks that LIBERO's own file listings (`*.hdf5`, and
the `*hdf5` of its `scripts/check_dataset_integrity.py`) see only the task files.

    .venv/bin/python tests/reference/check_robomimic_loader.py DIR

robomimic 0.2.0 is installed without its dependencies (scripts/setup.sh): of them this path
needs only h5py, numpy, torch and tqdm, plus six (imported by robomimic.config).
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import robomimic
import robomimic.utils.file_utils as FileUtils
import robomimic.utils.obs_utils as ObsUtils
from robomimic.utils.dataset import SequenceDataset

# LIBERO configs/data/default.yaml: data.obs.modality and data.seq_len (frame_stack 1 is
# get_dataset's default, which main.py keeps)
OBS_MODALITY = {
    "rgb": ["agentview_rgb", "eye_in_hand_rgb"],
    "depth": [],
    "low_dim": ["gripper_states", "joint_states"],
}
SEQ_LEN = 10


def get_dataset(dataset_path, obs_modality, initialize_obs_utils=True, seq_len=1, frame_stack=1,
                filter_key=None, hdf5_cache_mode="low_dim"):
    """LIBERO's get_dataset, call for call (its signature and defaults)."""
    if initialize_obs_utils:
        ObsUtils.initialize_obs_utils_with_obs_specs({"obs": obs_modality})
    all_obs_keys = []
    for modality_name, modality_list in obs_modality.items():
        all_obs_keys += modality_list
    shape_meta = FileUtils.get_shape_metadata_from_dataset(
        dataset_path=dataset_path, all_obs_keys=all_obs_keys, verbose=False
    )
    dataset = SequenceDataset(
        hdf5_path=dataset_path,
        obs_keys=shape_meta["all_obs_keys"],
        dataset_keys=["actions"],
        load_next_obs=False,
        frame_stack=frame_stack,
        seq_length=seq_len,
        pad_frame_stack=True,
        pad_seq_length=True,
        get_pad_mask=False,
        goal_mode=None,
        hdf5_cache_mode=hdf5_cache_mode,
        hdf5_use_swmr=False,
        hdf5_normalize_obs=None,
        filter_by_attribute=filter_key,
    )
    return dataset, shape_meta


def check(cond, what):
    if not cond:
        raise SystemExit(f"FAILED: {what}")


def main(argv):
    if len(argv) != 2:
        raise SystemExit("usage: check_robomimic_loader.py DIR")
    root = Path(argv[1])
    check(robomimic.__version__ == "0.2.0", f"robomimic {robomimic.__version__}, expected 0.2.0 (LIBERO's pin)")
    files = sorted(root.glob("*/*_demo.hdf5"))
    check(files, f"{root}: no <suite>/<TASK>_demo.hdf5 files")
    side = sorted(root.glob("*/*_demo.truth.h5"))
    # LIBERO's listings: download_utils' glob("*.hdf5") per suite folder, check_dataset_integrity's rglob("*hdf5")
    listed = sorted(root.rglob("*hdf5"))
    check(listed == files and sorted(p for d in root.iterdir() if d.is_dir() for p in d.glob("*.hdf5")) == files,
          f"LIBERO's file listings see more than the task files: {[str(p) for p in listed if p not in files]}")
    total_items = 0
    for i, path in enumerate(files):
        # main.py initialises ObsUtils once, for the first task
        ds, meta = get_dataset(dataset_path=str(path), obs_modality=OBS_MODALITY,
                               initialize_obs_utils=(i == 0), seq_len=SEQ_LEN)
        with h5py.File(path, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda k: int(k[5:]))
            lengths = [int(f["data"][k].attrs["num_samples"]) for k in demos]
            hw = f["data"][demos[0]]["obs/agentview_rgb"].shape[1:3]
            check(meta["ac_dim"] == 7, f"{path}: ac_dim {meta['ac_dim']}")
            want_shapes = {"agentview_rgb": [3, *hw], "eye_in_hand_rgb": [3, *hw],
                           "gripper_states": [2], "joint_states": [7]}
            check(dict(meta["all_shapes"]) == want_shapes, f"{path}: shapes {dict(meta['all_shapes'])}")
            check(meta["use_images"], f"{path}: use_images")
            check(ds.n_demos == len(demos), f"{path}: {ds.n_demos} demos, file has {len(demos)}")
            # pad_seq_length: one sequence per step
            check(len(ds) == ds.total_num_sequences == sum(lengths), f"{path}: {len(ds)} sequences, {sum(lengths)} steps")
            # the first item of the first demo, one in the middle of a later one, and the last
            # item (its sequence padded with the demo's last frame)
            starts = np.cumsum([0] + lengths)
            picks = [0, int(starts[len(demos) // 2] + lengths[len(demos) // 2] // 2), len(ds) - 1]
            for idx in picks:
                d = int(np.searchsorted(starts, idx, side="right") - 1)
                t0 = idx - int(starts[d])
                g = f["data"][demos[d]]
                rows = [min(t0 + j, lengths[d] - 1) for j in range(SEQ_LEN)]
                item = ds[idx]
                check(sorted(item["obs"].keys()) == sorted(want_shapes), f"{path}[{idx}]: obs keys {list(item['obs'])}")
                for k, shape in want_shapes.items():
                    v = item["obs"][k]
                    check(v.shape == (SEQ_LEN, *shape) and v.dtype == np.float32, f"{path}[{idx}] {k}: {v.shape} {v.dtype}")
                    raw = g["obs"][k][()][rows]
                    if k.endswith("_rgb"):
                        # robomimic's image processing: HWC uint8 -> CHW float in [0, 1]
                        raw = np.transpose(raw, (0, 3, 1, 2)).astype(np.float32) / 255.0
                    check(np.allclose(v, raw, rtol=0, atol=1e-6), f"{path}[{idx}] {k}: values differ from the file")
                a = item["actions"]
                check(a.shape == (SEQ_LEN, 7), f"{path}[{idx}] actions: {a.shape}")
                check(np.allclose(a, g["actions"][()][rows].astype(np.float32)), f"{path}[{idx}] actions differ")
                total_items += 1
        del ds
    print(f"robomimic {robomimic.__version__} SequenceDataset read {len(files)} task files "
          f"({total_items} items checked; {len(side)} side files in the folder)")


if __name__ == "__main__":
    main(sys.argv)
