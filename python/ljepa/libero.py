"""LIBERO's HDF5 task files with the toolkit's alignment rules (``ljepa extract``'s):
``open(path)`` returns a :class:`ljepa.LiberoFile`; ``demo_seed`` gives the slot-initialisation
seed ``extract`` used for a demo, so an :meth:`ljepa.Encoder.start` stream reproduces its slots;
``write_robomimic`` writes extracted slots as an observation key robomimic's ``SequenceDataset``
loads (``ljepa robomimic``)."""

from ._native import LiberoFile, demo_seed
from ._native import write_robomimic as _write_robomimic


def open(path):  # noqa: A001 - the module's one entry point, as h5py.File / gzip.open
    """Opens and checks a LIBERO (or OpenVLA no-noops, or ``ljepa synth``) task file."""
    return LiberoFile(path)


def write_robomimic(slots, data, out, key="slots", force=False):
    """Writes, for each task file of the extraction folder ``slots``, a sidecar of the LIBERO file
    (``data``: the folder the slots were extracted from, or one of its task files) under ``out``,
    at the slot file's relative path. In it ``data/demo_<i>/obs/<key>`` holds the demo's slots,
    float32 ``[T, N*D]`` with one row per raw step of the file (step ``t`` holds the slots of kept
    frame ``K * (t // K)``, clamped to the last kept frame; ``data/demo_<i>/<key>_frame_index``
    records it), and every other dataset is an HDF5 external link to the LIBERO file's, so
    robomimic's ``SequenceDataset`` loads ``<key>`` as a low-dim observation beside the images.
    Returns the written paths (``str``). Raises :class:`ljepa.InputError` when the slots and the
    data do not match or an output exists (unless ``force``)."""
    return [str(p) for p in _write_robomimic(slots, data, out, key, force)]


__all__ = ["LiberoFile", "demo_seed", "open", "write_robomimic"]
