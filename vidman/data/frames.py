"""The one frame policy of training, evaluation and serving: uint8 frames -> the model's square."""

from __future__ import annotations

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
