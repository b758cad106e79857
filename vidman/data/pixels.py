"""The pixel-window data path: camera frames as uint8 pixels, not VAE latents (the image BC baseline's).

Every camera frame is decoded once, resized to the model's image size and kept in memory as uint8;
a batch is one vectorised gather (``window_indices``) of the same m history frames (every s steps)
VidMan's window holds, plus the normalised proprioception, the mean-pooled instruction embedding and
the normalised action chunk. Training (``vidman.training.bc``) and evaluation (held-out windows,
``vidman.evaluation.runs``) both read it from here.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.data.frames import resize_frames, shift_frames
from vidman.data.latents import EncodedData, encode_datasets
from vidman.data.lerobot import LeRobotMeta, decode_frames
from vidman.data.normalize import Normalizer
from vidman.data.windows import window_indices


def pool_text(emb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean over tokens (sentence-transformers' pooling): (B, L, D), (B, L) -> (B, D)."""
    w = mask.to(emb.dtype)[..., None]  # (B, L, 1)
    return (emb * w).sum(1) / w.sum(1).clamp_min(1.0)


def to_uint8(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> uint8 (N, 3, size, size): the one resize both training and the policy use."""
    return (resize_frames(frames, size) * 255).round().to(torch.uint8)


def load_frame_data(roots: list[str], cameras: tuple[str, ...], image_size: int, text_encoder,
                    chunk: int = 512) -> EncodedData:
    """Datasets as ``EncodedData`` whose ``latents[camera]`` hold uint8 pixels (N, 3, S, S), not VAE latents.

    Episodes, tasks, states, actions and text come from ``encode_datasets`` (no camera encoded there),
    so frame order and episode bookkeeping are exactly those of the VidMan runs on the same data."""
    data = encode_datasets(roots, (), None, text_encoder, image_size)
    frames: dict[str, list[torch.Tensor]] = {c: [] for c in cameras}
    for root in roots:
        meta = LeRobotMeta.load(root)
        for c in cameras:
            raw = torch.from_numpy(decode_frames(meta, c))  # (N_root, H, W, 3); full key or short name
            frames[c].append(torch.cat([to_uint8(raw[i : i + chunk], image_size) for i in range(0, len(raw), chunk)]))
    data.latents = {c: torch.cat(v) for c, v in frames.items()}
    for c, x in data.latents.items():
        if len(x) != len(data):
            raise ValueError(f"camera {c!r}: {len(x)} decoded frames but {len(data)} rows in the datasets {roots}")
    return data


class PixelSource:
    """Pixel training windows (the BC baseline's): ``batch(idx)`` gathers frames, state, pooled text and action chunks.

    ``shifts`` (``frames.shift_offsets``) are image-augmentation views, as VidMan's stage 2 takes them
    (``WindowSource(views=...)``): position ``p`` is frame ``p % len(frames)`` shifted by
    ``shifts[p // len(frames)]``, one shift for all of a sample's frames and cameras."""

    def __init__(self, data: EncodedData, window: WindowConfig, normalizer: Normalizer, frames: np.ndarray | None = None,
                 shifts: list[tuple[int, int]] | None = None):
        self.shifts = [tuple(v) for v in (shifts or [(0, 0)])]
        if data.action is None:
            raise ValueError("PixelSource needs actions in the data")
        missing = [c for c in window.cameras if c not in data.latents]
        if missing:
            raise KeyError(f"cameras {missing} were not loaded; loaded: {sorted(data.latents)}")
        self.data, self.window, self.normalizer = data, window, normalizer
        self.frames = np.arange(len(data)) if frames is None else np.asarray(frames)
        self.text = pool_text(data.text, data.text_mask)  # (num_tasks, D)

    def __len__(self) -> int:
        return len(self.frames) * len(self.shifts)

    def _frames(self, camera: str, idx: torch.Tensor, view: np.ndarray) -> torch.Tensor:
        x = self.data.latents[camera][idx]  # (B, m, 3, S, S) uint8
        for v in np.unique(view):
            if self.shifts[v] != (0, 0):
                m = torch.from_numpy(view == v)
                x[m] = shift_frames(x[m], *self.shifts[v])
        return x

    def batch(self, idx: np.ndarray) -> dict:
        d, w = self.data, self.window
        pos = np.asarray(idx)
        cur, view = self.frames[pos % len(self.frames)], pos // len(self.frames)
        fidx, _ = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.frame_offsets)  # (B, m), clamped at episode start
        aidx, apad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.action_offsets)  # (B, h)
        cur_t = torch.as_tensor(cur)
        return {
            "frames": {c: self._frames(c, torch.as_tensor(fidx), view) for c in w.cameras},  # cam -> (B, m, 3, S, S) uint8
            "state": self.normalizer.normalize("observation.state", d.state[cur_t]),  # (B, D)
            "text": self.text[d.task[cur_t]],  # (B, D_text)
            "action": self.normalizer.normalize("action", d.action[torch.as_tensor(aidx)]),  # (B, h, A)
            "action_is_pad": torch.as_tensor(apad),  # (B, h)
        }


def pixel_window(window: WindowConfig) -> WindowConfig:
    """The BC baseline's window: VidMan's m history frames of every camera (wrist included), no future."""
    return dataclasses.replace(window, future=0, cameras=(*window.cameras, *window.wrist_cameras), wrist_cameras=())
