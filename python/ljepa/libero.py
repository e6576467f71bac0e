"""LIBERO's HDF5 task files with the toolkit's alignment rules (``ljepa extract``'s):
``open(path)`` returns a :class:`ljepa.LiberoFile`; ``demo_seed`` gives the slot-initialisation
seed ``extract`` used for a demo, so an :meth:`ljepa.Encoder.start` stream reproduces its slots."""

from ._native import LiberoFile, demo_seed


def open(path):  # noqa: A001 - the module's one entry point, as h5py.File / gzip.open
    """Opens and checks a LIBERO (or OpenVLA no-noops, or ``ljepa synth``) task file."""
    return LiberoFile(path)


__all__ = ["LiberoFile", "demo_seed", "open"]
