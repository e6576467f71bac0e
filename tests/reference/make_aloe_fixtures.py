#!/usr/bin/env python3
"""Make ALOE head parity fixtures: random weights -> SlotFormer's checkpoint form -> our export ->
reference outputs computed in float64.

    python tests/reference/make_aloe_fixtures.py --size tiny --out fixtures/aloe/tiny
    python tests/reference/make_aloe_fixtures.py --size full --out fixtures/full_aloe

One folder per configuration (OUT/<name>/):
  tiny:  mc_answer   both heads, vocabulary in SlotFormer's {"q_vocab": {word: id}} form
         l2norm_mc   slot L2 normalisation, no cls_answer_mlp (answer_vocab 0), a word list,
                     3 heads of 7 (odd widths everywhere)
  full:  clevrer     SlotFormer's CLEVRER size (docs/cjepa.md §4: 7 x 128 slots, 25 frames,
                     12 layers, d 144 = 18 x 8, vocab 82, Q 20, C 12, 22 answers), word->id dict
Files: aloe.pth (SlotFormer's {"state_dict": {"transformer_model.*"}}), vocab.json,
head.safetensors (the export), inputs.safetensors (slots [B,F,N,D] f32; question [B,Q],
choice [B,C], text [B,Q+C] word ids as int64, PAD tails of several lengths; mc_target [B],
answer_label [B]), expected.safetensors (float64: mc_logits [B], answer_logits [B,A] in eval;
mc_logits_drop, answer_logits_drop with dropout; dropmask_mc.{i}, dropmask_answer.{i}: the 0/1
keep masks (u8) of those forwards in the order they are used; torch_f32_mc_logits: PyTorch's own
float32 forward, for its distance to float64), grads.safetensors (float64: `loss` and `grad.<name>`
of L = BCE-with-logits(mc_logits_drop, mc_target) + CE(answer_logits_drop, answer_label), SlotFormer's
loss with weights 1 and 1, for every trained tensor; BCE alone without cls_answer_mlp;
`torch_f32_worst_rel`: the worst relative L2 error of PyTorch's own float32 gradients).
OUT/bad/ (tiny) holds checkpoints and vocabularies the exporter must refuse.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
import export_aloe  # noqa: E402
from aloe_ref import PAD_WORD, PREFIX, AloeConfig, AloeWrapper, mask_shapes, randomize_  # noqa: E402

B = 4


def configs(size: str) -> dict[str, tuple[AloeConfig, str]]:
    if size == "tiny":
        return {
            "mc_answer": (AloeConfig(slot_dim=6, num_slots=3, frames=2, input_dim=4, heads=2, layers=2, ffn_dim=16,
                                     cls_mlp_dim=8, question_len=4, choice_len=3, answer_vocab=5,
                                     vocab=[PAD_WORD] + [f"word{i}" for i in range(1, 9)]), "slotformer"),
            "l2norm_mc": (AloeConfig(slot_dim=5, num_slots=2, frames=3, input_dim=5, heads=3, layers=2, ffn_dim=12,
                                     cls_mlp_dim=6, question_len=3, choice_len=2, answer_vocab=0, slot_l2norm=True,
                                     vocab=[PAD_WORD] + [f"tok{i}" for i in range(1, 7)]), "list"),
        }
    return {"clevrer": (AloeConfig(), "dict")}


def write_vocab(cfg: AloeConfig, form: str, path: Path) -> None:
    """The vocabulary in one of the three accepted forms; SlotFormer spells the PAD word "PAD"."""
    words = ["PAD"] + cfg.vocab[1:]
    if form == "slotformer":
        obj = {"q_vocab": {w: i for i, w in enumerate(words)}, "a_vocab": {"PAD": 0, "yes": 1, "no": 2}}
    elif form == "dict":
        obj = {w: i for i, w in enumerate(words)}
    else:
        obj = words
    path.write_text(json.dumps(obj))


def export_args(cfg: AloeConfig, vocab: Path):
    argv = ["in", "out", "--vocab", str(vocab), "--num-slots", str(cfg.num_slots), "--frames", str(cfg.frames),
            "--question-len", str(cfg.question_len), "--choice-len", str(cfg.choice_len),
            "--dropout", str(cfg.dropout)]
    if cfg.slot_l2norm:
        argv.append("--slot-l2norm")
    return export_aloe.build_parser().parse_args(argv)


def ids_with_pad(g, b: int, n: int, vocab: int, keep: list[int]) -> torch.Tensor:
    """Word ids [b, n] in 1..vocab-1, sample i padded (id 0) after its first keep[i] tokens."""
    x = torch.randint(1, vocab, (b, n), generator=g)
    for i, k in enumerate(keep):
        x[i, k:] = 0
    return x


def make_inputs(cfg: AloeConfig, g) -> dict:
    v, q, c, t = len(cfg.vocab), cfg.question_len, cfg.choice_len, cfg.text_len
    return {
        "slots": torch.randn(B, cfg.frames, cfg.num_slots, cfg.slot_dim, generator=g) * 0.7,
        # no PAD; a short question; a short choice; both short
        "question": ids_with_pad(g, B, q, v, [q, max(1, q // 2), q, 1]),
        "choice": ids_with_pad(g, B, c, v, [c, c, 1, max(1, c - 1)]),
        "text": ids_with_pad(g, B, t, v, [t, t - 2, 1, t // 2]),
        "mc_target": torch.tensor([1.0, 0.0, 1.0, 0.0])[:B],
        "answer_label": torch.randint(0, max(cfg.answer_vocab, 1), (B,), generator=g).double(),
    }


def reference(wrapper: AloeWrapper, cfg: AloeConfig, inputs: dict, g) -> tuple[dict, dict]:
    head = wrapper.transformer_model
    f32 = {"torch_f32_mc_logits": None}
    with torch.no_grad():
        f32["torch_f32_mc_logits"] = head.float().eval().mc_logits(
            inputs["slots"], inputs["question"], inputs["choice"]).double()
    head = head.double().eval()
    x = {k: (v.double() if v.is_floating_point() else v) for k, v in inputs.items()}
    slots, q, c, t = x["slots"], x["question"], x["choice"], x["text"]
    out = dict(f32)
    n_masks = 4 * cfg.layers
    with torch.no_grad():
        out["mc_logits"] = head.mc_logits(slots, q, c)
        hand = head.mc_logits(slots, q, c, masks=[None] * n_masks)
        assert (out["mc_logits"] - hand).abs().max() < 1e-10, "hand-written path differs from torch's modules"
        if cfg.answer_vocab > 0:
            out["answer_logits"] = head.answer_logits(slots, t)
            hand = head.answer_logits(slots, t, masks=[None] * n_masks)
            assert (out["answer_logits"] - hand).abs().max() < 1e-10, "hand-written path differs (answers)"
    # the same with autograd on (torch's fast path is off then): equal too
    assert (head.mc_logits(slots, q, c).detach() - out["mc_logits"]).abs().max() < 1e-10
    # the fixtures must depend on the key-padding mask, or they would not test it
    head.mask_pad = False
    with torch.no_grad():
        unmasked = head.mc_logits(slots, q, c)
    head.mask_pad = True
    gap = (unmasked - out["mc_logits"]).abs()
    assert gap[0] == 0 and gap[1:].min() > 1e-3, f"PAD masking changes the logits too little: {gap.tolist()}"
    keep = 1.0 - cfg.dropout
    heads = ["mc"] + (["answer"] if cfg.answer_vocab > 0 else [])
    masks = {h: [(torch.rand(s, generator=g) < keep).to(torch.uint8) for s in mask_shapes(cfg, B)] for h in heads}
    head.zero_grad()
    mc = head.mc_logits(slots, q, c, masks=masks["mc"])
    loss = F.binary_cross_entropy_with_logits(mc, x["mc_target"])
    out["mc_logits_drop"] = mc.detach()
    if cfg.answer_vocab > 0:
        ans = head.answer_logits(slots, t, masks=masks["answer"])
        loss = loss + F.cross_entropy(ans, x["answer_label"].long())
        out["answer_logits_drop"] = ans.detach()
    assert (mc.detach() - out["mc_logits"]).abs().max() > 1e-3, "dropout changed nothing: a weak test"
    loss.backward()
    grads = {"loss": loss.detach().reshape(1)}
    for name, p in head.named_parameters():
        if not p.requires_grad:
            continue
        assert p.grad is not None, f"no torch gradient for {name}"
        grads[f"grad.{name}"] = p.grad.detach().clone()
    # for scale: PyTorch's own float32 gradients against these float64 ones (worst relative L2)
    h32 = copy.deepcopy(head).float()
    x32 = {k: (v.float() if v.is_floating_point() else v) for k, v in x.items()}
    loss32 = F.binary_cross_entropy_with_logits(h32.mc_logits(x32["slots"], q, c, masks=masks["mc"]), x32["mc_target"])
    if cfg.answer_vocab > 0:
        loss32 = loss32 + F.cross_entropy(h32.answer_logits(x32["slots"], t, masks=masks["answer"]),
                                          x32["answer_label"].long())
    loss32.backward()
    worst = 0.0
    for name, p in h32.named_parameters():
        if p.requires_grad:
            w = grads[f"grad.{name}"]
            worst = max(worst, ((p.grad.double() - w).norm() / w.norm().clamp_min(1e-300)).item())
    grads["torch_f32_worst_rel"] = torch.tensor([worst], dtype=torch.float64)
    for h, ms in masks.items():
        for i, m in enumerate(ms):
            out[f"dropmask_{h}.{i}"] = m
    return out, grads


def make_one(name: str, cfg: AloeConfig, vocab_form: str, out: Path, seed: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    wrapper = AloeWrapper(cfg)
    randomize_(wrapper, seed)
    sd = {k: v.detach().clone() for k, v in wrapper.state_dict().items()}
    assert all(k.startswith(PREFIX) for k in sd)
    torch.save({"state_dict": sd, "epoch": 3}, out / "aloe.pth")
    write_vocab(cfg, vocab_form, out / "vocab.json")
    exported = export_aloe.export(out / "aloe.pth", out / "head.safetensors", export_args(cfg, out / "vocab.json"))
    assert exported == cfg.to_json(), f"{name}: exported config {exported} differs from {cfg.to_json()}"
    g = torch.Generator().manual_seed(seed + 100)
    inputs = make_inputs(cfg, g)
    expected, grads = reference(wrapper, cfg, inputs, g)
    save_file({k: v.contiguous() for k, v in inputs.items()}, str(out / "inputs.safetensors"))
    save_file({k: v.contiguous() for k, v in expected.items()}, str(out / "expected.safetensors"))
    save_file({k: v.contiguous() for k, v in grads.items()}, str(out / "grads.safetensors"))
    f32_err = (expected["torch_f32_mc_logits"] - expected["mc_logits"]).abs().max().item()
    print(f"  {name}: d {cfg.d_model} ({cfg.heads} x {cfg.input_dim + 2}), L {cfg.seq_len}, {cfg.layers} layers, "
          f"vocab {len(cfg.vocab)} ({vocab_form}), answers {cfg.answer_vocab}; torch f32 vs f64 mc logits {f32_err:.2e}")


def make_bad(out: Path, cfg: AloeConfig) -> None:
    """Checkpoints and vocabularies the exporter must refuse, each with its own message."""
    out.mkdir(parents=True, exist_ok=True)
    sd = AloeWrapper(cfg).state_dict()
    bad = dict(sd)
    del bad[PREFIX + "transformer_encoder.layers.1.linear2.weight"]
    torch.save({"state_dict": bad}, out / "missing_tensor.pth")
    bad = dict(sd)
    bad[PREFIX + "mask_token"] = torch.zeros(1, cfg.slot_dim)  # the masked-object loss's token
    torch.save({"state_dict": bad}, out / "unexpected_tensor.pth")
    bad = dict(sd)
    bad[PREFIX + "transformer_encoder.layers.0.linear1.bias"] = torch.zeros(cfg.ffn_dim + 1)
    torch.save({"state_dict": bad}, out / "wrong_shape.pth")
    bad = dict(sd)
    bad[PREFIX + "transformer_encoder.pos_embedding"] = torch.zeros(1, cfg.seq_len + 3, cfg.d_model)
    torch.save({"state_dict": bad}, out / "wrong_positions.pth")
    (out / "vocab_short.json").write_text(json.dumps(["PAD"] + cfg.vocab[1:-1]))
    (out / "vocab_no_pad.json").write_text(json.dumps({w: i for i, w in enumerate(["the"] + cfg.vocab[1:])}))
    (out / "vocab_gap.json").write_text(json.dumps({"q_vocab": {"PAD": 0, "a": 1, "b": 5}, "a_vocab": {}}))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=["tiny", "full"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = Path(a.out)
    torch.manual_seed(a.seed)
    cfgs = configs(a.size)
    for i, (name, (cfg, form)) in enumerate(cfgs.items()):
        make_one(name, cfg, form, out / name, a.seed + 10 * i)
    if a.size == "tiny":
        make_bad(out / "bad", cfgs["mc_answer"][0])
    print(f"ALOE fixtures ({a.size}) written to {out}")


if __name__ == "__main__":
    main()
