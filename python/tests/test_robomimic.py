"""``ljepa.libero.write_robomimic`` (= ``ljepa robomimic``): extracted slots as an observation key
that robomimic 0.2.0's own ``SequenceDataset`` loads beside the LIBERO file's images, one slot row
per raw step ("hold" alignment: step t holds kept frame K*floor(t/K)'s slots, clamped to the last
kept frame), from a sidecar whose other datasets are external links to the LIBERO file."""

from pathlib import Path

import h5py
import numpy as np
import pytest

import ljepa
from conftest import cli, manifest

robomimic = pytest.importorskip("robomimic")
import robomimic.utils.file_utils as FileUtils  # noqa: E402
import robomimic.utils.obs_utils as ObsUtils  # noqa: E402
from robomimic.utils.dataset import SequenceDataset  # noqa: E402

SEQ = 5
OBS = {"rgb": ["agentview_rgb"], "low_dim": ["slots", "gripper_states"]}


def dataset(path, cache_mode):
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": OBS})
    return SequenceDataset(
        hdf5_path=str(path),
        obs_keys=["agentview_rgb", "slots", "gripper_states"],
        dataset_keys=["actions"],
        load_next_obs=False,
        frame_stack=1,
        seq_length=SEQ,
        pad_frame_stack=True,
        pad_seq_length=True,
        get_pad_mask=False,
        goal_mode=None,
        hdf5_cache_mode=cache_mode,
        hdf5_use_swmr=False,
        hdf5_normalize_obs=None,
        filter_by_attribute=None,
    )


@pytest.fixture(scope="module")
def sidecars(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("robomimic")
    paths = ljepa.libero.write_robomimic(data["slots"], data["libero"], out)
    return out, paths


def test_written_files_and_attributes(data, sidecars):
    out, paths = sidecars
    m = manifest(data["slots"])
    assert sorted(paths) == sorted(str(out / t["output_file"]) for t in m["tasks"])
    for t in m["tasks"]:
        with h5py.File(out / t["output_file"], "r") as f:
            assert f.attrs["format"] == "ljepa-robomimic"
            assert f.attrs["alignment"] == "hold"
            assert f.attrs["source_sha256"] == t["source_sha256"]
            assert f.attrs["slots_file"] == t["output_file"]
            # the images are links into the LIBERO file, not copies
            link = f["data/demo_0"].get("obs", getlink=False).get("agentview_rgb", getlink=True)
            assert isinstance(link, h5py.ExternalLink)
            assert (out / t["output_file"]).parent.joinpath(link.filename).resolve() == (
                Path(data["libero"]) / t["source_file"]
            ).resolve()


@pytest.mark.parametrize("cache_mode", ["low_dim", "all"])
def test_sequence_dataset_loads_slots(data, sidecars, cache_mode):
    out, _ = sidecars
    m = manifest(data["slots"])
    k, n, d = m["frameskip"], m["num_slots"], m["slot_dim"]
    for t in m["tasks"]:
        path = out / t["output_file"]
        ObsUtils.initialize_obs_utils_with_obs_specs({"obs": OBS})
        meta = FileUtils.get_shape_metadata_from_dataset(
            dataset_path=str(path), all_obs_keys=["agentview_rgb", "slots", "gripper_states"], verbose=False
        )
        assert list(meta["all_shapes"]["slots"]) == [n * d]
        ds = dataset(path, cache_mode)
        with h5py.File(Path(data["slots"]) / t["output_file"], "r") as sf, h5py.File(
            Path(data["libero"]) / t["source_file"], "r"
        ) as lf:
            demos = sorted(lf["data"].keys(), key=lambda s: int(s[5:]))
            lengths = [lf["data"][g]["actions"].shape[0] for g in demos]
            assert ds.n_demos == len(demos) and len(ds) == sum(lengths)
            starts = np.cumsum([0] + lengths)
            picks = sorted({0, 3, int(starts[1]) + 7, int(starts[-1]) - 2, len(ds) - 1})
            for idx in picks:
                di = int(np.searchsorted(starts, idx, side="right") - 1)
                t0, tl = idx - int(starts[di]), lengths[di]
                kept = sf["data"][demos[di]]["slots"][()]  # [T', N, D]
                assert kept.shape[1:] == (n, d)
                item = ds[idx]
                got = item["obs"]["slots"]
                assert got.shape == (SEQ, n * d) and got.dtype == np.float32
                for j in range(SEQ):
                    step = min(t0 + j, tl - 1)  # pad_seq_length repeats the demo's last step
                    frame = min(step // k, kept.shape[0] - 1)
                    np.testing.assert_array_equal(got[j], kept[frame].reshape(-1))
                    assert sf["data"][demos[di]]["frame_index"][frame] == frame * k <= step
                rows = [min(t0 + j, tl - 1) for j in range(SEQ)]
                img = lf["data"][demos[di]]["obs/agentview_rgb"][()][rows]
                want = np.transpose(img, (0, 3, 1, 2)).astype(np.float32) / 255.0
                np.testing.assert_allclose(item["obs"]["agentview_rgb"], want, rtol=0, atol=1e-6)
                np.testing.assert_allclose(
                    item["actions"], lf["data"][demos[di]]["actions"][()][rows].astype(np.float32)
                )
        del ds


def test_same_as_cli(data, sidecars, tmp_path):
    out, _ = sidecars
    cli("robomimic", "--slots", data["slots"], "--data", data["libero"], "--out", tmp_path)
    for t in manifest(data["slots"])["tasks"]:
        with h5py.File(out / t["output_file"], "r") as a, h5py.File(tmp_path / t["output_file"], "r") as b:
            for g in a["data"]:
                np.testing.assert_array_equal(a["data"][g]["obs/slots"][()], b["data"][g]["obs/slots"][()])


def test_refusals(data, sidecars, tmp_path):
    out, _ = sidecars
    with pytest.raises(ljepa.InputError, match="exists .*--force"):
        ljepa.libero.write_robomimic(data["slots"], data["libero"], out)
    with pytest.raises(ljepa.InputError, match="does not hold it"):
        ljepa.libero.write_robomimic(data["slots"], tmp_path, tmp_path / "o")
    with pytest.raises(ljepa.InputError, match="already has an observation"):
        ljepa.libero.write_robomimic(data["slots"], data["libero"], tmp_path / "o", key="agentview_rgb")
    with pytest.raises(ljepa.Error, match="manifest"):
        ljepa.libero.write_robomimic(tmp_path, data["libero"], tmp_path / "o")
    assert not (tmp_path / "o").exists()
    # one task file given alone: only its sidecar
    t = manifest(data["slots"])["tasks"][1]
    paths = ljepa.libero.write_robomimic(data["slots"], Path(data["libero"]) / t["source_file"], tmp_path / "one")
    assert paths == [str(tmp_path / "one" / t["output_file"])]
    # force replaces
    assert ljepa.libero.write_robomimic(data["slots"], data["libero"], out, force=True)


def test_normalisation_statistics_and_swmr(data, sidecars):
    """robomimic's own z-scoring of low-dim keys (hdf5_normalize_obs; its 0.2.0 normaliser takes
    seq_length 1 only, for the file's own keys too) over the slots, opened as robomimic's training
    opens files (SWMR)."""
    out, _ = sidecars
    t = manifest(data["slots"])["tasks"][0]
    path = out / t["output_file"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": OBS})
    ds = SequenceDataset(hdf5_path=str(path), obs_keys=["slots"], dataset_keys=["actions"],
                         load_next_obs=False, seq_length=1, hdf5_use_swmr=True,
                         hdf5_normalize_obs=True, hdf5_cache_mode="low_dim")
    with h5py.File(path, "r") as f:
        rows = np.concatenate([f["data"][g]["obs/slots"][()] for g in f["data"]]).astype(np.float64)
    stats = ds.get_obs_normalization_stats()["slots"]
    np.testing.assert_allclose(stats["mean"][0], rows.mean(0), rtol=1e-5, atol=1e-6)
    with h5py.File(path, "r") as f:
        first = sorted(f["data"], key=lambda s: int(s[5:]))[0]
        x = f["data"][first]["obs/slots"][0]
    np.testing.assert_allclose(ds[0]["obs"]["slots"][0], (x - stats["mean"][0]) / stats["std"][0], rtol=1e-5, atol=1e-5)
    del ds
