#!/usr/bin/env python3
"""Demo weights for the README's main job, made through our own export path.

  weights/videosaur_demo.safetensors   VideoSAUR: DINOv2-S/14 at 196 px, 7 slots x 128, SlotMixer
                                       decoder (Lightning checkpoint -> export_videosaur.py)
  weights/predictor_demo.safetensors   C-JEPA predictor in the LIBERO-JEPA setting of docs/protocol.md §1.2:
                                       7 slots x 128, T_h 5, T_p 3, depth 6, 16 heads, MLP action
                                       encoder 7x4 -> 128, proprio 8, slot L2 norm, k = 3 random
                                       masking (Lightning-style dict -> export_predictor.py)

Every parameter first gets a seeded random value (`randomize_`, in parameter order). The
VideoSAUR's frozen DINOv2 backbone keeps that value: it is untrained, rebuilt from its seed, never
stored. The parts VideoSAUR trains (initializer, feature MLP, slot attention with its GRU,
transition block, SlotMixer decoder) are then replaced by the committed tensors of
weights/videosaur_demo_trained.safetensors, which demo/train_demo_encoder.py trained on the
synthetic tabletop's frames *and its ground-truth masks* (docs/models.md §2.6) — supervision no
real VideoSAUR checkpoint has. `--untrained` leaves them random (the demo weights before that
training). The predictor's seeded start is the public code's initialisation (`fresh_predictor`);
its pretrained tensors come from weights/predictor_demo_trained.safetensors. Deterministic for a given torch version and seed.

    python demo/make_demo_weights.py --out weights
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("demo", "export", "tests/reference",)]
import export_predictor  # noqa: E402
import export_videosaur  # noqa: E402
from cjepa_ref import CJepaModel, PredictorConfig  # noqa: E402
from ljepa_format import ExportError, read_trained_tensors, sha256_file  # noqa: E402
from videosaur_ref import VideoSaurRef, full_config, randomize_  # noqa: E402

DEMO_SEED = 2026
TRAINED_FILE = ROOT / "weights" / "videosaur_demo_trained.safetensors"
# What the trained-parts file says it is (its safetensors metadata).
TRAINED_KIND = "videosaur_demo_trained_parts"
PREDICTOR_TRAINED_FILE = ROOT / "weights" / "predictor_demo_trained.safetensors"
from pack_demo_predictor import TRAINED_KIND as PREDICTOR_TRAINED_KIND  # noqa: E402
# The demo predictor's time-embedding std at its seeded start (why: fresh_predictor).
PREDICTOR_PE_STD = 0.02
# The parts VideoSAUR trains (docs/videosaur.md §4.2); everything else is the frozen backbone.
TRAINABLE_PREFIXES = ("initializer.", "encoder.module.output_transform.", "processor.", "decoder.")


def demo_videosaur(seed: int = DEMO_SEED) -> VideoSaurRef:
    """The full-size demo VideoSAUR with every parameter from `seed`: the backbone is the demo
    backbone (the one the trained parts were trained on when `seed` is theirs)."""
    model = VideoSaurRef(full_config())
    randomize_(model, seed)
    return model


def is_trainable(name: str) -> bool:
    return name.startswith(TRAINABLE_PREFIXES)


def trainable_state(model: VideoSaurRef) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if is_trainable(k)}


def load_trained_parts(model: VideoSaurRef, path: Path, seed: int) -> dict:
    """Copies the trained tensors of `path` into `model` (every trainable tensor, nothing else,
    shapes checked) and returns the file's training record."""
    tensors, record = read_trained_tensors(path, TRAINED_KIND, trainable_state(model), "demo-encoder parts",
                                           "they are committed; `just demo-encoder` retrains them, or pass --untrained")
    if record["backbone_seed"] != seed:
        raise ExportError(f"{path}: trained on the features of the backbone of seed {record['backbone_seed']}, "
                          f"not of seed {seed}")
    model.load_state_dict(tensors, strict=False)
    return record


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="weights")
    ap.add_argument("--seed", type=int, default=DEMO_SEED)
    ap.add_argument("--trained", type=Path, default=TRAINED_FILE,
                    help="the trained VideoSAUR parts (default: the committed weights/videosaur_demo_trained.safetensors)")
    ap.add_argument("--untrained", action="store_true", help="keep every VideoSAUR part at its seeded random value")
    ap.add_argument("--predictor-trained", type=Path, default=PREDICTOR_TRAINED_FILE,
                    help="the pretrained demo predictor's tensors (default: the committed weights/predictor_demo_trained.safetensors)")
    ap.add_argument("--predictor-pe-std", type=float, default=PREDICTOR_PE_STD,
                    help=f"std of the seeded start's time embedding (default {PREDICTOR_PE_STD}; the public code's is 1)")
    ap.add_argument("--untrained-predictor", action="store_true",
                    help="predictor_demo.safetensors = the seeded untrained predictor (as predictor_demo_untrained)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    model = demo_videosaur(a.seed)
    if a.untrained:
        note = f"untrained demo weights, seed {a.seed}"
        source_info = {"demo": note}
    else:
        record = load_trained_parts(model, a.trained, a.seed)
        note = (f"demo weights: DINOv2 backbone untrained from seed {a.seed}; the trainable parts trained by "
                f"demo/train_demo_encoder.py with the synthetic scene's ground-truth masks")
        source_info = {"demo": note, "trained_parts": a.trained.name,
                       "trained_parts_sha256": sha256_file(a.trained), "training": record}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "videosaur_demo.ckpt"
        torch.save({"state_dict": model.state_dict(), "epoch": 0, "global_step": 0,
                    "hyper_parameters": {"note": note}}, ckpt)
        args = export_videosaur.build_parser().parse_args([str(ckpt), str(out / "videosaur_demo.safetensors")])
        export_videosaur.export(ckpt, out / "videosaur_demo.safetensors", args, source_info=source_info)
    print(f"wrote {out / 'videosaur_demo.safetensors'} ({note})")

    pcfg = PredictorConfig(num_slots=7, slot_dim=128, history=5, num_preds=3, depth=6, heads=16, mlp_dim=2048,
                           action_encoder="mlp", action_dim=7, action_block=4, action_mlp_hidden=128,
                           proprio=True, proprio_dim=8, slot_l2norm=True, mask_k=3, mask_mode="random")
    pred = fresh_predictor(pcfg, a.seed + 1, a.predictor_pe_std)
    # the seeded start of the demo predictor's pretraining (`just demo-predictor`)
    export_demo_predictor(pred, out / "predictor_demo_untrained.safetensors")
    print(f"wrote {out / 'predictor_demo_untrained.safetensors'} (untrained, seed {a.seed + 1})")
    if a.untrained_predictor:
        export_demo_predictor(pred, out / "predictor_demo.safetensors")
        print(f"wrote {out / 'predictor_demo.safetensors'} (untrained, seed {a.seed + 1})")
        return
    record = load_trained_predictor(pred, a.predictor_trained)
    export_demo_predictor(pred, out / "predictor_demo.safetensors",
                          {"demo": "demo predictor pretrained by `ljepa finetune` on synthetic slots of the demo encoder",
                           "trained_parts": a.predictor_trained.name,
                           "trained_parts_sha256": sha256_file(a.predictor_trained), "training": record})
    print(f"wrote {out / 'predictor_demo.safetensors'} (pretrained: step {record['step']}, {a.predictor_trained.name})")


def fresh_predictor(cfg: PredictorConfig, seed: int, pe_std: float) -> CJepaModel:
    """The demo predictor's seeded start: the initialisation the public code trains from (torch's
    defaults for nn.Linear, nn.LayerNorm and nn.MultiheadAttention drawn under `seed`, the mask
    token truncated-normal with std 0.02), except the time embedding's std.

    Not `randomize_` (every weight N(0, 1/fan_in), LayerNorms and biases perturbed): that start is
    made to expose loading mistakes in fixtures, and trained from it the predictor sits at the
    dataset's mean slot; nor the public std-1 time embedding, which is sized for VideoSAUR's raw
    slots (norm ~ 6): with the paper's unit-norm slots it is ~11x every slot, the attention (which
    has no pre-norm) reads mostly time, and the predictor again learns the mean slot instead of
    copying and moving the slots (docs/models.md §3.8 measures the three starts)."""
    torch.manual_seed(seed)
    pred = CJepaModel(cfg)
    with torch.no_grad():
        torch.nn.init.trunc_normal_(pred.predictor.mask_token, std=0.02)
        pred.predictor.time_pos_embed.mul_(pe_std)
    return pred


def export_demo_predictor(pred: CJepaModel, dst: Path, source_info: dict | None = None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "predictor_demo.ckpt"
        torch.save({"state_dict": {"model." + k: v for k, v in pred.state_dict().items()}, "epoch": 0,
                    "global_step": 0}, ckpt)
        args = export_predictor.build_parser().parse_args(
            [str(ckpt), str(dst), "--num-slots", "7", "--history", "5",
             "--heads", "16", "--action-block", "4", "--slot-l2norm", "--mask-k", "3", "--mask-mode", "random"])
        export_predictor.export(ckpt, dst, args, source_info=source_info)


def load_trained_predictor(pred: CJepaModel, path: Path) -> dict:
    """Copies the packed demo-predictor tensors of `path` (demo/pack_demo_predictor.py) into
    `pred` (strict: every tensor, nothing else, shapes checked) and returns the training record."""
    tensors, record = read_trained_tensors(path, PREDICTOR_TRAINED_KIND, pred.state_dict(), "demo predictor",
                                           "they are committed; `just demo-predictor` retrains them, "
                                           "or pass --untrained-predictor")
    pred.load_state_dict(tensors, strict=True)
    return record


if __name__ == "__main__":
    try:
        main()
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
