#!/usr/bin/env python3
"""Make C-JEPA predictor parity fixtures: random weights -> checkpoints in each public form -> our
export -> reference outputs computed in float64.

    python tests/reference/make_predictor_fixtures.py --size tiny --out fixtures/predictor/tiny
    python tests/reference/make_predictor_fixtures.py --size full --out fixtures/full/predictor

One folder per configuration (OUT/<name>/):
  pusht        C-JEPA PushT AP layout (linear encoders, proprio, k=1 fixed), from a whole pickled
               spt.Module whose classes are not installed; also exported from a Lightning dict and
               from bare state_dicts, and the three exports are checked to be identical
  clevrer      video-only MaskedSlotPredictor, bare predictor state_dict
  libero       the paper's options: MLP action encoder 7x4, proprio 8, slot L2 norm, k=3 random,
               bare predictor + separate encoder state_dicts
  libero_fac   MLP action encoder, no proprio, FAC on, no L2 norm, k=3 fixed, Lightning dict
Files: predictor.safetensors (the export), inputs.safetensors (slots [B,T,N,D], actions [B,T,A],
proprio [B,T,P], masked [k]), expected.safetensors (float64: tokens [B,T,S,D]; infer_h{n}
[B,T_p,S,D] for n = 1..T_h; train and train_drop [B,T,S,D]; dropmask.{i}: the 0/1 keep masks of
train_drop in the order the forward uses them).
OUT/bad/ holds checkpoints the exporter must refuse.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import textwrap
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

ROOT = Path(__file__).resolve().parents[2]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("tests/reference", "export",)]
import export_predictor  # noqa: E402
from cjepa_ref import CJepaModel, PredictorConfig, fixed_mask_indices, randomize_, rollout  # noqa: E402

B = 2


def configs(size: str) -> dict[str, tuple[PredictorConfig, str]]:
    if size == "tiny":
        base = dict(slot_dim=16, depth=2, heads=4, mlp_dim=32)
        return {
            "pusht": (PredictorConfig(num_slots=3, history=3, num_preds=1, action_encoder="linear", action_dim=2,
                                      action_block=5, proprio=True, proprio_dim=4, mask_k=1, **base), "pickled"),
            "clevrer": (PredictorConfig(num_slots=4, history=4, num_preds=3, action_encoder="none", proprio=False,
                                        mask_k=2, **base), "bare"),
            "libero": (PredictorConfig(num_slots=4, history=4, num_preds=2, action_encoder="mlp", action_dim=7,
                                       action_block=4, action_mlp_hidden=24, proprio=True, proprio_dim=8,
                                       slot_l2norm=True, mask_k=2, mask_mode="random", **base), "separate"),
            "libero_fac": (PredictorConfig(num_slots=4, history=4, num_preds=2, action_encoder="mlp", action_dim=7,
                                           action_block=4, action_mlp_hidden=24, proprio=False, fac=True,
                                           mask_k=2, **base), "lightning"),
        }
    base = dict(slot_dim=128, depth=6, heads=16, mlp_dim=2048)
    return {
        "pusht": (PredictorConfig(num_slots=4, history=3, num_preds=1, action_encoder="linear", action_dim=2,
                                  action_block=5, proprio=True, proprio_dim=4, mask_k=1, **base), "pickled"),
        "clevrer": (PredictorConfig(num_slots=7, history=6, num_preds=10, action_encoder="none", proprio=False,
                                    mask_k=4, **base), "bare"),
        "libero": (PredictorConfig(num_slots=7, history=5, num_preds=3, action_encoder="mlp", action_dim=7,
                                   action_block=4, action_mlp_hidden=128, proprio=True, proprio_dim=8,
                                   slot_l2norm=True, mask_k=3, mask_mode="random", **base), "separate"),
        "libero_fac": (PredictorConfig(num_slots=7, history=5, num_preds=3, action_encoder="mlp", action_dim=7,
                                       action_block=4, action_mlp_hidden=128, proprio=False, fac=True,
                                       mask_k=3, **base), "lightning"),
    }


def export_args(cfg: PredictorConfig, *extra: str):
    argv = ["in", "out", "--num-slots", str(cfg.num_slots), "--history", str(cfg.history), "--heads", str(cfg.heads),
            "--dropout", str(cfg.dropout), "--mask-k", str(cfg.mask_k), "--mask-mode", cfg.mask_mode]
    if cfg.has_action:
        argv += ["--action-block", str(cfg.action_block)]
    if cfg.fac:
        argv.append("--fac")
    if cfg.slot_l2norm:
        argv.append("--slot-l2norm")
    return export_predictor.build_parser().parse_args(argv + list(extra))


FAKE_MODULES = {
    "src/__init__.py": "",
    "src/cjepa_predictor.py": """
        import cjepa_ref as _r
        class MaskedSlotPredictor(_r.MaskedSlotPredictor):
            pass
        class MaskedSlot_AP_Predictor(MaskedSlotPredictor):
            pass
        class NonCausalTransformer(_r.NonCausalTransformer):
            pass
    """,
    "src/world_models/__init__.py": "",
    "src/world_models/dinowm_causal_AP_node.py": """
        import torch
        class EvalOnly(torch.nn.Module):
            def __init__(self, backbone):
                super().__init__()
                self.backbone = backbone
        class CausalWM_AP(torch.nn.Module):
            def __init__(self, predictor, action_encoder, proprio_encoder, encoder):
                super().__init__()
                self.encoder = EvalOnly(encoder)
                self.predictor = predictor
                self.action_encoder = action_encoder
                self.proprio_encoder = proprio_encoder
                self.history_size = 3
    """,
    "stable_worldmodel/__init__.py": "",
    "stable_worldmodel/wm/__init__.py": "",
    "stable_worldmodel/wm/dinowm.py": """
        import cjepa_ref as _r
        class Embedder(_r.Embedder):
            pass
    """,
    "stable_pretraining/__init__.py": """
        import torch
        class Module(torch.nn.Module):
            def __init__(self, model):
                super().__init__()
                self.model = model
                self.optim = {"predictor": {"lr": 5e-4}, "action_encoder": {"lr": 5e-4}}
    """,
}


def save_pickled_module(model: CJepaModel, path: Path) -> None:
    """torch.save of a whole spt.Module, its classes living in packages that are then removed."""
    tmp = Path(tempfile.mkdtemp(prefix="fake_cjepa_"))
    try:
        for rel, src in FAKE_MODULES.items():
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(textwrap.dedent(src))
        sys.path.insert(0, str(tmp))
        import importlib
        cp = importlib.import_module("src.cjepa_predictor")
        wm = importlib.import_module("src.world_models.dinowm_causal_AP_node")
        dw = importlib.import_module("stable_worldmodel.wm.dinowm")
        spt = importlib.import_module("stable_pretraining")
        pred_cls = cp.MaskedSlot_AP_Predictor if model.cfg.has_action else cp.MaskedSlotPredictor
        model.predictor.__class__ = pred_cls
        model.predictor.transformer.__class__ = cp.NonCausalTransformer
        model.action_encoder.__class__ = dw.Embedder
        model.proprio_encoder.__class__ = dw.Embedder
        backbone = torch.nn.Linear(8, 8)
        whole = spt.Module(wm.CausalWM_AP(model.predictor, model.action_encoder, model.proprio_encoder, backbone))
        del model.predictor.cfg  # a dataclass of cjepa_ref; the real predictor keeps plain attributes
        torch.save(whole, path)
        model.predictor.cfg = model.cfg
    finally:
        sys.path.remove(str(tmp))
        for name in list(sys.modules):
            if name.split(".")[0] in ("src", "stable_worldmodel", "stable_pretraining"):
                del sys.modules[name]
        shutil.rmtree(tmp)


def reference(model: CJepaModel, cfg: PredictorConfig, g: torch.Generator, masked: list[int]):
    t = cfg.history + cfg.num_preds
    n, d = cfg.num_slots, cfg.slot_dim
    inputs = {"slots": torch.randn(B, t, n, d, generator=g) * 0.7}
    if cfg.has_action:
        inputs["actions"] = torch.randn(B, t, cfg.action_dim * cfg.action_block, generator=g)
    if cfg.proprio:
        inputs["proprio"] = torch.randn(B, t, cfg.proprio_dim, generator=g)
    inputs["masked"] = torch.tensor(masked, dtype=torch.float32)
    m = model.double().eval()
    x = {k: v.double() for k, v in inputs.items()}
    out = {}
    with torch.no_grad():
        tokens = m.tokens(x["slots"], x.get("actions"), x.get("proprio"))
        out["tokens"] = tokens
        fa = tokens[:, cfg.history:, -1] if cfg.fac else None
        for h in range(1, cfg.history + 1):
            out[f"infer_h{h}"] = m.predictor.inference(tokens[:, cfg.history - h:cfg.history], fa)
        hist = tokens[:, :cfg.history]
        train = m.predictor(hist, masked, fa)
        # the hand path over the raw parameters agrees with torch's own modules
        hand = m.predictor(hist, masked, fa, masks=[None] * (3 * cfg.depth))
        assert (train - hand).abs().max() < 1e-10, "hand-written transformer path differs from torch's"
        out["train"] = train
        s = cfg.tokens_per_frame
        seq = (cfg.history + cfg.num_preds) * s
        shapes = []
        for _ in range(cfg.depth):
            shapes += [(B, cfg.heads, seq, seq), (B, seq, cfg.mlp_dim), (B, seq, d)]
        keep = 1.0 - cfg.dropout
        masks = [(torch.rand(sh, generator=g) < keep).double() for sh in shapes]
        out["train_drop"] = m.predictor(hist, masked, fa, masks=masks)
        for i, mk in enumerate(masks):
            out[f"dropmask.{i}"] = mk
    # float64 as computed (the Rust F64 path is compared at 1e-9); the keep masks are 0/1
    return inputs, {k: (v.float() if k.startswith("dropmask") else v).contiguous() for k, v in out.items()}


def make_grads(model: CJepaModel, cfg: PredictorConfig, inputs: dict, expected: dict, g: torch.Generator,
               out: Path) -> None:
    """grads.safetensors: `weights` R [B,T,S,D] and `grad.<param>` of L = sum(R * train_drop) for every
    parameter (predictor and encoders, through the token building), float64 (for the fine-tuning
    issue's gradient parity and for checking that the Rust training path is differentiable)."""
    m = model.double().train(False)
    x = {k: v.double() for k, v in inputs.items()}
    masked = [int(i) for i in inputs["masked"].tolist()]
    masks = [expected[f"dropmask.{i}"].double() for i in range(3 * cfg.depth)]
    tokens = m.tokens(x["slots"], x.get("actions"), x.get("proprio"))
    fa = tokens[:, cfg.history:, -1] if cfg.fac else None
    pred = m.predictor(tokens[:, :cfg.history], masked, fa, masks=masks)
    r = torch.randn(pred.shape, generator=g, dtype=torch.float64)
    m.zero_grad()
    (r * pred).sum().backward()
    grads = {"weights": r}
    for name, p in m.named_parameters():
        assert p.grad is not None, f"no torch gradient for {name}"
        grads[f"grad.{name}"] = p.grad.detach().clone()
    save_file({k: v.contiguous() for k, v in grads.items()}, str(out / "grads.safetensors"))


ROLLOUT_STEPS = 5
# Relative margin every Hungarian matching of the rollout fixtures must have, so that float32
# rounding cannot pick the other matching: tiny fixtures are also checked in F32; full-size
# rollouts only in F64 (slot L2 normalisation makes relative margins small at D = 128).
MIN_GAP = {"tiny": 2e-5, "full": 1e-9}


def make_rollout(model: CJepaModel, cfg: PredictorConfig, g: torch.Generator, out: Path, min_gap: float) -> None:
    """rollout_inputs: slots [B,T_h,N,D], actions [B,T_h+k+T_p,A], proprio [B,T_h,P];
    rollout_expected: the token grids [B,k,S,D] of each case (float64)."""
    th, k = cfg.history, ROLLOUT_STEPS
    cases = {"s1_on": (th, 1, True), "sP_on": (th, cfg.num_preds, True), "s1_off": (th, 1, False),
             "short_s1_on": (min(2, th), 1, True)}
    for _attempt in range(50):  # redraw inputs until no matching is a near-tie
        inputs = {"slots": torch.randn(B, th, cfg.num_slots, cfg.slot_dim, generator=g) * 0.7}
        if cfg.has_action:
            inputs["actions"] = torch.randn(B, th + k + cfg.num_preds, cfg.action_dim * cfg.action_block, generator=g)
        if cfg.proprio:
            inputs["proprio"] = torch.randn(B, th, cfg.proprio_dim, generator=g)
        x = {k_: v.double() for k_, v in inputs.items()}
        exp, gaps = {}, []
        with torch.no_grad():
            for name, (h, stride, reorder) in cases.items():
                sl = x["slots"][:, th - h:]
                pr = x["proprio"][:, th - h:] if cfg.proprio else None
                ac = x["actions"][:, th - h:] if cfg.has_action else None
                exp[name] = rollout(model, sl, ac, pr, k, stride, reorder, gaps).contiguous()
        if min(gaps) > min_gap:
            break
    else:
        raise RuntimeError("could not draw rollout inputs without near-tied matchings")
    assert (exp["s1_on"] - exp["s1_off"]).abs().max() > 1e-3, "reordering changed nothing: a weak test"
    save_file({k_: v.contiguous() for k_, v in inputs.items()}, str(out / "rollout_inputs.safetensors"))
    save_file(exp, str(out / "rollout_expected.safetensors"))


def same_tensors(a: Path, b: Path) -> None:
    x, y = load_file(str(a)), load_file(str(b))
    assert x.keys() == y.keys(), f"{a} and {b} hold different tensors"
    for k in x:
        assert torch.equal(x[k], y[k]), f"{a} and {b} differ in {k}"


def make_one(name: str, cfg: PredictorConfig, form: str, out: Path, seed: int, min_gap: float) -> None:
    out.mkdir(parents=True, exist_ok=True)
    model = CJepaModel(cfg)
    randomize_(model, seed)
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    pred_sd = {k[len("predictor."):]: v for k, v in sd.items() if k.startswith("predictor.")}
    extra = []
    if form == "pickled":
        save_pickled_module(model, out / "object.ckpt")
        src = out / "object.ckpt"
        # the same weights as a Lightning dict and as bare state_dicts must export identically
        lightning = {"model." + k: v for k, v in sd.items()}
        lightning["model.encoder.backbone.weight"] = torch.zeros(8, 8)
        torch.save({"state_dict": lightning, "epoch": 30}, out / "lightning.ckpt")
        torch.save(pred_sd, out / "predictor_bare.ckpt")
        torch.save(model.action_encoder.state_dict(), out / "action_encoder.ckpt")
        torch.save(model.proprio_encoder.state_dict(), out / "proprio_encoder.ckpt")
        export_predictor.export(out / "lightning.ckpt", out / "predictor_lightning.safetensors", export_args(cfg))
        export_predictor.export(out / "predictor_bare.ckpt", out / "predictor_bare.safetensors",
                                export_args(cfg, "--action-encoder", str(out / "action_encoder.ckpt"),
                                            "--proprio-encoder", str(out / "proprio_encoder.ckpt")))
    elif form == "bare":
        src = out / "predictor.ckpt"
        torch.save(pred_sd, src)
    elif form == "separate":
        src = out / "predictor.ckpt"
        torch.save(pred_sd, src)
        torch.save(model.action_encoder.state_dict(), out / "action_encoder.ckpt")
        extra += ["--action-encoder", str(out / "action_encoder.ckpt")]
        if cfg.proprio:
            torch.save(model.proprio_encoder.state_dict(), out / "proprio_encoder.ckpt")
            extra += ["--proprio-encoder", str(out / "proprio_encoder.ckpt")]
    elif form == "lightning":
        src = out / "lightning.ckpt"
        torch.save({"state_dict": {"model." + k: v for k, v in sd.items()}, "epoch": 1}, src)
    else:
        raise ValueError(form)
    exported = export_predictor.export(src, out / "predictor.safetensors", export_args(cfg, *extra))
    if form == "pickled":
        for other in ("predictor_lightning.safetensors", "predictor_bare.safetensors"):
            same_tensors(out / "predictor.safetensors", out / other)
        meta = load_meta(out / "predictor.safetensors")
        assert "src.cjepa_predictor.MaskedSlot_AP_Predictor" in meta, "the pickled module was not read through stand-ins"
    want = cfg.to_json()
    for k, v in want.items():
        assert exported[k] == v, f"{name}: exported config {k} = {exported[k]!r}, expected {v!r}"

    g = torch.Generator().manual_seed(seed + 100)
    if cfg.mask_mode == "fixed":
        masked = fixed_mask_indices(cfg.num_slots, cfg.mask_k)
    else:
        masked = torch.randperm(cfg.num_slots, generator=g)[:cfg.mask_k].tolist()
    inputs, expected = reference(model, cfg, g, masked)
    save_file({k: v.contiguous() for k, v in inputs.items()}, str(out / "inputs.safetensors"))
    save_file(expected, str(out / "expected.safetensors"))
    make_grads(model, cfg, inputs, expected, g, out)
    make_rollout(model, cfg, g, out, min_gap)
    print(f"  {name}: {form}, S={cfg.tokens_per_frame}, T_h={cfg.history}, T_p={cfg.num_preds}, masked {masked}")


def load_meta(path: Path) -> str:
    from safetensors import safe_open
    with safe_open(str(path), "pt") as f:
        return str(f.metadata())


def make_bad(out: Path) -> None:
    """Checkpoints the exporter must refuse, each with its own message."""
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"encoder.module.backbone.embeddings.cls_token": torch.zeros(1, 1, 8)}, out / "not_a_predictor.ckpt")
    cfg = PredictorConfig(num_slots=3, slot_dim=16, history=2, num_preds=1, depth=2, heads=4, mlp_dim=32,
                          action_encoder="linear", action_dim=2, action_block=1, proprio=False)
    model = CJepaModel(cfg)
    sd = {"model." + k: v for k, v in model.state_dict().items()}
    del sd["model.predictor.transformer.layers.1.1.4.weight"]
    torch.save({"state_dict": sd}, out / "missing_tensor.ckpt")
    sd = {"model." + k: v for k, v in model.state_dict().items()}
    sd["model.action_encoder.norm.weight"] = torch.ones(16)
    torch.save({"state_dict": sd}, out / "odd_action_encoder.ckpt")
    (out / "truncated.ckpt").write_bytes((out / "missing_tensor.ckpt").read_bytes()[:300])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=["tiny", "full"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = Path(a.out)
    torch.manual_seed(a.seed)
    for i, (name, (cfg, form)) in enumerate(configs(a.size).items()):
        make_one(name, cfg, form, out / name, a.seed + 10 * i, MIN_GAP[a.size])
    if a.size == "tiny":
        make_bad(out / "bad")
    print(f"fixtures ({a.size}) written to {out}")


if __name__ == "__main__":
    main()
