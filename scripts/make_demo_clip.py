#!/usr/bin/env python3
"""Writes demo/clip_rgb.safetensors: 16 frames of coloured discs pushed across a table under a
moving gripper, 128x128 RGB uint8 (the size LIBERO stores), for `just demo`."""

import numpy as np
import torch
from safetensors.torch import save_file

T, S = 16, 128
yy, xx = np.mgrid[0:S, 0:S]
frames = []
discs = [((30, 40), (2.0, 1.0), (200, 40, 40)), ((90, 80), (-1.5, 0.5), (40, 160, 60)), ((60, 100), (0.5, -2.0), (50, 70, 200))]
for t in range(T):
    img = np.zeros((S, S, 3), np.float32)
    img[:] = (150, 120, 90)  # wooden table
    img += ((xx + yy) % 16 < 8)[..., None] * 8.0
    for (cy, cx), (vy, vx), col in discs:
        y, x = cy + vy * t, cx + vx * t
        img[(yy - y) ** 2 + (xx - x) ** 2 < 12 ** 2] = col
    gy, gx = 20 + 4 * t, 64 + 10 * np.sin(t / 3)
    img[(abs(yy - gy) < 6) & (abs(xx - gx) < 10)] = (220, 220, 220)  # the gripper
    frames.append(np.clip(img, 0, 255).astype(np.uint8))
save_file({"rgb": torch.from_numpy(np.stack(frames))}, "demo/clip_rgb.safetensors")
print("wrote demo/clip_rgb.safetensors")
