"""The one frame policy of training, evaluation and serving: uint8 frames -> the model's square."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float [0, 1] (N, 3, size, size): the one frame policy of training, evaluation
    and serving. Non-square frames are resized (stretched) to the square, never cropped or padded: a crop
    can cut the gripper or the goal out of view, padding spends tokens on black bars, and the VAE and the
    policy only ever see frames stretched the same way (Octo and OpenVLA resize OXE frames so too).
    Area-averaged when shrinking both sides, bilinear otherwise."""
    x = frames.permute(0, 3, 1, 2).float() / 255.0
    h, w = x.shape[-2:]
    if h != size or w != size:
        shrink = x.shape[-1] > size if h == w else (h >= size and w >= size)
        x = F.interpolate(x, size=(size, size), mode="area" if shrink else "bilinear")
    return x


def shift_frames(x: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """Frames (..., H, W) of any dtype translated by (dy, dx) pixels, edges replicated: pixel (i, j) of
    the result is pixel (clamp(i + dy), clamp(j + dx)) of ``x``, so the scene moves up-left for positive
    offsets. This is DrQ's random shift (pad by replication, crop) with the crop fixed; (0, 0) is ``x``."""
    if dy == 0 and dx == 0:
        return x
    h, w = x.shape[-2:]
    rows = (torch.arange(h) + dy).clamp_(0, h - 1)
    cols = (torch.arange(w) + dx).clamp_(0, w - 1)
    return x[..., rows[:, None], cols[None, :]]


def shift_offsets(views: int, pad: int) -> list[tuple[int, int]]:
    """The (dy, dx) of each of ``views`` shifted views (plus view 0, the frame itself), at most ``pad``
    pixels each way: drawn once, without repeats, from a fixed generator, so every run (and the latent
    cache) with the same (views, pad) uses the same shifts, whatever its seed."""
    if views < 0 or pad < 0:
        raise ValueError(f"shift views and pad must be >= 0, got views={views}, pad={pad}")
    grid = [(dy, dx) for dy in range(-pad, pad + 1) for dx in range(-pad, pad + 1) if (dy, dx) != (0, 0)]
    if views > len(grid):
        raise ValueError(f"{views} shifted views need more than the {len(grid)} distinct shifts of at most {pad} px")
    pick = np.random.default_rng(0).choice(len(grid), size=views, replace=False)
    return [(0, 0)] + [grid[i] for i in pick]
