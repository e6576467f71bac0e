#!/usr/bin/env python3
"""Export a C-JEPA predictor with its action/proprio encoders to one libero-jepa safetensors file.

Accepted checkpoint forms (docs/cjepa.md §1.3, §7):
  * a Lightning-style dict whose `state_dict` holds `model.predictor.*`, `model.action_encoder.*`,
    `model.proprio_encoder.*` (other entries, e.g. the frozen `model.encoder.*`, are ignored);
  * a bare predictor state_dict (`mask_token`, `time_pos_embed`, ...; the CLEVRER form), with the
    encoders' state_dicts in separate files given by --action-encoder / --proprio-encoder;
  * a whole pickled module (`torch.save(spt_module)`, the released PushT "object" checkpoints)
    whose classes are not installed: unknown classes are replaced by a generic stand-in while
    unpickling and the tensors are collected from `_parameters` / `_buffers` / `_modules`.

Action encoder: `patch_embed.{weight,bias}` is C-JEPA's Conv1d(k=1) ("linear", stored as-is with
its trailing kernel axis, [D, A, 1]); `{0,1,3}.{weight,bias}` is the LIBERO-JEPA MLP (Linear,
LayerNorm, GELU, Linear). What the weights cannot tell (tokens per frame, T_h vs T_p, heads, FAC,
slot L2 normalisation, masking) comes from the options and goes into the metadata.

    python export/export_predictor.py model.ckpt predictor.safetensors --num-slots 4 --history 3 --action-block 5
"""

from __future__ import annotations

import argparse
import io
import pickle
import re
import sys
import types
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from cjepa_ref import fixed_mask_indices  # noqa: E402
from ljepa_format import ExportError, key_report, run_exporter, save_ljepa, sha256_file, with_source_info  # noqa: E402

KIND = "cjepa_predictor"


# --------------------------------------------------------------------------------------------
# Unpickling without the training code


class StandIn:
    """Takes the place of any class the unpickler cannot import; keeps whatever state it is given."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        self.__dict__.setdefault("_standin_args", args)

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2 and (state[0] is None or isinstance(state[0], dict)):
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_standin_state"] = state

    def __call__(self, *args, **kwargs):  # a stand-in used as a factory in a REDUCE
        return StandIn()


def _standin_pickle_module(missing: list[str]) -> types.ModuleType:
    mod = types.ModuleType("ljepa_standin_pickle")

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            try:
                return super().find_class(module, name)
            except (ImportError, AttributeError):
                missing.append(f"{module}.{name}")
                return type(name, (StandIn,), {"__module__": f"standin:{module}"})

    mod.Unpickler = Unpickler
    mod.load = lambda f, **kw: Unpickler(f, **kw).load()
    mod.loads = lambda b, **kw: Unpickler(io.BytesIO(b), **kw).load()
    mod.Pickler = pickle.Pickler
    mod.dump = pickle.dump
    mod.dumps = pickle.dumps
    return mod


def load_checkpoint(path) -> tuple[object, list[str]]:
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    missing: list[str] = []
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_standin_pickle_module(missing))
    except Exception as e:
        raise ExportError(f"{path}: cannot be read as a PyTorch checkpoint ({type(e).__name__}: {e})") from e
    return obj, sorted(set(missing))


def collect_tensors(obj, prefix: str = "", out: dict | None = None, seen: set | None = None) -> dict:
    """Flat `a.b.c -> tensor` from a module tree (real or stand-in), a dict, or a Lightning checkpoint."""
    out = {} if out is None else out
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return out
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        out[prefix[:-1]] = obj
        return out
    d = getattr(obj, "__dict__", None)
    if isinstance(d, dict) and "_parameters" in d:  # nn.Module, installed or stand-in
        skip = d.get("_non_persistent_buffers_set", set()) or set()
        for k, v in (d.get("_parameters") or {}).items():
            if v is not None:
                out[prefix + k] = v
        for k, v in (d.get("_buffers") or {}).items():
            if v is not None and k not in skip:
                out[prefix + k] = v
        for k, v in (d.get("_modules") or {}).items():
            if v is not None:
                collect_tensors(v, f"{prefix}{k}.", out, seen)
        return out
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, StandIn) and isinstance(d, dict):
        items = ((k, v) for k, v in d.items() if not k.startswith("_standin"))
    else:
        return out
    for k, v in items:
        if isinstance(k, str):
            collect_tensors(v, f"{prefix}{k}.", out, seen)
    return out


def flat_state(obj, path) -> tuple[dict, str]:
    """(tensors, form) of a loaded checkpoint."""
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        return collect_tensors(obj["state_dict"]), "lightning"
    if isinstance(obj, dict):
        t = collect_tensors(obj)
        if t:
            return t, "state_dict"
    if isinstance(obj, (torch.nn.Module, StandIn)):
        t = collect_tensors(obj)
        if t:
            return t, "pickled_module"
    raise ExportError(f"{path}: neither a Lightning checkpoint, a state_dict nor a pickled module with tensors "
                      f"(got {type(obj).__name__})")


# --------------------------------------------------------------------------------------------
# Layout


def _sub(sd: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


def predictor_keys(depth: int) -> set[str]:
    keys = {"mask_token", "time_pos_embed", "id_projector.weight", "id_projector.bias",
            "transformer.norm.weight", "transformer.norm.bias", "to_out.weight", "to_out.bias"}
    for i in range(depth):
        p = f"transformer.layers.{i}."
        keys |= {p + "0.in_proj_weight", p + "0.in_proj_bias", p + "0.out_proj.weight", p + "0.out_proj.bias"}
        for j in (0, 1, 4):
            keys |= {f"{p}1.{j}.weight", f"{p}1.{j}.bias"}
    return keys


LINEAR_KEYS = {"patch_embed.weight", "patch_embed.bias"}
MLP_KEYS = {f"{i}.{w}" for i in (0, 1, 3) for w in ("weight", "bias")}


def split_layout(sd: dict, path) -> tuple[dict, dict, dict, str]:
    """(predictor, action encoder, proprio encoder) tensors under their own names, and the prefix found."""
    for prefix in ("model.", ""):
        if f"{prefix}predictor.mask_token" in sd:
            return (_sub(sd, prefix + "predictor."), _sub(sd, prefix + "action_encoder."),
                    _sub(sd, prefix + "proprio_encoder."), prefix + "predictor.")
    if "mask_token" in sd and "time_pos_embed" in sd:
        pred = {k: v for k, v in sd.items() if not k.startswith(("action_encoder.", "proprio_encoder."))}
        return pred, _sub(sd, "action_encoder."), _sub(sd, "proprio_encoder."), ""
    keys = sorted(sd)
    raise ExportError(
        f"{path}: not a C-JEPA predictor checkpoint this exporter knows: found none of "
        f"`model.predictor.mask_token` (Lightning / pickled spt.Module), `predictor.mask_token`, "
        f"or a bare predictor (`mask_token` + `time_pos_embed`).\n  first keys: {keys[:12]}")


def encoder_from_file(path, which: str) -> dict:
    obj, _ = load_checkpoint(path)
    sd, _ = flat_state(obj, path)
    for prefix in (f"model.{which}.", f"{which}."):
        sub = _sub(sd, prefix)
        if sub:
            return sub
    return sd


def encoder_kind(enc: dict, which: str, path) -> str:
    keys = set(enc)
    if not keys:
        return "none"
    if keys == LINEAR_KEYS:
        return "linear"
    if keys == MLP_KEYS and which == "action_encoder":
        return "mlp"
    want = "patch_embed.{weight,bias} (Conv1d k=1)" + (" or {0,1,3}.{weight,bias} (MLP)" if which == "action_encoder" else "")
    raise ExportError(f"{path}: {which} has an unknown layout; expected {want}:\n"
                      + key_report((LINEAR_KEYS if "patch_embed.weight" in keys or which != "action_encoder" else MLP_KEYS) - keys,
                                   keys - LINEAR_KEYS - MLP_KEYS))


def _count(sd: dict, pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in sd if (m := rx.match(k))}
    return max(idx) + 1 if idx else 0


def export(src, dst, args, source_info: dict | None = None) -> dict:
    """`source_info`: extra entries for the output's `ljepa.source` record (what a made checkpoint
    was made from), beside the checkpoint's own name, SHA-256 and form."""
    src = Path(src)
    obj, missing_classes = load_checkpoint(src)
    sd, form = flat_state(obj, src)
    pred, act, prop, prefix = split_layout(sd, src)
    if args.action_encoder:
        if act:
            raise ExportError(f"{src}: holds an action encoder already; --action-encoder {args.action_encoder} is ambiguous")
        act = encoder_from_file(args.action_encoder, "action_encoder")
        form += "+separate_encoders"
    if args.proprio_encoder:
        if prop:
            raise ExportError(f"{src}: holds a proprio encoder already; --proprio-encoder {args.proprio_encoder} is ambiguous")
        prop = encoder_from_file(args.proprio_encoder, "proprio_encoder")
        if "+separate_encoders" not in form:
            form += "+separate_encoders"
    if args.no_proprio:
        prop = {}

    depth = _count(pred, r"transformer\.layers\.(\d+)\.")
    expected = predictor_keys(depth)
    miss, unexp = expected - set(pred), set(pred) - expected
    if depth == 0 or miss or unexp:
        raise ExportError(f"{src}: the predictor (prefix `{prefix}`) does not have the C-JEPA layout "
                          f"(depth {depth} found):\n" + key_report(miss, unexp))
    d = pred["mask_token"].shape[-1]
    if tuple(pred["mask_token"].shape) != (1, 1, d):
        raise ExportError(f"{src}: mask_token has shape {tuple(pred['mask_token'].shape)}, expected (1,1,D)")
    pe = pred["time_pos_embed"]
    if pe.dim() != 4 or pe.shape[0] != 1 or pe.shape[2] != 1 or pe.shape[3] != d:
        raise ExportError(f"{src}: time_pos_embed has shape {tuple(pe.shape)}, expected (1,T,1,{d})")
    total = pe.shape[1]
    if not 1 <= args.history < total:
        raise ExportError(f"{src}: --history {args.history} must be in 1..{total - 1} (time table has T = {total} rows)")
    if d % args.heads:
        raise ExportError(f"{src}: slot dim {d} is not divisible by {args.heads} heads")
    mlp = pred["transformer.layers.0.1.1.weight"].shape[0]

    a_kind = encoder_kind(act, "action_encoder", src)
    p_kind = encoder_kind(prop, "proprio_encoder", src)
    cfg = {"num_slots": args.num_slots, "slot_dim": d, "history": args.history, "num_preds": total - args.history,
           "depth": depth, "heads": args.heads, "mlp_dim": mlp, "dropout": args.dropout, "ln_eps": args.ln_eps,
           "action_encoder": a_kind, "action_dim": 0, "action_block": 0, "action_mlp_hidden": 0,
           "proprio": p_kind != "none", "proprio_dim": 0, "fac": args.fac, "slot_l2norm": args.slot_l2norm}
    if a_kind != "none":
        w = act["patch_embed.weight"] if a_kind == "linear" else act["0.weight"]
        a_in = w.shape[1]
        if (a_kind == "linear" and tuple(w.shape) != (d, a_in, 1)) or act[("patch_embed." if a_kind == "linear" else "3.") + "bias"].shape[0] != d:
            raise ExportError(f"{src}: action encoder weight has shape {tuple(w.shape)}; it must map to the slot dim {d}")
        if a_in % args.action_block:
            raise ExportError(f"{src}: action encoder input {a_in} is not divisible by --action-block {args.action_block}")
        cfg.update(action_dim=a_in // args.action_block, action_block=args.action_block)
        if a_kind == "mlp":
            cfg["action_mlp_hidden"] = w.shape[0]
            if act["3.weight"].shape != (d, w.shape[0]):
                raise ExportError(f"{src}: action_encoder.3.weight has shape {tuple(act['3.weight'].shape)}, expected ({d},{w.shape[0]})")
    elif args.fac:
        raise ExportError(f"{src}: --fac needs an action token, but the checkpoint has no action encoder")
    if p_kind != "none":
        w = prop["patch_embed.weight"]
        if w.dim() != 3 or w.shape[0] != d or w.shape[2] != 1:
            raise ExportError(f"{src}: proprio_encoder.patch_embed.weight has shape {tuple(w.shape)}, expected ({d},P,1)")
        cfg["proprio_dim"] = w.shape[1]
    order = ["objects"] + (["proprio"] if cfg["proprio"] else []) + (["action"] if a_kind != "none" else [])
    cfg["token_order"] = order
    cfg["tokens_per_frame"] = args.num_slots + len(order) - 1
    if not 0 <= args.mask_k <= args.num_slots:
        raise ExportError(f"--mask-k {args.mask_k} must be in 0..{args.num_slots}")
    cfg["masking"] = {"k": args.mask_k, "mode": args.mask_mode,
                      "fixed_indices": fixed_mask_indices(args.num_slots, args.mask_k)}
    cfg["source_form"] = form
    cfg["source_sha256"] = sha256_file(src)

    tensors = {f"predictor.{k}": v for k, v in pred.items()}
    tensors |= {f"action_encoder.{k}": v for k, v in act.items()}
    tensors |= {f"proprio_encoder.{k}": v for k, v in prop.items()}
    source = {"file": src.name, "sha256": cfg["source_sha256"], "form": form}
    if missing_classes:
        source["stand_in_classes"] = missing_classes
    # the training step/epoch, when the checkpoint records them (Lightning does), lets `report`
    # plot the GT-Zero gap against training step for several checkpoints of one run
    if isinstance(obj, dict):
        for key in ("global_step", "epoch"):
            if isinstance(obj.get(key), int) and not isinstance(obj.get(key), bool):
                source[key] = obj[key]
    source = with_source_info(source, source_info)
    save_ljepa(dst, KIND, cfg, tensors, source=source)
    return cfg


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="Lightning .ckpt, a torch-saved state_dict, or a pickled spt.Module")
    p.add_argument("out", help="output .safetensors")
    p.add_argument("--num-slots", type=int, required=True, help="object slots per frame N (not in the weights)")
    p.add_argument("--history", type=int, required=True, help="history frames T_h (T_p = time-table rows - T_h)")
    p.add_argument("--heads", type=int, default=16, help="attention heads (default 16, i.e. 8 dims at D=128)")
    p.add_argument("--dropout", type=float, default=0.1, help="training dropout (default 0.1)")
    p.add_argument("--ln-eps", type=float, default=1e-5)
    p.add_argument("--action-block", type=int, default=1,
                   help="raw actions stacked per step (frameskip); action_dim = encoder input / block")
    p.add_argument("--action-encoder", help="separate action-encoder state_dict (with a bare predictor)")
    p.add_argument("--proprio-encoder", help="separate proprio-encoder state_dict (with a bare predictor)")
    p.add_argument("--no-proprio", action="store_true", help="leave the proprio token out even if an encoder is present")
    p.add_argument("--fac", action="store_true", help="future action conditioning: future action tokens carry actions")
    p.add_argument("--slot-l2norm", action="store_true", help="L2-normalise object slots before the predictor")
    p.add_argument("--mask-k", type=int, default=1, help="masked object slots in training (default 1)")
    p.add_argument("--mask-mode", choices=["fixed", "random"], default="fixed")
    return p


def describe(args, cfg) -> str:
    return (f"wrote {args.out}: {KIND} ({cfg['source_form']}), {cfg['num_slots']} slots x {cfg['slot_dim']}, "
            f"tokens {cfg['token_order']}, T_h {cfg['history']} T_p {cfg['num_preds']}, depth {cfg['depth']}, "
            f"action {cfg['action_encoder']} {cfg['action_dim']}x{cfg['action_block']}, proprio {cfg['proprio_dim']}")


def main(argv=None) -> int:
    return run_exporter(build_parser(), export, describe, argv)


if __name__ == "__main__":
    sys.exit(main())
