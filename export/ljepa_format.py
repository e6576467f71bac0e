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
    atomic_save_file(out, path, meta)


# safetensors dtype names of the torch dtypes written here
_ST_DTYPES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.float64: "F64",
              torch.int64: "I64", torch.int32: "I32", torch.uint8: "U8", torch.bool: "BOOL"}


def safetensors_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """A safetensors file, byte for byte the same for the same tensors and metadata: the header's
    keys sorted, the tensors stored in name order. (safetensors' own save_file writes the metadata
    in hash-map order, which differs from run to run, so a remade file would change its SHA-256,
    and everything keyed on it — extraction folders, resumable runs — would refuse it.)"""
    header: dict[str, object] = {"__metadata__": dict(sorted(metadata.items()))}
    blobs, offset = [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        if t.dtype not in _ST_DTYPES:
            raise ExportError(f"tensor {name}: dtype {t.dtype} cannot be stored")
        raw = t.view(torch.int16).numpy().tobytes() if t.dtype == torch.bfloat16 else t.numpy().tobytes()
        header[name] = {"dtype": _ST_DTYPES[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)  # the data starts 8-byte aligned
    return len(h).to_bytes(8, "little") + h + b"".join(blobs)


def atomic_save_file(tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str]) -> None:
    """A deterministic safetensors file (safetensors_bytes) under a temporary name in the same
    folder, then renamed: a killed writer never leaves a half-written file under `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = safetensors_bytes(tensors, metadata)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def with_source_info(source: dict, info: dict | None) -> dict:
    """`source` (what an export was made from) plus the maker's extra entries, which may not
    override the checkpoint's own name and hash."""
    if info:
        clash = set(info) & set(source)
        if clash:
            raise ExportError(f"source_info may not override {sorted(clash)}")
        source = {**source, **info}
    return source


def read_trained_tensors(path: Path, kind: str, want: dict[str, torch.Tensor], what: str, hint: str):
    """The committed float16 tensors of a trained demo part (`ljepa.kind` = `kind`), widened to
    float32 and checked against the module's state `want` (every tensor, nothing else, same
    shapes), and the training record of its `ljepa.training` metadata."""
    from safetensors import safe_open

    if not path.is_file():
        raise ExportError(f"{path}: the trained {what} tensors are missing ({hint})")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("ljepa.kind") != kind:
        raise ExportError(f"{path}: not the trained {what} (ljepa.kind {meta.get('ljepa.kind')!r}, expected {kind!r})")
    missing, unexpected = set(want) - set(tensors), set(tensors) - set(want)
    if missing or unexpected:
        raise ExportError(f"{path}: not the {what} tensors: missing {sorted(missing)[:5]}, "
                          f"unexpected {sorted(unexpected)[:5]}")
    for k, v in want.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise ExportError(f"{path}: {k} is {tuple(tensors[k].shape)}, expected {tuple(v.shape)}")
    return {k: t.to(torch.float32) for k, t in tensors.items()}, json.loads(meta["ljepa.training"])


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
