#!/usr/bin/env python3
"""Export SlotFormer's ALOE head (CLEVRER VQA) to a libero-jepa `aloe_head` safetensors file, and
back (--to-torch).

    python export/export_aloe.py model.pth aloe.safetensors --vocab CLEVRER_vocab.json
    python export/export_aloe.py --to-torch aloe.safetensors model.pth [--ema] [--check INPUTS OUT]

Accepted checkpoints (docs/cjepa.md §4.5, docs/formats.md §2.3): SlotFormer's file, a dict whose
`state_dict` holds the head under `transformer_model.` (its CLEVRERAloe wrapper); the same dict
saved bare; or the head's own state_dict (no prefix). The exported tensors carry the head's own
names, without the prefix. `mask_token` / `mask_obj_fc.*` (the masked-object loss, off in every
SlotFormer config) are refused like any other unexpected key.

The configuration comes from the tensor shapes: d_model from `CLS`, the layers from the keys,
input_dim from `q_embedding` (width + 2), heads = d_model / (input_dim + 2), the slot width from
`vision_in_proj`, the FFN and MLP widths, answer_vocab from `cls_answer_mlp.2` (0 when the head has
no cls_answer_mlp). What the weights cannot tell (slots per frame, frames, question and choice
lengths: their sum is fixed by pos_embedding's rows, which is checked) comes from the options,
whose defaults are SlotFormer's CLEVRER values, and goes into `ljepa.config` with the vocabulary.

The vocabulary file (--vocab) is JSON in any of three forms: a list of words (index = id); a
{word: id} dict; or SlotFormer's CLEVRER_vocab.json, {"q_vocab": {word: id}, "a_vocab": {...}}
(its question vocabulary is used). Ids must be exactly 0..V-1 with V = q_embedding's rows, and id
0 must be the PAD word (SlotFormer spells it "PAD"); it is stored as "<pad>".

--to-torch writes the file's tensors back as SlotFormer's checkpoint form, {"state_dict":
{"transformer_model." + name: tensor}}, loaded into the reference module (tests/reference/aloe_ref.py)
with strict=True first; --check also runs that module (float64, eval) on INPUTS (slots,
question, choice, text) and writes its mc_logits (and answer_logits) to OUT.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("export", "tests/reference",)]
from aloe_ref import FLAG_VALUES, PAD_WORD, PREFIX, AloeConfig, AloeWrapper  # noqa: E402
from ljepa_format import ExportError, key_report, load_torch_checkpoint, run_exporter, save_ljepa, sha256_file  # noqa: E402

KIND = "aloe_head"
PAD_SPELLINGS = ("PAD", "<pad>", "<PAD>", "pad")


def expected_shapes(cfg: AloeConfig) -> dict[str, tuple]:
    """Every tensor of the head and its shape (the Rust `Aloe::tensor_shapes`)."""
    d, f, h = cfg.d_model, cfg.ffn_dim, cfg.cls_mlp_dim
    out = {name: (2,) for name in FLAG_VALUES}
    out["CLS"] = (1, 1, d)
    out["transformer_encoder.pos_embedding"] = (1, cfg.seq_len, d)
    for i in range(cfg.layers):
        p = f"transformer_encoder.layers.{i}."
        out |= {p + "self_attn.in_proj_weight": (3 * d, d), p + "self_attn.in_proj_bias": (3 * d,),
                p + "self_attn.out_proj.weight": (d, d), p + "self_attn.out_proj.bias": (d,),
                p + "linear1.weight": (f, d), p + "linear1.bias": (f,),
                p + "linear2.weight": (d, f), p + "linear2.bias": (d,),
                p + "norm1.weight": (d,), p + "norm1.bias": (d,), p + "norm2.weight": (d,), p + "norm2.bias": (d,)}
    out["q_embedding.weight"] = (len(cfg.vocab), cfg.input_dim - 2)
    out["q_in_proj.weight"], out["q_in_proj.bias"] = (d, cfg.input_dim + 2), (d,)
    mlps = (["cls_answer_mlp"] if cfg.answer_vocab > 0 else []) + ["mc_answer_mlp"]
    for m in mlps:
        o = cfg.answer_vocab if m == "cls_answer_mlp" else 1
        out |= {f"{m}.0.weight": (h, d), f"{m}.0.bias": (h,), f"{m}.2.weight": (o, h), f"{m}.2.bias": (o,)}
    out["vision_in_proj.weight"], out["vision_in_proj.bias"] = (d, cfg.slot_dim + 2), (d,)
    return out


def head_tensors(obj, path) -> tuple[dict, str]:
    """The head's tensors under its own names, and the form the checkpoint had."""
    form = "slotformer"
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        sd = obj["state_dict"]
    elif isinstance(obj, torch.nn.Module):
        sd, form = obj.state_dict(), "module"
    elif isinstance(obj, dict):
        sd, form = obj, "state_dict"
    else:
        raise ExportError(f"{path}: neither SlotFormer's checkpoint ({{'state_dict': ...}}) nor a state_dict "
                          f"(got {type(obj).__name__})")
    sd = {k: v for k, v in sd.items() if isinstance(v, torch.Tensor)}
    for prefix in ("module." + PREFIX, PREFIX):
        sub = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
        if sub:
            rest = sorted(k for k in sd if not k.startswith(prefix))
            if rest:
                raise ExportError(f"{path}: holds tensors outside `{prefix}`, which is not SlotFormer's layout:\n"
                                  + key_report([], rest))
            return sub, form + f" (prefix {prefix})"
    if "CLS" in sd and "transformer_encoder.pos_embedding" in sd:
        return sd, form + " (no prefix)"
    raise ExportError(f"{path}: not an ALOE head checkpoint: found neither `{PREFIX}CLS` (SlotFormer's file) nor "
                      f"`CLS` + `transformer_encoder.pos_embedding` (the head's own state_dict).\n"
                      f"  first keys: {sorted(sd)[:12]}")


def read_vocab(path, rows: int) -> tuple[list[str], str]:
    """(words by id, the file's form) from a vocabulary JSON file (see the module docstring)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{path}: no such vocabulary file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: not a readable JSON vocabulary ({type(e).__name__}: {e})") from e
    form = "list"
    if isinstance(obj, dict) and isinstance(obj.get("q_vocab"), dict):
        obj, form = obj["q_vocab"], "slotformer q_vocab"
    if isinstance(obj, dict):
        if form == "list":
            form = "word->id"
        by_id: dict[int, str] = {}
        for w, i in obj.items():
            if not isinstance(i, int) or isinstance(i, bool):
                raise ExportError(f"{path}: word {w!r} has id {i!r}; a word->id vocabulary needs integer ids")
            if i in by_id:
                raise ExportError(f"{path}: words {by_id[i]!r} and {w!r} share id {i}")
            by_id[i] = w
        if sorted(by_id) != list(range(len(by_id))):
            raise ExportError(f"{path}: ids are not 0..{len(by_id) - 1} (missing: "
                              f"{sorted(set(range(len(by_id))) - set(by_id))[:10]})")
        words = [by_id[i] for i in range(len(by_id))]
    elif isinstance(obj, list):
        words = obj
    else:
        raise ExportError(f"{path}: a vocabulary is a list of words, a word->id dict or "
                          f"{{\"q_vocab\": {{word: id}}}}; got {type(obj).__name__}")
    if not all(isinstance(w, str) and w for w in words):
        raise ExportError(f"{path}: every word must be a non-empty string")
    if len(set(words)) != len(words):
        dup = sorted({w for w in words if words.count(w) > 1})
        raise ExportError(f"{path}: words appear twice: {dup[:10]}")
    if len(words) != rows:
        raise ExportError(f"{path}: {len(words)} words, but q_embedding has {rows} rows")
    if words[0] not in PAD_SPELLINGS:
        raise ExportError(f"{path}: id 0 is {words[0]!r}; it must be the PAD word (one of {PAD_SPELLINGS})")
    if PAD_WORD in words[1:]:
        raise ExportError(f"{path}: {PAD_WORD!r} appears at an id other than 0")
    return [PAD_WORD] + words[1:], form


def _count(keys, pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in keys if (m := rx.match(k))}
    return max(idx) + 1 if idx else 0


def infer_config(sd: dict, args, path) -> AloeConfig:
    def shape(name):
        if name not in sd:
            raise ExportError(f"{path}: tensor `{name}` is missing (needed to read the configuration)")
        return tuple(sd[name].shape)

    cls = shape("CLS")
    if len(cls) != 3 or cls[:2] != (1, 1):
        raise ExportError(f"{path}: CLS has shape {cls}, expected (1, 1, d_model)")
    d = cls[2]
    emb = shape("q_embedding.weight")
    if len(emb) != 2:
        raise ExportError(f"{path}: q_embedding.weight has shape {emb}, expected (vocab, input_dim - 2)")
    input_dim = emb[1] + 2
    width = input_dim + 2
    if d % width:
        raise ExportError(f"{path}: d_model {d} is not a multiple of the token width {width} = input_dim + 2 "
                          f"(SlotFormer's d_model = (input_dim + 2) x heads)")
    vis = shape("vision_in_proj.weight")
    mc = shape("mc_answer_mlp.0.weight")
    ans = tuple(sd["cls_answer_mlp.2.weight"].shape) if "cls_answer_mlp.2.weight" in sd else None
    cfg = AloeConfig(slot_dim=vis[1] - 2, num_slots=args.num_slots, frames=args.frames, input_dim=input_dim,
                     heads=d // width, layers=_count(sd, r"transformer_encoder\.layers\.(\d+)\."),
                     ffn_dim=shape("transformer_encoder.layers.0.linear1.weight")[0], cls_mlp_dim=mc[0],
                     question_len=args.question_len, choice_len=args.choice_len,
                     answer_vocab=ans[0] if ans else 0, dropout=args.dropout, ln_eps=args.ln_eps,
                     slot_l2norm=args.slot_l2norm, vocab=[PAD_WORD] * emb[0])
    pos = shape("transformer_encoder.pos_embedding")
    if len(pos) != 3 or pos[1] != cfg.seq_len:
        raise ExportError(f"{path}: transformer_encoder.pos_embedding has shape {pos}, but --num-slots "
                          f"{cfg.num_slots} --frames {cfg.frames} --question-len {cfg.question_len} --choice-len "
                          f"{cfg.choice_len} need 1 + {cfg.frames}x{cfg.num_slots} + {cfg.text_len} = {cfg.seq_len} "
                          f"positions")
    if cfg.layers == 0:
        raise ExportError(f"{path}: no transformer_encoder.layers.* tensors")
    return cfg


def export(src, dst, args) -> dict:
    src = Path(src)
    sd, form = head_tensors(load_torch_checkpoint(src), src)
    cfg = infer_config(sd, args, src)
    cfg.vocab, vocab_form = read_vocab(args.vocab, len(cfg.vocab))
    want = expected_shapes(cfg)
    missing, unexpected = set(want) - set(sd), set(sd) - set(want)
    if missing or unexpected:
        raise ExportError(f"{src}: does not have the ALOE layout of its configuration ({cfg.layers} layers, d_model "
                          f"{cfg.d_model}, answer_vocab {cfg.answer_vocab}):\n" + key_report(missing, unexpected))
    wrong = [f"    {k}: {tuple(sd[k].shape)}, expected {want[k]}" for k in sorted(want) if tuple(sd[k].shape) != want[k]]
    if wrong:
        raise ExportError(f"{src}: tensors of the wrong shape for its configuration:\n" + "\n".join(wrong))
    for name, v in FLAG_VALUES.items():
        if not torch.equal(sd[name].float(), torch.tensor(v)):
            raise ExportError(f"{src}: the fixed flag {name} is {sd[name].tolist()}, SlotFormer's is {list(v)}")
    source = {"file": src.name, "sha256": sha256_file(src), "form": form,
              "vocab_file": Path(args.vocab).name, "vocab_sha256": sha256_file(args.vocab), "vocab_form": vocab_form}
    save_ljepa(dst, KIND, cfg.to_json(), sd, source=source)
    return cfg.to_json()


# --------------------------------------------------------------------------------------------
# Back to torch


def read_file(path, use_ema: bool = False) -> tuple[AloeConfig, dict]:
    """(config, the head's state_dict) of an aloe_head file (an export or a Rust training run)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as e:
        raise ExportError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from e
    if meta.get("ljepa.kind") != KIND:
        raise ExportError(f"{path}: holds a `{meta.get('ljepa.kind')}`, not an `{KIND}`")
    cfg = AloeConfig.from_json(json.loads(meta["ljepa.config"]))
    sd = {k: v for k, v in tensors.items() if not k.startswith(("ema.", "optim."))}
    if use_ema:
        ema = {k[len("ema."):]: v for k, v in tensors.items() if k.startswith("ema.")}
        if not ema:
            raise ExportError(f"{path}: holds no EMA weights (`ema.*`)")
        sd.update(ema)
    return cfg, sd


def to_torch(src, dst, use_ema: bool = False, check=None) -> AloeConfig:
    cfg, sd = read_file(src, use_ema)
    model = AloeWrapper(cfg)
    prefixed = {PREFIX + k: v for k, v in sd.items()}
    try:
        model.load_state_dict(prefixed, strict=True)  # the point: SlotFormer's module tree, strict
    except RuntimeError as e:
        raise ExportError(f"{src}: its tensors do not load into SlotFormer's module: {e}") from e
    torch.save({"state_dict": model.state_dict()}, dst)
    if check:
        from safetensors.torch import load_file, save_file
        x = load_file(check[0])
        head = model.transformer_model.double().eval()
        out = {}
        with torch.no_grad():
            slots = x["slots"].double()
            out["mc_logits"] = head.mc_logits(slots, x["question"].long(), x["choice"].long())
            if cfg.answer_vocab > 0 and "text" in x:
                out["answer_logits"] = head.answer_logits(slots, x["text"].long())
        save_file({k: v.contiguous() for k, v in out.items()}, check[1])
    return cfg


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="SlotFormer checkpoint (.pth), or with --to-torch an aloe_head .safetensors")
    p.add_argument("out", help="output .safetensors (or with --to-torch the .pth to write)")
    p.add_argument("--vocab", help="question vocabulary JSON (list, word->id dict, or SlotFormer's CLEVRER_vocab.json)")
    p.add_argument("--num-slots", type=int, default=7, help="slots per frame N (default 7, CLEVRER)")
    p.add_argument("--frames", type=int, default=25, help="frames per sample F (default 25)")
    p.add_argument("--question-len", type=int, default=20, help="question tokens Q (default 20)")
    p.add_argument("--choice-len", type=int, default=12, help="choice tokens C (default 12)")
    p.add_argument("--dropout", type=float, default=0.1, help="training dropout (default 0.1)")
    p.add_argument("--ln-eps", type=float, default=1e-5)
    p.add_argument("--slot-l2norm", action="store_true", help="L2-normalise each input slot (ours, not SlotFormer's)")
    p.add_argument("--to-torch", action="store_true", help="the other way: aloe_head file -> SlotFormer .pth")
    p.add_argument("--ema", action="store_true", help="with --to-torch: take a training checkpoint's EMA weights")
    p.add_argument("--check", nargs=2, metavar=("INPUTS", "OUT"),
                   help="with --to-torch: run the loaded module on INPUTS and write its logits to OUT")
    return p


def describe(args, cfg) -> str:
    return (f"wrote {args.out}: {KIND}, {cfg['layers']} layers, d_model {(cfg['input_dim'] + 2) * cfg['heads']} "
            f"({cfg['heads']} heads of {cfg['input_dim'] + 2}), {cfg['frames']} frames x {cfg['num_slots']} slots x "
            f"{cfg['slot_dim']}, text {cfg['question_len']}+{cfg['choice_len']}, vocab {len(cfg['vocab'])}, "
            f"answers {cfg['answer_vocab']}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.to_torch:
        try:
            cfg = to_torch(args.checkpoint, args.out, args.ema, args.check)
        except ExportError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}: SlotFormer state_dict ({len(expected_shapes(cfg))} tensors under `{PREFIX}`, "
              f"strict load OK)")
        return 0
    if not args.vocab:
        parser.error("--vocab is required to export (the words of the question vocabulary)")
    return run_exporter(parser, export, describe, argv)


if __name__ == "__main__":
    sys.exit(main())
