#!/usr/bin/env python3
"""The demo encoder's decoder and slot-attention masks over held-out synthetic frames, as a PNG.

Synthesises held-out demos (`ljepa synth`, a seed the training never used), encodes the first
kept frames of each as one clip through the Rust encoder (`ljepa encode --decoder`), upsamples the
14 x 14 SlotMixer masks to the frame bilinearly (align_corners=False, docs/videosaur.md §3.9) and
draws, per demo, four rows over the same frames: the upright frame, the arg-max slot of the
decoder masks over it (one colour per slot), the same of slot attention's masks, and the
ground-truth segments of the side file
(docs/formats.md §8; background left uncoloured). Each mask cell is labelled with that frame's
FG-ARI (docs/protocol.md §3.5).

    python demo/plot_demo_encoder_masks.py --out docs/img/demo_encoder_masks.png
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("demo",)]
from train_demo_encoder import fg_ari, read_demos, upsample_masks  # noqa: E402

SLOT_COLOURS = np.array([[230, 25, 75], [60, 180, 75], [0, 130, 200], [255, 225, 25], [245, 130, 48],
                         [145, 30, 180], [70, 240, 240]], dtype=np.float32)
TRUE_COLOURS = {255: [255, 255, 255]}  # the gripper; objects take SLOT_COLOURS by id


def overlay(rgb: np.ndarray, labels: np.ndarray, colours: dict | np.ndarray, keep: np.ndarray | None = None):
    out = rgb.astype(np.float32).copy()
    for lab in np.unique(labels):
        sel = labels == lab
        if keep is not None:
            sel &= keep
        if isinstance(colours, dict) and int(lab) not in colours:
            continue  # a label the caller leaves uncoloured (the true background)
        c = colours[int(lab)] if isinstance(colours, dict) else colours[int(lab) % len(colours)]
        out[sel] = 0.35 * out[sel] + 0.65 * np.asarray(c, dtype=np.float32)
    return out.clip(0, 255).astype(np.uint8)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--encoder", type=Path, default=ROOT / "weights" / "videosaur_demo.safetensors")
    ap.add_argument("--ljepa", type=Path, default=ROOT / "target" / "release" / "ljepa")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "demo_encoder_masks.png")
    ap.add_argument("--seed", type=int, default=1234, help="synth seed (tests/demo_encoder.rs's held-out seed)")
    ap.add_argument("--tasks", type=int, default=3)
    ap.add_argument("--frames", type=int, default=6, help="kept frames per demo (every 4th raw frame)")
    ap.add_argument("--scale", type=int, default=1, help="pixel repeat of each 128-px cell")
    a = ap.parse_args(argv)
    for p in (a.encoder, a.ljepa):
        if not p.exists():
            sys.exit(f"error: {p} is missing (`just demo-weights`, `cargo build --release`)")
    from safetensors.torch import load_file, save_file

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([str(a.ljepa), "synth", "--out", str(tmp / "libero"), "--tasks", str(a.tasks), "--demos", "1",
                        "--seed", str(a.seed), "--min-steps", "64", "--max-steps", "88"], check=True,
                       stderr=subprocess.DEVNULL)
        demos = read_demos(tmp / "libero", 4, a.frames)
        rgb = torch.from_numpy(np.stack([d["rgb"] for d in demos]))  # [B,T,H,W,3]
        save_file({"rgb": rgb.contiguous()}, str(tmp / "clip.safetensors"))
        subprocess.run([str(a.ljepa), "encode", "--encoder", str(a.encoder), "--input", str(tmp / "clip.safetensors"),
                        "--out", str(tmp / "enc.safetensors"), "--seed", "0", "--decoder"], check=True,
                       stderr=subprocess.DEVNULL)
        enc = load_file(str(tmp / "enc.safetensors"))
        masks, sa_masks = enc["decoder_masks"], enc["masks"]  # [B,T,N,P] each
    b, t, n, p = masks.shape
    g, h = int(round(p ** 0.5)), demos[0]["rgb"].shape[1]
    up = upsample_masks(masks, g, h)  # [B,T,N,H,W]
    up_sa = upsample_masks(sa_masks, g, h)
    cell, gap, rows = h, 2, 4
    sheet = np.full((b * rows * (cell + gap), t * (cell + gap), 3), 255, dtype=np.uint8)
    labels = []
    scores, scores_sa = [], []
    for i, d in enumerate(demos):
        for f in range(t):
            frame = d["rgb"][f]
            pred = up[i, f].argmax(0).numpy()
            fg = d["mask"][f] != 0
            s = fg_ari(d["mask"][f], up[i, f])
            s_sa = fg_ari(d["mask"][f], up_sa[i, f])
            scores.append(s)
            scores_sa.append(s_sa)
            x = f * (cell + gap)
            for r, img in enumerate((frame, overlay(frame, pred, SLOT_COLOURS),
                                     overlay(frame, up_sa[i, f].argmax(0).numpy(), SLOT_COLOURS),
                                     overlay(frame, d["mask"][f], {**{k: SLOT_COLOURS[k - 1] for k in range(1, 8)},
                                                                   **TRUE_COLOURS}, keep=fg))):
                y = (rows * i + r) * (cell + gap)
                sheet[y:y + cell, x:x + cell] = img
            labels.append(((x + 3, (rows * i + 1) * (cell + gap) + 2), f"FG-ARI {s:.2f}"))
            labels.append(((x + 3, (rows * i + 2) * (cell + gap) + 2), f"FG-ARI {s_sa:.2f}"))
    im = Image.fromarray(sheet)
    draw = ImageDraw.Draw(im)
    for xy, text in labels:
        draw.rectangle([xy[0] - 1, xy[1], xy[0] + 6 * len(text), xy[1] + 11], fill=(0, 0, 0))
        draw.text(xy, text, fill=(255, 255, 255))
    if a.scale > 1:
        im = im.resize((im.width * a.scale, im.height * a.scale), Image.NEAREST)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmpf = tempfile.mkstemp(prefix=a.out.name + ".", suffix=".tmp", dir=a.out.parent)
    os.close(fd)
    im.save(tmpf, format="PNG", optimize=True)
    os.chmod(tmpf, 0o644)
    os.replace(tmpf, a.out)
    print(f"wrote {a.out} ({a.out.stat().st_size // 1024} KB): {b} held-out demos x {t} frames, "
          f"mean FG-ARI {np.mean(scores):.3f} decoder, {np.mean(scores_sa):.3f} slot attention "
          "(rows: frame, decoder masks, slot-attention masks, true segments)")


if __name__ == "__main__":
    main()
