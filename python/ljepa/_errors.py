"""The exceptions of ``ljepa``: one base class, each kind also a subclass of the built-in
exception a Python caller would catch for it. Their messages are the ``ljepa`` command's."""


class Error(Exception):
    """Any failure reported by the toolkit."""


class NotFoundError(Error, FileNotFoundError):
    """A file or folder that was named does not exist."""


class FileAccessError(Error, OSError):
    """The operating system refused a read or a write (permissions, a full disk, ...)."""


class DtypeError(Error, TypeError):
    """An input of the wrong type or element type (e.g. float64 slots where float32 are expected)."""


class InputError(Error, ValueError):
    """A value, shape, configuration or file content that does not fit: wrong shapes, NaN,
    a truncated or foreign file, an option out of range, a slot count that is not the model's."""
