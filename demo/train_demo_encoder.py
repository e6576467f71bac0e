#!/usr/bin/env python3
"""Train the demo VideoSAUR's trainable parts on the synthetic tabletop, with its true masks.

The backbone is the demo's untrained DINOv2-S/14, rebuilt from its seed by make_demo_weights.py's
`demo_videosaur` and frozen; its features are computed once per frame and cached. What VideoSAUR
trains — initializer, feature MLP, slot attention with its GRU, transition block, SlotMixer
decoder — is trained here, as videosaur_ref.py's modules (the ones the Rust encoder is checked
against), from PyTorch's default initialisation (initial_model). The objective (docs/models.md §2.6):

  VideoSAUR's feature reconstruction: MSE between the decoder's channels [0, 384) and the frozen
  backbone's features (docs/videosaur.md §2.1), on a random subset of the patches of each frame
  (an unbiased estimate of the full mean; the renderer MLP is most of a step's cost);
+ a supervised mask term that the real VideoSAUR never has: the synthetic world's per-pixel
  object ids (`<TASK>_demo.truth.h5`, docs/formats.md §8) become per-patch fractions of each
  segment (background, objects, gripper) at the decoder's 14 x 14 grid, the background's share
  down-weighted by --bg-weight (why: docs/models.md §2.6); slots are matched to segments by a
  minimum-cost assignment per frame, and the cross-entropy of the matched targets is taken on the
  decoder's masks and on slot attention's masks (unmatched slots are pushed to zero).

Data: `ljepa synth` task files (training seed and validation seed differ; the Rust test uses a
third seed, tests/demo_encoder.rs), frames kept every --frameskip raw steps as `ljepa extract`
keeps them, turned upright (`--flip vertical`, extract's default) with their masks, training clips
of --clip-len kept frames run as the encoder runs them (3 iterations on a clip's first frame, then
the transition block seeds the next). Validation every --eval-every steps: FG-ARI (docs/protocol.md
§3.5) of the decoder masks on the validation demos' first --val-frames kept frames, the masks
upsampled bilinearly to the image (align_corners=False, docs/videosaur.md §3.9, as the Rust
evaluation does), scored with scikit-learn's adjusted_rand_score.

The run lives in --work (data, feature cache, state.pt, log.jsonl); state.pt is written atomically
every --save-every steps and a rerun of the same command continues from it (batches and noise are
drawn from generators seeded by (seed, step), so a resumed run draws what an uninterrupted one
would). The result, the trained tensors in float16, goes to --weights-out with the training
record in its metadata; demo/make_demo_weights.py builds the demo encoder from it.

    python demo/train_demo_encoder.py            # (`just demo-encoder`)
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
# the folders of the project's scripts that this one imports (docs/README.md, "Python scripts")
sys.path[:0] = [str(ROOT / d) for d in ("demo", "export", "tests/reference",)]
from ljepa_format import atomic_save_file, sha256_file  # noqa: E402
from make_demo_weights import (DEMO_SEED, TRAINED_FILE, TRAINED_KIND, demo_videosaur, is_trainable,  # noqa: E402
                               trainable_state)
from videosaur_ref import IMAGENET_MEAN, IMAGENET_STD, VideoSaurRef, full_config  # noqa: E402

GRIPPER_ID = 255  # docs/formats.md §8
MAX_SEGMENTS = 6  # background + up to 4 objects + the gripper (src/data/synth.rs: 2..4 objects per task)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "out" / "demo_encoder", help="run folder")
    p.add_argument("--run", default="run", help="the run's subfolder of --work (data and feature cache are shared)")
    p.add_argument("--weights-out", type=Path, default=TRAINED_FILE)
    p.add_argument("--ljepa", type=Path, default=ROOT / "target" / "release" / "ljepa")
    p.add_argument("--backbone-seed", type=int, default=DEMO_SEED)
    p.add_argument("--train-tasks", type=int, default=8)
    p.add_argument("--train-demos", type=int, default=10)
    p.add_argument("--train-seed", type=int, default=0, help="synth seed of the training data")
    p.add_argument("--val-tasks", type=int, default=4)
    p.add_argument("--val-demos", type=int, default=2)
    p.add_argument("--val-seed", type=int, default=1, help="synth seed of the validation data")
    p.add_argument("--val-frames", type=int, default=8, help="kept frames per validation clip")
    p.add_argument("--min-steps", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=88)
    p.add_argument("--frameskip", type=int, default=4)
    p.add_argument("--clip-len", type=int, default=3)
    p.add_argument("--batch", type=int, default=8, help="clips per step")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--lr", type=float, default=4e-4)
    p.add_argument("--dec-lr-mult", type=float, default=1.0,
                   help="the SlotMixer decoder's learning rate as a multiple of --lr")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--final-lr-frac", type=float, default=0.1, help="cosine decay to this fraction of --lr")
    p.add_argument("--clip-grad", type=float, default=1.0)
    p.add_argument("--w-rec", type=float, default=1.0, help="weight of the feature reconstruction")
    p.add_argument("--w-dec", type=float, default=2.0, help="weight of the decoder-mask cross-entropy + Dice")
    p.add_argument("--w-sa", type=float, default=1.0, help="weight of the slot-attention-mask cross-entropy + Dice")
    p.add_argument("--w-purity", type=float, default=1.0,
                   help="weight of the purity of slot attention's weighted means (see purity_loss)")
    p.add_argument("--w-aux", type=float, default=1.0,
                   help="weight of the training-only head that reads each slot's target mask off the slot")
    p.add_argument("--w-pos", type=float, default=0.0,
                   help="weight of the training-only head that reads each matched object's centroid off its slot")
    p.add_argument("--w-vpos", type=float, default=0.0,
                   help="weight of the training-only head that reads a patch's position code off its slot-attention value")
    p.add_argument("--decoder-only", action="store_true",
                   help="train the SlotMixer decoder alone (reconstruction and decoder-mask terms) on the frozen "
                        "encoder's slots (tried as a third stage: it lowered the validation FG-ARI, docs/models.md §2.6)")
    p.add_argument("--init-from", type=Path, default=None,
                   help="start the trainable parts from another run's state.pt (the second stage of `just demo-encoder`)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop (saving) after this many steps of the --steps schedule; a rerun with a larger value continues")
    p.add_argument("--bg-weight", type=float, default=0.5,
                   help="factor on the background's share of a patch in the mask targets")
    p.add_argument("--render-patches", type=int, default=64, help="patches per frame in the reconstruction")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--ema", type=float, default=0.0,
                   help="decay of an exponential moving average of the trained tensors (0: none); when set, "
                        "the evaluations score it beside the live weights and it is what the run exports")
    p.add_argument("--seed", type=int, default=0, help="seed of batches and slot noise")
    # one: on a shared 2-core host two OpenMP threads stall on each other (measured 6.8 s a step
    # against 0.85 s with one, under another job's load)
    p.add_argument("--threads", type=int, default=1)
    return p


# ----------------------------------------------------------------------------------------------
# data


def synth(ljepa: Path, out: Path, tasks: int, demos: int, seed: int, a) -> None:
    """`ljepa synth` into `out`, unless a finished earlier call with the same arguments left it."""
    cmd = [str(ljepa), "synth", "--out", str(out), "--tasks", str(tasks), "--demos", str(demos),
           "--seed", str(seed), "--min-steps", str(a.min_steps), "--max-steps", str(a.max_steps)]
    stamp = out / "synth_command.json"
    if stamp.exists() and json.loads(stamp.read_text()) == cmd[2:]:
        return
    if not ljepa.exists():
        sys.exit(f"error: {ljepa} is missing: run `cargo build --release` first")
    subprocess.run(cmd, check=True)
    atomic_write_text(stamp, json.dumps(cmd[2:]))


def task_files(folder: Path) -> list[Path]:
    files = sorted(Path(p) for p in glob.glob(str(folder / "**" / "*_demo.hdf5"), recursive=True))
    if not files:
        sys.exit(f"error: no task files under {folder}")
    return files


def read_demos(folder: Path, frameskip: int, limit: int | None = None):
    """Per demo: upright RGB u8 [F,H,W,3] and upright masks u8 [F,H,W] of the kept frames
    0, K, 2K, … (at most `limit`), with a name."""
    out = []
    for f in task_files(folder):
        side = f.with_name(f.name[: -len(".hdf5")] + ".truth.h5")
        with h5py.File(f, "r") as h, h5py.File(side, "r") as t:
            if t.attrs["task_file"] != f.name:
                sys.exit(f"error: {side} describes {t.attrs['task_file']}, not {f.name}")
            for key in sorted(h["data"].keys(), key=lambda k: int(k[5:])):
                idx = np.arange(0, h["data"][key]["actions"].shape[0], frameskip)[:limit]
                # stored upside down (robosuite's opengl rows, docs/formats.md §8): flip both
                rgb = h["data"][key]["obs"]["agentview_rgb"][idx.tolist()][:, ::-1]
                mask = t["data"][key]["agentview_mask"][idx.tolist()][:, ::-1]
                out.append({"name": f"{f.name}:{key}", "rgb": np.ascontiguousarray(rgb),
                            "mask": np.ascontiguousarray(mask),
                            "objects": int(t["data"][key]["objects"]["id"].shape[0])})
    return out


def preprocess(rgb: np.ndarray, size: int) -> torch.Tensor:
    """u8 [F,H,W,3] -> the encoder's input [F,3,size,size]: /255, antialiased bilinear resize,
    ImageNet normalisation (docs/videosaur.md §3.1; what the Rust `rgb` path does)."""
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def segment_fractions(mask: np.ndarray, n_objects: int, size: int, patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks u8 [F,H,W] -> per-patch fractions [F, MAX_SEGMENTS, P] of the segments background,
    object 1, …, object K, gripper (in that order; absent ones all zero) and which are present
    [F, MAX_SEGMENTS]. The one-hot masks go through the image's own resize to `size` and are
    averaged over each patch: a patch's fractions are what its pixels show."""
    m = torch.from_numpy(mask.astype(np.int64))
    ids = [0, *range(1, n_objects + 1), GRIPPER_ID]
    if len(ids) > MAX_SEGMENTS:
        sys.exit(f"error: {len(ids)} segments in one demo, more than {MAX_SEGMENTS}")
    onehot = torch.zeros(m.shape[0], MAX_SEGMENTS, *m.shape[1:])
    for s, i in enumerate(ids):
        onehot[:, s] = (m == i).float()
    r = F.interpolate(onehot, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    frac = F.avg_pool2d(r, patch).flatten(2).clamp_min(0)
    frac = frac / frac.sum(1, keepdim=True).clamp_min(1e-12)
    present = onehot.flatten(2).sum(-1) > 0
    return frac, present


@torch.no_grad()
def backbone_features(model, demos, cache: Path, size: int, what: str) -> list[torch.Tensor]:
    """The frozen backbone's features [F,P,C] of every demo's frames, computed once: cached per
    demo set (the cache records the backbone and the data it was made from, and how long the
    computation took)."""
    key = {"what": what, "demos": [d["name"] for d in demos], "frames": [len(d["rgb"]) for d in demos],
           "backbone_sha": backbone_digest(model)}
    if cache.exists():
        c = torch.load(cache, weights_only=False)
        if c["key"] == key:
            return c["features"], c.get("seconds", float("nan"))
        print(f"{cache}: made from other data or another backbone; recomputing", flush=True)
    bb = model.encoder.module.backbone.eval()
    feats, t0, done = [], time.time(), 0
    total = sum(len(d["rgb"]) for d in demos)
    for d in demos:
        x = preprocess(d["rgb"], size)
        feats.append(torch.cat([bb(x[i:i + 16]) for i in range(0, len(x), 16)]))
        done += len(x)
        print(f"  backbone features ({what}): {done}/{total} frames, {time.time() - t0:.0f} s", flush=True)
    seconds = time.time() - t0
    atomic_torch_save({"key": key, "features": feats, "seconds": seconds}, cache)
    return feats, seconds


def backbone_digest(model) -> str:
    import hashlib
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        if not is_trainable(k):
            h.update(k.encode())
            h.update(v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# model pieces (videosaur_ref's modules)


def initial_model(backbone_seed: int, seed: int) -> VideoSaurRef:
    """The demo backbone (seeded values, make_demo_weights.py) with the trainable parts at
    PyTorch's default initialisation under `seed` (the reference modules' constructors: initializer
    mean 0 and log_std log(D^-1/2), Kaiming-uniform linears, uniform GRU, unit LayerNorms), the
    decoder's position table N(0, 1/D), the transformer blocks' q and k rows scaled down (below).
    Not the demo's seeded random values of those parts: their
    initializer mean (0.5·randn, norm ≈ 5.7) dwarfs the slot noise (norm ≈ 1), so after
    LayerNorm every slot starts nearly the same (cosine ≈ 0.97); a first run from them left the
    slots without position (a linear probe of the slot-attention centroid from the slots: R² < 0)
    and the decoder masks slot-blind after 1,200 steps."""
    model = demo_videosaur(backbone_seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        fresh = VideoSaurRef(full_config())
        with torch.no_grad():
            pe = fresh.decoder.module.pos_emb
            pe.normal_(0.0, pe.shape[-1] ** -0.5)
            # The transformer blocks multiply their logits by √head_dim (docs/videosaur.md §0.3):
            # at the default init they start with a standard deviation near 11, every softmax
            # saturated and its gradient gone. Scaling the q and k rows of the packed qkv by
            # head_dim^-1/4 each starts them at the usual 1/√head_dim scale instead.
            for blocks, heads in ((fresh.processor.module.predictor.blocks, fresh.cfg.predictor_heads),
                                  (fresh.decoder.module.allocator.blocks, fresh.cfg.decoder.num_heads)):
                for blk in blocks:
                    d = blk.self_attn.qkv.weight.shape[1]
                    blk.self_attn.qkv.weight[:2 * d] *= (d // heads) ** -0.25
    model.load_state_dict(trainable_state(fresh), strict=False)
    return model


# videosaur_ref's modules, run as the encoder runs them; the decoder's renderer on chosen patches


def run_processor(model, feats: torch.Tensor, noise: torch.Tensor, cfg):
    """features [B,T,P,D] -> corrected slots [B,T,N,D] and slot-attention masks [B,T,N,P], as
    VideoSaurRef.forward scans a clip."""
    proc = model.processor.module
    s = model.initializer(noise)
    states, masks = [], []
    for t in range(feats.shape[1]):
        s_t, m_t = proc.corrector(s, feats[:, t], cfg.n_iters_first if t == 0 else cfg.n_iters)
        states.append(s_t)
        masks.append(m_t)
        s = proc.predictor(s_t)
    return torch.stack(states, 1), torch.stack(masks, 1)


def decode(dec, slots: torch.Tensor, render: torch.Tensor | None):
    """SlotMixerDecoder.forward (videosaur_ref.py) with the renderer run on the patches `render`
    [M,R] only: -> reconstruction [M,R,out], log-masks [M,N,P] (log-softmax over slots: the same
    masks, a stable log for the cross-entropy)."""
    m, n, d = slots.shape
    pos = dec.pos_emb.expand(m, -1, -1)
    x = dec.allocator(pos, memory=dec.norm_memory(slots))
    q = dec.to_q(dec.norm_q(x))
    k = dec.to_k(dec.norm_k(slots))
    logits = q @ k.transpose(1, 2) / math.sqrt(d)
    log_alpha = torch.log_softmax(logits, dim=-1)
    alpha = log_alpha.exp()
    if render is not None:
        alpha = torch.gather(alpha, 1, render[..., None].expand(-1, -1, n))
        pos = torch.gather(pos, 1, render[..., None].expand(-1, -1, d))
    mixed = alpha @ slots + pos
    recon = dec.output_transform(dec.renderer.layers(mixed))
    return recon, log_alpha.transpose(1, 2)


def check_decode_is_the_reference(model) -> None:
    """decode() on every patch must be the reference decoder (else training and export differ)."""
    g = torch.Generator().manual_seed(0)
    slots = torch.randn(2, model.cfg.num_slots, model.cfg.slot_dim, generator=g)
    with torch.no_grad():
        r_ref, m_ref = model.decoder.module(slots)
        r, lm = decode(model.decoder.module, slots, None)
    err = max((r - r_ref).abs().max().item(), (lm.exp() - m_ref).abs().max().item())
    if err > 1e-5:
        sys.exit(f"error: the training decoder differs from videosaur_ref's by {err}")


def match_targets(cost: np.ndarray, present: np.ndarray) -> list[tuple[int, int]]:
    """(slot, segment) pairs of the minimum-cost assignment of the present segments to slots."""
    from scipy.optimize import linear_sum_assignment
    segs = np.flatnonzero(present)
    rows, cols = linear_sum_assignment(cost[:, segs])
    return [(int(r), int(segs[c])) for r, c in zip(rows, cols)]


def mask_losses(log_dec, log_sa, target, present, w_sa):
    """Cross-entropy and Dice of the matched segment targets on the decoder's and slot
    attention's masks. log_dec, log_sa [M,N,P]; target [M,S,P]; present [M,S]. Matching per frame
    on the detached summed cost of both terms on both masks (slot attention's weighted by w_sa).
    Why Dice as well: the cross-entropy is a mean over patches, most of them background, so an
    object of a few patches weighs little in it; Dice is a ratio per segment, each object counting
    as much as the background (decoder trained alone on slots that carry their segment's features:
    FG-ARI 0.23 against 0.14 after 300 steps)."""
    m, n, p = log_dec.shape
    dec, sa = log_dec.exp(), log_sa.exp()

    def dice_all(masks):  # [M,N,S]: 1 - soft Dice of every slot against every segment
        inter = torch.einsum("msp,mnp->mns", target, masks)
        return 1 - (2 * inter + 1) / (masks.sum(-1)[:, :, None] + target.sum(-1)[:, None, :] + 1)

    ce_all = lambda lm: -torch.einsum("msp,mnp->mns", target, lm) / p  # noqa: E731
    d_dec, d_sa = dice_all(dec), dice_all(sa)
    cost = (ce_all(log_dec) + d_dec + w_sa * (ce_all(log_sa) + d_sa)).detach().numpy()
    slot_target = torch.zeros(m, n, p)
    pick = torch.zeros(m, n, target.shape[1], dtype=torch.bool)
    for i in range(m):
        for slot, seg in match_targets(cost[i], present[i].numpy()):
            slot_target[i, slot] = target[i, seg]
            pick[i, slot, seg] = True
    ce_dec = -(slot_target * log_dec).sum(1).mean()
    ce_sa = -(slot_target * log_sa).sum(1).mean()
    dice_dec = d_dec[pick].mean()
    dice_sa = d_sa[pick].mean()
    return ce_dec + dice_dec, ce_sa + dice_sa, dice_dec, slot_target


def purity_loss(sa: torch.Tensor, slot_target: torch.Tensor, eps: float) -> torch.Tensor:
    """−log of the share of each matched slot's update that comes from its own segment: slot
    attention's update is the mean of the values weighted by A' = (A + eps) / Σ_p (A + eps)
    (docs/videosaur.md §3.5), and ~150 background patches that give an object slot a few percent
    each outweigh its object's few patches — the update is then mostly background, and the slot
    knows neither where its object is nor what it looks like (measured: the object centroid read
    linearly from the update R² ≈ 0, from the mean of the values over the true patches R² 0.6 /
    0.5). The mask losses hardly see that leak (−log 0.95 per patch); this term charges it.
    sa [M,N,P] (last iteration), slot_target [M,N,P] (zero rows for unmatched slots)."""
    a = sa + eps
    a = a / a.sum(-1, keepdim=True)
    matched = slot_target.sum(-1) > 0
    share = (a * slot_target).sum(-1) / slot_target.amax(-1).clamp_min(1e-12)
    return -torch.log(share[matched].clamp_min(1e-6)).mean()


def make_aux_head(cfg, seed: int) -> torch.nn.Linear:
    """A training-only linear read-out slot -> its target mask on the patch grid (logits of the
    matched segment's fractions, zero for unmatched slots), discarded after training: nothing of
    it is exported. Why: the decoder can only place a slot's mask where the slot vector says its
    object is, and slot attention, supervised on its own masks, binds objects by colour and keeps
    little position in the slots (a linear probe of the matched object's centroid from the slot:
    R² < 0 after 1,000 steps, from the values R² 0.6 / 0.2); without this term the decoder
    masks stayed at FG-ARI 0.007 after 1,000 steps while slot attention's reached 0.65. A linear
    read-out makes the slots carry their mask, which the SlotMixer's q·k can then read."""
    with torch.random.fork_rng():
        torch.manual_seed(seed + 1)
        return torch.nn.Linear(cfg.slot_dim, cfg.n_patches)


def make_pos_head(cfg, seed: int) -> torch.nn.Linear:
    """A training-only linear read-out slot -> the (row, column) centroid of its matched object or
    gripper, in [-1, 1] patch coordinates; discarded after training."""
    with torch.random.fork_rng():
        torch.manual_seed(seed + 2)
        return torch.nn.Linear(cfg.slot_dim, 2)


def centroid_loss(head, slots: torch.Tensor, slot_target: torch.Tensor, grid: int) -> torch.Tensor:
    """MSE of the read-out centroid against the matched target's centroid, over the slots matched
    to an object or the gripper (slot_target [M,N,P] from mask_losses; the background, matched
    too, has no meaningful centre and is left out by its mass: see the caller)."""
    coords = (torch.arange(grid * grid) // grid, torch.arange(grid * grid) % grid)
    rc = torch.stack([c.float() for c in coords], -1) / (grid - 1) * 2 - 1  # [P,2]
    mass = slot_target.sum(-1)  # [M,N]
    cen = slot_target @ rc / mass.clamp_min(1e-12)[..., None]
    pred = head(slots)
    # object slots: matched, and not the one whose target covers most of the frame (background)
    bg = mass.argmax(-1, keepdim=True)
    use = (mass > 0) & ~torch.zeros_like(mass, dtype=torch.bool).scatter(1, bg, True)
    if not use.any():
        return slots.sum() * 0
    return ((pred - cen) ** 2).sum(-1)[use].mean()


def position_code(grid: int, freqs: int = 4) -> torch.Tensor:
    """[P, 4·freqs]: sin and cos of each patch's row and column at `freqs` frequencies. Means of
    these over a set of patches are a smoothed picture of the set, readable linearly."""
    idx = torch.arange(grid * grid)
    rc = torch.stack([idx // grid, idx % grid], -1).float() / grid * math.pi  # [P,2]
    f = torch.arange(1, freqs + 1).float()
    ang = rc[:, :, None] * f  # [P,2,F]
    return torch.cat([ang.sin(), ang.cos()], -1).flatten(1)


def make_vpos_head(cfg, seed: int, dim: int) -> torch.nn.Linear:
    """A training-only linear read-out value -> position code (position_code), discarded after
    training: slot attention's update is a weighted mean of the values, so values that carry a
    position code give every slot the picture of its own support (see --w-vpos)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed + 3)
        return torch.nn.Linear(cfg.kvq_dim, dim)


def weighted_targets(frac: torch.Tensor, bg_weight: float) -> torch.Tensor:
    """Background share × bg_weight, renormalised per patch (docs/models.md §2.6)."""
    w = torch.ones(frac.shape[1])
    w[0] = bg_weight
    t = frac * w.view(1, -1, 1)
    return t / t.sum(1, keepdim=True).clamp_min(1e-12)


# ----------------------------------------------------------------------------------------------
# evaluation


def upsample_masks(masks: torch.Tensor, grid: int, size: int) -> torch.Tensor:
    """[..., N, P] patch masks -> [..., N, size, size]: bilinear, align_corners=False, no antialias
    (docs/videosaur.md §3.9; eval::ari::upsample_masks on the Rust side)."""
    lead = masks.shape[:-1]
    x = masks.reshape(-1, 1, grid, grid)
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return x.reshape(*lead, size, size)


def fg_ari(true_mask: np.ndarray, slot_masks: torch.Tensor) -> float:
    """docs/protocol.md §3.5: ARI over the pixels whose true id is not background, predicted label
    = argmax over slots (the first on ties, as torch's and numpy's argmax)."""
    return fg_ari_of_labels(true_mask, slot_masks.argmax(0).numpy())


def fg_ari_of_labels(true_mask: np.ndarray, pred: np.ndarray) -> float:
    """fg_ari on predicted labels already taken."""
    from sklearn.metrics import adjusted_rand_score
    fg = true_mask != 0
    return float(adjusted_rand_score(true_mask[fg], pred[fg]))


def fg_and_all_ari(true_mask: np.ndarray, slot_masks: torch.Tensor) -> tuple[float, float]:
    """FG-ARI (fg_ari) and the ARI over every pixel, the background's included, from one arg-max.
    Why the second: FG-ARI never looks at background pixels, so a mask that spills over its
    object's border costs it nothing; this one charges the spill (docs/models.md §2.6, the fifth
    stage)."""
    from sklearn.metrics import adjusted_rand_score
    pred = slot_masks.argmax(0).numpy()
    return fg_ari_of_labels(true_mask, pred), float(adjusted_rand_score(true_mask.ravel(), pred.ravel()))


@torch.no_grad()
def evaluate(model, val, val_feats, a) -> dict:
    cfg = model.cfg
    g = torch.Generator().manual_seed(a.seed + 7_000_003)
    scores, scores_sa, scores_all = [], [], []
    for d, bb in zip(val, val_feats):
        feats = model.encoder.module.output_transform(bb)[None]
        noise = torch.randn(1, cfg.num_slots, cfg.slot_dim, generator=g)
        slots, sa = run_processor(model, feats, noise, cfg)
        _, dm = model.decoder.module(slots[0])
        up = upsample_masks(dm, cfg.grid, d["mask"].shape[-1])
        up_sa = upsample_masks(sa[0], cfg.grid, d["mask"].shape[-1])
        for t in range(len(d["mask"])):
            fg, whole = fg_and_all_ari(d["mask"][t], up[t])
            scores.append(fg)
            scores_sa.append(fg_ari(d["mask"][t], up_sa[t]))
            scores_all.append(whole)
    return {"val_fg_ari": float(np.mean(scores)), "val_fg_ari_slot_attention": float(np.mean(scores_sa)),
            "val_ari_all": float(np.mean(scores_all)), "val_frames": len(scores)}


# ----------------------------------------------------------------------------------------------
# run state


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def atomic_torch_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def lr_at(step: int, a) -> float:
    if step < a.warmup:
        return a.lr * (step + 1) / (a.warmup + 1)
    t = (step - a.warmup) / max(1, a.steps - a.warmup)
    return a.lr * (a.final_lr_frac + (1 - a.final_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def run_config(a) -> dict:
    skip = {"work", "run", "weights_out", "ljepa", "threads", "eval_every", "save_every", "stop_after"}
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items() if k not in skip}


def save_trained(model, path: Path, record: dict) -> None:
    """The trainable tensors in float16 (half the bytes of float32; make_demo_weights.py widens
    them back, and every number reported here is measured on the rounded values) and the record."""
    tensors = {k: v.detach().to(torch.float16).contiguous() for k, v in trainable_state(model).items()}
    for k, v in tensors.items():
        if not torch.isfinite(v).all():
            sys.exit(f"error: {k} does not fit float16")
    atomic_save_file(tensors, path, {"ljepa.kind": TRAINED_KIND, "ljepa.training": json.dumps(record, sort_keys=True)})


def main(argv=None) -> None:
    parser = build_parser()
    a = parser.parse_args(argv)
    # refused before anything is written (exit 2, with the usage)
    if not 0.0 <= a.ema < 1.0:
        parser.error(f"--ema {a.ema}: the average's decay must be in [0, 1) (0: no average)")
    if not a.bg_weight > 0.0:
        parser.error(f"--bg-weight {a.bg_weight}: the background's factor must be positive")
    if a.init_from is not None and not a.init_from.is_file():
        parser.error(f"--init-from {a.init_from}: no such file (a stage's state.pt)")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    work = a.work
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.time()

    synth(a.ljepa, work / "data" / "train", a.train_tasks, a.train_demos, a.train_seed, a)
    synth(a.ljepa, work / "data" / "val", a.val_tasks, a.val_demos, a.val_seed, a)
    train = read_demos(work / "data" / "train", a.frameskip)
    val = read_demos(work / "data" / "val", a.frameskip, a.val_frames)

    model = initial_model(a.backbone_seed, a.seed)
    cfg = model.cfg
    check_decode_is_the_reference(model)
    train_feats, s_train = backbone_features(model, train, work / "cache" / "train_features.pt", cfg.image_size,
                                             "train")
    val_feats, s_val = backbone_features(model, val, work / "cache" / "val_features.pt", cfg.image_size, "val")
    feature_secs = s_train + s_val  # when they were computed (a cached run reuses them)
    t_features = time.time() - t_start
    patch = cfg.backbone.patch_size
    targets, present = [], []
    for d in train:
        fr, pr = segment_fractions(d["mask"], d["objects"], cfg.image_size, patch)
        targets.append(weighted_targets(fr, a.bg_weight))
        present.append(pr)
    # clip starts: (demo, first kept frame) with clip_len frames after it
    starts = [(i, s) for i, d in enumerate(train) for s in range(len(d["rgb"]) - a.clip_len + 1)]
    n_frames = sum(len(d["rgb"]) for d in train)
    print(f"{len(train)} training demos ({n_frames} frames, {len(starts)} clips of {a.clip_len}), "
          f"{len(val)} validation demos; features ready after {t_features:.0f} s", flush=True)

    for name, p in model.named_parameters():
        p.requires_grad_(is_trainable(name))
    aux_head = make_aux_head(cfg, a.seed)
    pos_head = make_pos_head(cfg, a.seed)
    pcode = position_code(cfg.grid)
    vpos_head = make_vpos_head(cfg, a.seed, pcode.shape[1])
    init_record = None
    if a.init_from is not None:
        init = torch.load(a.init_from, weights_only=False)
        # what that stage exported: its moving average when it kept one (--ema), else its weights
        start = "ema" if "ema" in init else "trainable"
        model.load_state_dict(init[start], strict=False)
        # what the second stage started from, so the record describes the whole training
        init_record = {"file": str(a.init_from), "sha256": sha256_file(a.init_from), "step": init["step"],
                       "weights": "the moving average" if start == "ema" else "the live weights",
                       "config": init["config"], "train_secs": init["train_secs"],
                       "curve": [{k: r[k] for k in ("step", "val_fg_ari", "val_fg_ari_slot_attention") if k in r}
                                 for r in init["log"]]}
    params = ([p for n, p in model.named_parameters() if is_trainable(n)] + list(aux_head.parameters())
              + list(pos_head.parameters()) + list(vpos_head.parameters()))
    dec_params = [p for n, p in model.named_parameters() if n.startswith("decoder.")]
    dec_ids = {id(p) for p in dec_params}
    groups = [{"params": dec_params, "mult": a.dec_lr_mult}]
    if not a.decoder_only:
        groups.insert(0, {"params": [p for p in params if id(p) not in dec_ids], "mult": 1.0})
    else:
        # the slots are what they were after the previous stage: only the decoder learns
        for n_, p_ in model.named_parameters():
            p_.requires_grad_(n_.startswith("decoder."))
        params = dec_params
    opt = torch.optim.Adam(groups, lr=a.lr)
    state_path, log_path = work / a.run / "state.pt", work / a.run / "log.jsonl"
    config = run_config(a)
    step, log, train_secs = 0, [], 0.0
    if state_path.exists():
        st = torch.load(state_path, weights_only=False)
        if st["config"] != config:
            diff = {k: (st["config"].get(k), v) for k, v in config.items() if st["config"].get(k) != v}
            sys.exit(f"error: {state_path} is a run with other settings {diff}; remove {work / a.run} to start over")
        model.load_state_dict(st["trainable"], strict=False)
        aux_head.load_state_dict(st["aux_head"])
        if "pos_head" in st:
            pos_head.load_state_dict(st["pos_head"])
        if "vpos_head" in st:
            vpos_head.load_state_dict(st["vpos_head"])
        opt.load_state_dict(st["optim"])
        step, log, train_secs = st["step"], st["log"], st["train_secs"]
        print(f"resumed at step {step} ({train_secs:.0f} s of training so far)", flush=True)

    # the weight average: why — a decoder mask is an arg-max over slots, and the validation FG-ARI
    # of the live weights swings by ±0.1 between evaluations 100 steps apart (docs/models.md §2.6)
    ema_model = copy.deepcopy(model) if a.ema > 0 else None
    if ema_model is not None and state_path.exists() and "ema" in st:
        ema_model.load_state_dict(st["ema"], strict=False)

    # (average, live) tensor pairs, paired once: the update runs every step
    ema_pairs = [] if ema_model is None else [
        (p, live) for (n, p), live in zip(ema_model.named_parameters(), model.parameters()) if is_trainable(n)]

    def ema_update():
        with torch.no_grad():
            for p, live in ema_pairs:
                p.mul_(a.ema).add_(live, alpha=1.0 - a.ema)

    def scores(average_is_live: bool = False) -> dict:
        """The validation scores of the live weights and, with --ema, of the average (the same
        numbers when `average_is_live`: at the start, before any update)."""
        row = evaluate(model, val, val_feats, a)
        if ema_model is not None:
            avg = row if average_is_live else evaluate(ema_model, val, val_feats, a)
            row |= {f"{k}_ema": v for k, v in avg.items() if k != "val_frames"}
        return row

    def save():
        extra = {} if ema_model is None else {"ema": trainable_state(ema_model)}
        atomic_torch_save({"config": config, "step": step, "trainable": trainable_state(model), **extra,
                           "aux_head": aux_head.state_dict(),
                           "pos_head": pos_head.state_dict(), "vpos_head": vpos_head.state_dict(), "optim": opt.state_dict(), "log": log, "train_secs": train_secs}, state_path)
        atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in log))

    if step == 0 and not log:
        # no update yet, and nothing resumed: the average is a copy of the live weights
        log.append({"step": 0, **scores(average_is_live=True)})
        print(json.dumps(log[-1]), flush=True)
        # kept at once, so that a features-only call (--stop-after 0) leaves its evaluation to the
        # call that trains instead of that call repeating it
        save()
    acc = {"loss": 0.0, "rec": 0.0, "mask_dec": 0.0, "mask_sa": 0.0, "dice_dec": 0.0, "aux": 0.0, "purity": 0.0,
           "pos": 0.0, "vpos": 0.0, "n": 0}
    t_last = time.time()
    end = a.steps if a.stop_after is None else min(a.steps, a.stop_after)
    while step < end:
        g = torch.Generator().manual_seed(a.seed * 1_000_003 + step)
        pick = torch.randint(len(starts), (a.batch,), generator=g).tolist()
        bb = torch.stack([train_feats[starts[i][0]][starts[i][1]:starts[i][1] + a.clip_len] for i in pick])
        tgt = torch.cat([targets[starts[i][0]][starts[i][1]:starts[i][1] + a.clip_len] for i in pick])
        prs = torch.cat([present[starts[i][0]][starts[i][1]:starts[i][1] + a.clip_len] for i in pick])
        noise = torch.randn(a.batch, cfg.num_slots, cfg.slot_dim, generator=g)
        m = a.batch * a.clip_len
        render = torch.rand(m, cfg.n_patches, generator=g).argsort(1)[:, :a.render_patches]
        for group in opt.param_groups:
            group["lr"] = lr_at(step, a) * group["mult"]

        with torch.set_grad_enabled(not a.decoder_only):
            feats = model.encoder.module.output_transform(bb)
            slots, sa = run_processor(model, feats, noise, cfg)
        recon, log_dec = decode(model.decoder.module, slots.flatten(0, 1), render)
        target_feats = torch.gather(bb.flatten(0, 1), 1, render[..., None].expand(-1, -1, bb.shape[-1]))
        rec = F.mse_loss(recon[..., :bb.shape[-1]], target_feats)
        log_sa = torch.log(sa.flatten(0, 1).clamp_min(1e-8))
        mask_dec, mask_sa, dice_dec, slot_target = mask_losses(log_dec, log_sa, tgt, prs, a.w_sa)
        aux = F.binary_cross_entropy_with_logits(aux_head(slots.flatten(0, 1)), slot_target)
        purity = purity_loss(sa.flatten(0, 1), slot_target, cfg.slot_attention_eps)
        pos = centroid_loss(pos_head, slots.flatten(0, 1), slot_target, cfg.grid)
        corr = model.processor.module.corrector
        values = corr.to_v(corr.norm_features(feats))  # [B,T,P,kvq]
        read = vpos_head(values)
        vpos = F.mse_loss(read, pcode.expand_as(read))
        if a.decoder_only:
            loss = a.w_rec * rec + a.w_dec * mask_dec
        else:
            loss = (a.w_vpos * vpos + a.w_rec * rec + a.w_dec * mask_dec + a.w_sa * mask_sa + a.w_aux * aux
                    + a.w_purity * purity + a.w_pos * pos)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, a.clip_grad)
        opt.step()
        if ema_model is not None:
            ema_update()
        step += 1
        now = time.time()
        train_secs += now - t_last
        t_last = now
        for k, v in (("loss", loss), ("rec", rec), ("mask_dec", mask_dec), ("mask_sa", mask_sa),
                     ("dice_dec", dice_dec), ("aux", aux), ("purity", purity), ("pos", pos), ("vpos", vpos)):
            acc[k] += float(v.detach())
        acc["n"] += 1
        if step % a.eval_every == 0 or step == a.steps:
            row = {"step": step, **{k: acc[k] / acc["n"] for k in acc if k != "n"},
                   "lr": lr_at(step - 1, a), "train_secs": round(train_secs, 1)}
            row.update(scores())
            log.append(row)
            print(json.dumps(row), flush=True)
            acc = {k: 0.0 for k in acc} | {"n": 0}
            t_last = time.time()  # evaluation time is not training time
        if step % a.save_every == 0 or step == end:
            save()
            t_last = time.time()
    if step < a.steps:
        print(f"stopped after step {step} of {a.steps} (--stop-after); {state_path} continues it", flush=True)
        return

    # the result as make_demo_weights.py will read it: rounded to float16, then scored again
    exported = model if ema_model is None else ema_model
    tmp_model = demo_videosaur(a.backbone_seed)
    tmp_model.load_state_dict({k: v.to(torch.float16).to(torch.float32) for k, v in trainable_state(exported).items()},
                              strict=False)
    final = evaluate(tmp_model, val, val_feats, a)
    record = {
        "objective": "feature reconstruction (MSE, decoder channels 0-383, 64 random patches a frame) + per frame "
                     "Hungarian-matched ground-truth segment fractions (background share x bg_weight): cross-entropy + "
                     "Dice on the decoder masks (x w_dec) and on slot attention's masks (x w_sa), the purity of slot "
                     "attention's weighted means (x w_purity), a training-only linear slot -> mask read-out (x w_aux, "
                     "not exported); docs/models.md §2.6",
        "config": config, "backbone_seed": a.backbone_seed, "init": init_record,
        "train_data": f"ljepa synth --tasks {a.train_tasks} --demos {a.train_demos} --seed {a.train_seed} "
                      f"--min-steps {a.min_steps} --max-steps {a.max_steps}; every {a.frameskip}th frame",
        "val_data": f"ljepa synth --tasks {a.val_tasks} --demos {a.val_demos} --seed {a.val_seed}; "
                    f"first {a.val_frames} kept frames",
        "train_frames": n_frames, "steps": step, "train_minutes": round(train_secs / 60, 1),
        "feature_minutes": round(feature_secs / 60, 1), "final_float16": final,
        "exported": "the moving average (--ema)" if ema_model is not None else "the live weights",
        "curve": [{k: r[k] for k in ("step", "loss", "val_fg_ari", "val_fg_ari_ema", "val_ari_all", "val_ari_all_ema")
                   if k in r} for r in log],
        "torch": torch.__version__, "threads": a.threads, "host": platform.machine(),
    }
    save_trained(exported, a.weights_out, record)
    atomic_write_text(work / a.run / "result.json", json.dumps(record, indent=1, sort_keys=True))
    print(f"wrote {a.weights_out} ({sha256_file(a.weights_out)[:12]}): validation FG-ARI "
          f"{final['val_fg_ari']:.3f} (float16 weights), {train_secs / 60:.1f} min of training", flush=True)


if __name__ == "__main__":
    main()
