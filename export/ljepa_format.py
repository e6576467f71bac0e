"""The libero-jepa safetensors container: shared by every export script.

A file holds float32 tensors under names that mirror the PyTorch modules, and three metadata
entries: `ljepa.kind` (what it is), `ljepa.format_version`, and `ljepa.config` (the model
configuration as JSON). `ljepa.source` records where it came from (file name and SHA-256).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

import torch

FORMAT_VERSION = 1


class ExportError(Exception):
    """A checkpoint that cannot be exported; the message names the file and the problem."""


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_torch_checkpoint(path: str | os.PathLike):
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    try:
        # Lightning checkpoints pickle non-tensor state, so weights_only=False is required.
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated zip, not a torch file, missing classes ...
        raise ExportError(f"{path}: cannot be read as a PyTorch checkpoint ({type(e).__name__}: {e})") from e


def state_dict_of(obj, path) -> dict[str, torch.Tensor]:
    """A Lightning checkpoint's `state_dict`, or the object itself when it is a bare state_dict."""
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if isinstance(obj, torch.nn.Module):
        obj = obj.state_dict()
    if not isinstance(obj, dict) or not obj:
        raise ExportError(f"{path}: neither a Lightning checkpoint nor a state_dict (got {type(obj).__name__})")
    tensors = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise ExportError(f"{path}: the dictionary holds no tensors (keys: {sorted(obj)[:10]})")
    return tensors


def key_report(missing, unexpected, limit: int = 40) -> str:
    lines = []
    for title, keys in (("missing", sorted(missing)), ("unexpected", sorted(unexpected))):
        if keys:
            lines.append(f"  {len(keys)} {title} key(s):")
            lines += [f"    {k}" for k in keys[:limit]]
            if len(keys) > limit:
                lines.append(f"    ... and {len(keys) - limit} more")
    return "\n".join(lines)


def save_ljepa(path: str | os.PathLike, kind: str, config: dict, tensors: dict[str, torch.Tensor],
               source: dict | None = None) -> None:
    """Write atomically: a temporary file in the same folder, then rename."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {}
    for k, v in tensors.items():
        if not torch.is_floating_point(v):
            raise ExportError(f"tensor {k} has dtype {v.dtype}; only floating tensors are exported")
        if not torch.isfinite(v).all():
            raise ExportError(f"tensor {k} holds NaN or infinite values")
        out[k] = v.detach().to(torch.float32).contiguous().clone()
    meta = {
        "ljepa.kind": kind,
        "ljepa.format_version": str(FORMAT_VERSION),
        "ljepa.config": json.dumps(config, sort_keys=True),
    }
    if source is not None:
        meta["ljepa.source"] = json.dumps(source, sort_keys=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(out, tmp, metadata=meta)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def run_exporter(parser, export, describe, argv=None) -> int:
    """The command line of an exporter: parse, `export(checkpoint, out, args)` -> config, print
    `describe(args, config)`; an ExportError is one line on stderr and exit status 2."""
    args = parser.parse_args(argv)
    try:
        cfg = export(args.checkpoint, args.out, args)
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(describe(args, cfg))
    return 0
