"""Windows: which frames and actions one sample needs, and the batches training and evaluation gather.

A window around a *current* frame ``i`` of an episode holds the frames at ``i + offset`` for each
offset of a :class:`vidman.config.WindowConfig`. Offsets that fall outside the episode are clamped
to its first/last frame and flagged as padding, exactly as lerobot's ``delta_timestamps`` do.
Everything here is vectorised over a batch of current frames. ``WindowSource`` gathers the windows
of pre-encoded data (``data.latents.EncodedData``) as one batch; it is the one window
implementation of stage 1, stage 2 and offline evaluation (the BC baseline gathers pixels through
the same ``window_indices``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.data.normalize import ACTION_KEY, STATE_KEY, Normalizer, normalize_by_dataset

if TYPE_CHECKING:
    from vidman.data.latents import EncodedData


def window_indices(
    current: np.ndarray, episode_from: np.ndarray, episode_to: np.ndarray, offsets: list[int] | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global frame indices of a window and its padding mask.

    current: (B,) global index of each sample's current frame.
    episode_from / episode_to: (B,) global index range [from, to) of that frame's episode.
    offsets: (K,) frame offsets relative to the current frame.
    Returns idx (B, K) int64 clamped into the episode, and is_pad (B, K) bool.
    """
    current = np.asarray(current, dtype=np.int64)[:, None]
    lo = np.asarray(episode_from, dtype=np.int64)[:, None]
    hi = np.asarray(episode_to, dtype=np.int64)[:, None] - 1
    raw = current + np.asarray(offsets, dtype=np.int64)[None, :]  # (B, K)
    idx = np.clip(raw, lo, hi)
    return idx, raw != idx


def episode_bounds(episode_lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame episode bounds for frames stored episode after episode.

    Returns (episode_of_frame (N,), frame_from (N,), frame_to (N,)): for every global frame, its
    episode's position in ``episode_lengths`` and that episode's [from, to) range.
    """
    lengths = np.asarray(episode_lengths, dtype=np.int64)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    ep = np.repeat(np.arange(len(lengths)), lengths)
    return ep, starts[ep], ends[ep]


class WindowSource:
    """Training windows over pre-encoded data: ``batch(idx)`` is one gather (see training.sampling.BatchSource).

    ``weights`` (one per dataset of ``data``): each sample comes from dataset k with probability
    ``weights[k] / sum(weights)``, whatever the datasets' sizes, and from a uniform frame within it:
    ``sample_weights`` gives each position ``weights[k] / frames of k``, and the trainer draws a step's
    batch from them as a pure function of seed and step (deterministic, resumable). Without weights
    every frame is equally likely (the datasets' sizes weigh them).

    ``views`` > 1 (image augmentation): the data's shifted views (``EncodedData.view``) join as more
    positions, position ``p`` being frame ``p % len(frames)`` of view ``p // len(frames)``, so the
    trainer's seeded draw also picks each sample's view (one view for all its frames and cameras)."""

    def __init__(self, data: EncodedData, window: WindowConfig, frames: np.ndarray | None = None,
                 normalizer: Normalizer | None = None, with_actions: bool = True, wrist_history: bool = False,
                 weights: list[float] | None = None, views: int = 1):
        self.data, self.window, self.normalizer, self.with_actions = data, window, normalizer, with_actions
        self.wrist_history = wrist_history  # wrist latents of the m history frames (PolicyConfig.wrist_history)
        self.frames = np.arange(len(data)) if frames is None else np.asarray(frames)
        if not 1 <= views <= 1 + len(data.shifted):
            raise ValueError(f"views={views}: the data holds {1 + len(data.shifted)} view(s) (encode_datasets(shifts=...))")
        self.views = views
        if with_actions and (data.action is None or normalizer is None):
            raise ValueError("WindowSource(with_actions=True) needs actions in the data and a Normalizer")
        missing = [c for c in (*window.cameras, *window.wrist_cameras) if c not in data.latents]
        if missing:
            raise KeyError(f"cameras {missing} were not encoded; encoded: {sorted(data.latents)}")
        self.sample_weights = None  # (len,) relative weights of the positions, read by the trainer
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if len(w) != len(data.roots) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
                raise ValueError(f"weights {list(weights)} must be {len(data.roots)} non-negative numbers, one per "
                                 f"dataset ({data.roots}), not all zero")
            owner = data.dataset[self.frames]
            count = np.bincount(owner, minlength=len(w))
            empty = [data.roots[k] for k in range(len(w)) if w[k] > 0 and not count[k]]
            if empty:
                raise ValueError(f"datasets {empty} have weight but no training frames")
            self.sample_weights = np.tile(w[owner] / count[owner], views)

    def __len__(self) -> int:
        return len(self.frames) * self.views

    def _latents(self, camera: str, idx: torch.Tensor, view: np.ndarray) -> torch.Tensor:
        """float latents of ``camera`` at global frames ``idx`` (B, ...), sample b from view ``view[b]``."""
        if self.views == 1:
            return self.data.latents[camera][idx].float()
        out = None
        for v in np.unique(view):
            m = torch.from_numpy(view == v)
            part = self.data.view(int(v))[camera][idx[m]].float()
            if out is None:
                out = part.new_empty((len(idx), *part.shape[1:]))
            out[m] = part
        return out

    def batch(self, idx: np.ndarray) -> dict:
        d, w = self.data, self.window
        pos = np.asarray(idx)
        cur, view = self.frames[pos % len(self.frames)], pos // len(self.frames)
        fidx, fpad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.frame_offsets)  # (B, m+n)
        fidx_t = torch.as_tensor(fidx)
        video = torch.cat([self._latents(c, fidx_t, view) for c in w.cameras], dim=1)  # (B, cams*(m+n), C, h, w)
        task = d.task[torch.as_tensor(cur)]
        out = {
            "video": video.permute(0, 2, 1, 3, 4).contiguous(),  # (B, C, T, h, w)
            "video_is_pad": torch.as_tensor(np.tile(fpad, (1, len(w.cameras)))),  # (B, T)
            "text": d.text[task],  # (B, L, D)
            "text_mask": d.text_mask[task],  # (B, L)
        }
        if w.wrist_cameras and self.wrist_history:
            hist = fidx_t[:, : w.history]  # (B, m) the history frames, oldest first
            out["wrist"] = torch.cat([self._latents(c, hist, view) for c in w.wrist_cameras], 1)  # (B, Nw*m, C, h, w)
        elif w.wrist_cameras:
            cur_t = torch.as_tensor(cur)
            out["wrist"] = torch.stack([self._latents(c, cur_t, view) for c in w.wrist_cameras], 1)  # (B, Nw, C, h, w)
        if self.with_actions:
            aidx, apad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.action_offsets)  # (B, h)
            owner = d.dataset[cur]  # each sample's dataset: a mixture may normalise each with its own stats
            out["action"] = normalize_by_dataset(self.normalizer, ACTION_KEY, d.action[torch.as_tensor(aidx)], owner)  # (B, h, A)
            out["action_is_pad"] = torch.as_tensor(apad)
            state = d.state[torch.as_tensor(cur)]  # (B, D); (B, 0) without proprioception
            out["state"] = normalize_by_dataset(self.normalizer, STATE_KEY, state, owner) if d.has_state else state
        return out


VIDEO_KEYS = ("video", "video_is_pad", "text", "text_mask")  # what the video loss reads of a batch


class CotrainSource:
    """Stage 2's co-training batches (``--variant cotrain --cotrain-data``): every batch of ``actions``
    (a ``WindowSource`` of demos) plus as many windows of ``videos`` (a ``WindowSource`` of action-free
    video, ``with_actions=False``) under ``"cotrain"``, which only the video loss reads.

    The demo positions are the trainer's seeded draw, as without co-training, so the action loss sees
    the same batches as an action-only run; the video positions are a pure function of those (a
    generator seeded by them), so a resumed run draws them again exactly."""

    def __init__(self, actions: WindowSource, videos: WindowSource):
        if videos.with_actions:
            raise ValueError("CotrainSource: the video source must be built with with_actions=False")
        if list(videos.window.cameras) != list(actions.window.cameras) or videos.window.frame_offsets != actions.window.frame_offsets:
            raise ValueError(f"CotrainSource: the video windows (cameras {list(videos.window.cameras)}, offsets "
                             f"{videos.window.frame_offsets}) must be the demos' ({list(actions.window.cameras)}, "
                             f"{actions.window.frame_offsets})")
        self.actions, self.videos = actions, videos
        self.sample_weights = actions.sample_weights
        w = videos.sample_weights
        self._video_p = None if w is None else w / w.sum()

    def __len__(self) -> int:
        return len(self.actions)

    def video_positions(self, idx: np.ndarray) -> np.ndarray:
        rng = np.random.default_rng(np.asarray(idx, dtype=np.int64).ravel().tolist())
        return rng.choice(len(self.videos), size=len(idx), p=self._video_p)

    def batch(self, idx: np.ndarray) -> dict:
        out = self.actions.batch(idx)
        v = self.videos.batch(self.video_positions(idx))
        out["cotrain"] = {k: v[k] for k in VIDEO_KEYS}
        return out


def with_videos(batch: dict, extra: dict | None) -> dict:
    """The video-loss batch: ``batch``'s windows with ``extra``'s (``CotrainSource``) appended."""
    if extra is None:
        return batch
    if extra["text"].shape[1:] != batch["text"].shape[1:]:
        raise ValueError(f"co-training videos' instructions are encoded as {tuple(extra['text'].shape[1:])}, the demos' "
                         f"as {tuple(batch['text'].shape[1:])}: encode both with one text encoder")
    return {k: torch.cat([batch[k], extra[k].to(batch[k].dtype)]) for k in VIDEO_KEYS}
