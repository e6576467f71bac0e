#!/usr/bin/env python3
"""Export a VideoSAUR checkpoint (C-JEPA / VideoSAUR public code) to one libero-jepa safetensors file.

Accepts a Lightning checkpoint (`state_dict` inside) or a bare state_dict, with the backbone under
either naming of docs/videosaur.md §4: transformers-4.x Dinov2 names (the C-JEPA
"_hf" checkpoints; features after the final LayerNorm) or timm names (official VideoSAUR; no final
LayerNorm). The training codebase need not be installed: only tensors are read.

The output holds every tensor under its HF-4.x module name, the position table already resampled
to the encoder's input grid exactly as the source code would do it at run time
(`encoder.module.backbone.embeddings.position_embeddings_resampled`), and the configuration as JSON
in the metadata. Anything it does not recognise is refused with the missing and unexpected keys.

    python export/export_videosaur.py model.ckpt encoder.safetensors [--no-decoder]
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from ljepa_format import (ExportError, key_report, load_torch_checkpoint, run_exporter, save_ljepa,  # noqa: E402
                          sha256_file, state_dict_of, with_source_info)
from videosaur_ref import resample_pos_table  # noqa: E402

KIND = "videosaur_encoder"
BB = "encoder.module.backbone."
HF_PROBE = BB + "encoder.layer.0.attention.attention.query.weight"
TIMM_PROBE = BB + "model.blocks.0.attn.qkv.weight"
RESAMPLED = BB + "embeddings.position_embeddings_resampled"


def detect_naming(sd: dict) -> str:
    if TIMM_PROBE in sd:
        return "timm"
    if HF_PROBE in sd:
        return "hf"
    return "unknown"


def timm_to_hf(sd: dict) -> dict:
    """timm backbone names -> transformers-4.x names (q/k/v are row blocks of qkv)."""
    out = {}
    tp = BB + "model."
    for k, v in sd.items():
        if not k.startswith(tp):
            out[k] = v
            continue
        name = k[len(tp):]
        m = re.fullmatch(r"blocks\.(\d+)\.(.+)", name)
        if name == "cls_token":
            out[BB + "embeddings.cls_token"] = v
        elif name == "pos_embed":
            out[BB + "embeddings.position_embeddings"] = v
        elif name.startswith("patch_embed.proj."):
            out[BB + "embeddings.patch_embeddings.projection." + name.split(".")[-1]] = v
        elif name.startswith("norm."):
            # present only in hand-made timm dumps; the feature extractor never applies it
            continue
        elif m:
            i, rest = m.group(1), m.group(2)
            lp = f"{BB}encoder.layer.{i}."
            if rest.startswith("attn.qkv."):
                leaf = rest.split(".")[-1]
                d = v.shape[0] // 3
                for j, part in enumerate(("query", "key", "value")):
                    out[f"{lp}attention.attention.{part}.{leaf}"] = v[j * d:(j + 1) * d]
            elif rest.startswith("attn.proj."):
                out[lp + "attention.output.dense." + rest.split(".")[-1]] = v
            elif rest == "ls1.gamma":
                out[lp + "layer_scale1.lambda1"] = v
            elif rest == "ls2.gamma":
                out[lp + "layer_scale2.lambda1"] = v
            else:  # norm1, norm2, mlp.fc1, mlp.fc2 keep their names
                out[lp + rest] = v
        else:
            out[k] = v  # reported as unexpected below
    return out


def _count(sd: dict, pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in sd if (m := rx.match(k))}
    return max(idx) + 1 if idx else 0


def _shape(sd, key, path):
    if key not in sd:
        raise ExportError(f"{path}: unrecognised VideoSAUR layout, tensor {key} is missing")
    return tuple(sd[key].shape)


def infer_config(sd: dict, path, args, naming: str) -> dict:
    hidden = _shape(sd, BB + "embeddings.cls_token", path)[-1]
    n_layers = _count(sd, re.escape(BB) + r"encoder\.layer\.(\d+)\.")
    patch = _shape(sd, BB + "embeddings.patch_embeddings.projection.weight", path)[-1]
    n_pos = _shape(sd, BB + "embeddings.position_embeddings", path)[1] - 1
    source_grid = int(round(math.sqrt(n_pos)))
    if source_grid ** 2 != n_pos:
        raise ExportError(f"{path}: position_embeddings has {n_pos} patch rows, not a square grid")
    if args.image_size % patch:
        raise ExportError(f"{path}: image size {args.image_size} is not a multiple of the patch size {patch}")
    grid = args.image_size // patch
    if naming == "timm":
        pos_interp = "none" if source_grid == grid else "bicubic_antialias"
    else:
        pos_interp = args.pos_interp
    heads = args.backbone_heads or max(1, hidden // 64)
    if hidden % heads:
        raise ExportError(f"{path}: backbone width {hidden} is not divisible by {heads} heads")
    ot = "encoder.module.output_transform.layers."
    pp = "processor.module."
    pred_blocks = _count(sd, re.escape(pp) + r"predictor\.blocks\.(\d+)\.")
    if pred_blocks == 0:
        raise ExportError(f"{path}: unrecognised VideoSAUR layout, no processor.module.predictor.blocks.*")
    cfg = {
        "image_size": args.image_size,
        "backbone": {
            "hidden_size": hidden,
            "num_layers": n_layers,
            "num_heads": heads,
            "mlp_dim": _shape(sd, BB + "encoder.layer.0.mlp.fc1.weight", path)[0],
            "patch_size": patch,
            "source_grid": source_grid,
            "layer_norm_eps": 1e-6,
            "naming": naming,
            "final_layernorm": naming == "hf",
            "pos_interp": pos_interp,
        },
        "feature_mlp_hidden": _shape(sd, ot + "1.weight", path)[0],
        "slot_dim": _shape(sd, ot + "3.weight", path)[0],
        "num_slots": args.num_slots,
        "kvq_dim": _shape(sd, pp + "corrector.to_q.weight", path)[0],
        "n_iters": args.n_iters,
        "n_iters_first": args.n_iters_first,
        "slot_attention_eps": 1e-8,
        "ln_eps": 1e-5,
        "predictor_blocks": pred_blocks,
        "predictor_heads": args.predictor_heads,
        "predictor_mlp_dim": _shape(sd, pp + "predictor.blocks.0.linear1.weight", path)[0],
        "decoder": None,
        "image_mean": [0.485, 0.456, 0.406],
        "image_std": [0.229, 0.224, 0.225],
    }
    has_decoder = any(k.startswith("decoder.") for k in sd)
    if has_decoder and not args.no_decoder:
        dp = "decoder.module."
        n_render = _count(sd, re.escape(dp) + r"renderer\.layers\.(\d+)\.")
        cfg["decoder"] = {
            "num_blocks": _count(sd, re.escape(dp) + r"allocator\.blocks\.(\d+)\."),
            "num_heads": args.decoder_heads,
            "mlp_dim": _shape(sd, dp + "allocator.blocks.0.linear1.weight", path)[0],
            "renderer_dims": [_shape(sd, f"{dp}renderer.layers.{i}.weight", path)[0]
                              for i in range(0, n_render, 2)],
            "output_dim": _shape(sd, dp + "output_transform.weight", path)[0],
        }
        n_patches = _shape(sd, dp + "pos_emb", path)[1]
        if n_patches != grid * grid:
            raise ExportError(f"{path}: decoder.module.pos_emb has {n_patches} positions but a "
                              f"{args.image_size}-px input gives {grid * grid} patches (wrong --image-size?)")
    for name, d, h in (("predictor", cfg["slot_dim"], cfg["predictor_heads"]),
                       ("decoder", cfg["slot_dim"], (cfg["decoder"] or {}).get("num_heads", 1))):
        if d % h:
            raise ExportError(f"{path}: slot dim {d} is not divisible by {h} {name} heads")
    return cfg


def expected_keys(cfg: dict) -> set[str]:
    b = cfg["backbone"]
    keys = {"initializer.mean", "initializer.log_std",
            BB + "embeddings.cls_token", BB + "embeddings.position_embeddings",
            BB + "embeddings.patch_embeddings.projection.weight",
            BB + "embeddings.patch_embeddings.projection.bias"}
    for i in range(b["num_layers"]):
        lp = f"{BB}encoder.layer.{i}."
        for m in ("norm1", "attention.attention.query", "attention.attention.key", "attention.attention.value",
                  "attention.output.dense", "norm2", "mlp.fc1", "mlp.fc2"):
            keys |= {lp + m + ".weight", lp + m + ".bias"}
        keys |= {lp + "layer_scale1.lambda1", lp + "layer_scale2.lambda1"}
    if b["final_layernorm"]:
        keys |= {BB + "layernorm.weight", BB + "layernorm.bias"}
    for i in (0, 1, 3):
        keys |= {f"encoder.module.output_transform.layers.{i}.weight", f"encoder.module.output_transform.layers.{i}.bias"}
    c = "processor.module.corrector."
    keys |= {c + "to_k.weight", c + "to_v.weight", c + "to_q.weight", c + "gru.weight_ih", c + "gru.weight_hh",
             c + "gru.bias_ih", c + "gru.bias_hh", c + "norm_features.weight", c + "norm_features.bias",
             c + "norm_slots.weight", c + "norm_slots.bias"}

    def block(prefix):
        return {prefix + m + s for m in ("self_attn.qkv", "self_attn.out_proj", "linear1", "linear2", "norm1", "norm2")
                for s in (".weight", ".bias")}

    for j in range(cfg["predictor_blocks"]):
        keys |= block(f"processor.module.predictor.blocks.{j}.")
    dc = cfg["decoder"]
    if dc is not None:
        dp = "decoder.module."
        keys.add(dp + "pos_emb")
        for j in range(dc["num_blocks"]):
            keys |= block(f"{dp}allocator.blocks.{j}.")
        for i in range(len(dc["renderer_dims"])):
            keys |= {f"{dp}renderer.layers.{2 * i}.weight", f"{dp}renderer.layers.{2 * i}.bias"}
        keys |= {dp + "to_q.weight", dp + "to_k.weight", dp + "output_transform.weight", dp + "output_transform.bias"}
        for n in ("norm_q", "norm_k", "norm_memory"):
            keys |= {f"{dp}{n}.weight", f"{dp}{n}.bias"}
    return keys


def export(src, dst, args, source_info: dict | None = None) -> dict:
    """`source_info`: extra entries for the output's `ljepa.source` record (what a made checkpoint
    was made from), beside the checkpoint's own name and SHA-256."""
    src = Path(src)
    sd = state_dict_of(load_torch_checkpoint(src), src)
    naming = detect_naming(sd)
    if naming == "unknown":
        keys = sorted(sd)
        raise ExportError(
            f"{src}: not a VideoSAUR checkpoint this exporter knows: found neither {HF_PROBE} (HF-4.x backbone) "
            f"nor {TIMM_PROBE} (timm backbone).\n"
            + key_report([HF_PROBE + "  (or " + TIMM_PROBE + ")"], keys))
    if naming == "timm":
        sd = timm_to_hf(sd)
    sd.pop(BB + "embeddings.mask_token", None)  # present in HF checkpoints, never used
    if args.no_decoder:
        sd = {k: v for k, v in sd.items() if not k.startswith("decoder.")}
    cfg = infer_config(sd, src, args, naming)
    expected = expected_keys(cfg)
    missing, unexpected = expected - set(sd), set(sd) - expected
    if missing or unexpected:
        raise ExportError(f"{src}: the state_dict does not have the VideoSAUR layout "
                          f"(backbone naming {naming}):\n" + key_report(missing, unexpected))
    b = cfg["backbone"]
    tensors = {k: sd[k] for k in sorted(expected)}
    tensors[RESAMPLED] = resample_pos_table(sd[BB + "embeddings.position_embeddings"].float(),
                                            args.image_size // b["patch_size"], b["pos_interp"])
    source = {"file": src.name, "sha256": sha256_file(src)}
    source = with_source_info(source, source_info)
    save_ljepa(dst, KIND, cfg, tensors, source=source)
    return cfg


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="Lightning .ckpt or a torch-saved state_dict")
    p.add_argument("out", help="output .safetensors")
    p.add_argument("--image-size", type=int, default=196, help="encoder input side in pixels (default 196)")
    p.add_argument("--num-slots", type=int, default=7, help="slots per frame (not stored in the weights; default 7)")
    p.add_argument("--n-iters", type=int, default=2, help="slot-attention iterations per frame (default 2)")
    p.add_argument("--n-iters-first", type=int, default=3, help="iterations on the first frame of a scan (default 3)")
    p.add_argument("--backbone-heads", type=int, default=0, help="DINOv2 heads (default: width / 64)")
    p.add_argument("--predictor-heads", type=int, default=4, help="transition-predictor heads (default 4)")
    p.add_argument("--decoder-heads", type=int, default=4, help="SlotMixer allocator heads (default 4)")
    p.add_argument("--no-decoder", action="store_true", help="leave the SlotMixer decoder out")
    p.add_argument("--pos-interp", default="bicubic", choices=["bicubic", "bicubic_legacy"],
                   help="HF position-table resize: transformers >= 4.45 (bicubic, default) or <= 4.44 (bicubic_legacy)")
    return p


def describe(args, cfg) -> str:
    b = cfg["backbone"]
    return (f"wrote {args.out}: {KIND}, backbone {b['naming']} {b['num_layers']}x{b['hidden_size']} "
            f"(final LN {'on' if b['final_layernorm'] else 'off'}, pos {b['pos_interp']}), "
            f"{cfg['num_slots']} slots x {cfg['slot_dim']}, decoder {'yes' if cfg['decoder'] else 'no'}")


def main(argv=None) -> int:
    return run_exporter(build_parser(), export, describe, argv)


if __name__ == "__main__":
    sys.exit(main())
