"""libero-jepa in Python: the toolkit's encoder, predictor, planner, report and fine-tuning,
in-process (a thin pyo3 layer over the Rust library; numpy in and out).

The numbers are the ``ljepa`` command's for the same files, seeds and dtype, and do not depend
on the batch a caller passes nor on :func:`set_num_threads`. Compute releases the GIL.
See docs/python.md for a worked example of each part.
"""

from ._errors import DtypeError, Error, FileAccessError, InputError, NotFoundError
from ._native import (
    Encoder,
    EncoderStream,
    LiberoFile,
    Planner,
    Predictor,
    SlotFolder,
    demo_seed,
    finetune,
    get_num_threads,
    kernel_name,
    report,
    set_num_threads,
)

from . import libero  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "DtypeError",
    "Encoder",
    "EncoderStream",
    "Error",
    "FileAccessError",
    "InputError",
    "LiberoFile",
    "NotFoundError",
    "Planner",
    "Predictor",
    "SlotFolder",
    "demo_seed",
    "finetune",
    "get_num_threads",
    "kernel_name",
    "libero",
    "report",
    "set_num_threads",
]
