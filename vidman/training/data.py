"""Pre-encoded training data: VAE latents and text embeddings computed once, windows gathered per step.

Training never runs the VAE encoder or the text encoder: every camera frame of a dataset is encoded
once and cached on disk under ``$VIDMAN_CACHE`` (default ``~/.cache/vidman``), keyed by the dataset's
identity, the VAE's identity and the camera; the cache holds one latent per frame in the dataset's
global frame order. A batch is then one vectorised gather (``window_indices``) over in-memory tensors.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from vidman.config import WindowConfig
from vidman.data.lerobot import LeRobotMeta, decode_video, read_columns
from vidman.data.normalize import Normalizer
from vidman.data.windows import episode_bounds, window_indices


def cache_root() -> Path:
    return Path(os.environ.get("VIDMAN_CACHE", Path.home() / ".cache" / "vidman"))


def dataset_fingerprint(meta: LeRobotMeta) -> str:
    """Identity of a finished dataset: its location and its metadata content."""
    h = hashlib.sha256(str(Path(meta.root).resolve()).encode())
    h.update((Path(meta.root) / "meta" / "info.json").read_bytes())
    return h.hexdigest()[:16]


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float [0, 1] (N, 3, size, size), area-averaged when shrinking."""
    x = frames.permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="area" if x.shape[-1] > size else "bilinear")
    return x


def encode_camera(meta: LeRobotMeta, camera: str, tokenizer, image_size: int, chunk: int = 256) -> torch.Tensor:
    """Latents (N, C, h, w) of every frame of ``camera``, cached per (dataset, VAE, camera)."""
    key = f"observation.images.{camera}"
    if key not in meta.features:
        raise KeyError(f"{meta.root}: no camera feature {key!r}; cameras here: {meta.camera_keys}")
    path = cache_root() / "latents" / dataset_fingerprint(meta) / tokenizer.identity / f"{camera}.safetensors"
    if path.exists():
        return load_file(path)["latents"]
    frames = torch.from_numpy(decode_video(meta, key))  # (N, H, W, 3) uint8
    out = []
    with torch.inference_mode():
        for i in range(0, len(frames), chunk):
            out.append(tokenizer.encode(resize_frames(frames[i : i + chunk], image_size)).float().cpu())
    latents = torch.cat(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    save_file({"latents": latents.contiguous()}, tmp)
    os.replace(tmp, path)
    return latents


@dataclass
class EncodedData:
    """Frames of one or more datasets, concatenated in global order, with everything pre-encoded."""

    latents: dict[str, torch.Tensor]  # camera -> (N, C, h, w)
    state: torch.Tensor | None  # (N, D) raw proprioception, None for video-only data
    action: torch.Tensor | None  # (N, A) raw actions, None for video-only data
    task: torch.Tensor  # (N,) index into ``tasks`` / ``text``
    episode: np.ndarray  # (N,) global episode number (unique across datasets)
    ep_from: np.ndarray  # (N,) first global frame of the frame's episode
    ep_to: np.ndarray  # (N,) one past its last frame
    tasks: list[str]  # instruction text per task index
    text: torch.Tensor  # (num_tasks, L, D) text-encoder output
    text_mask: torch.Tensor  # (num_tasks, L) bool
    fps: float

    def __len__(self) -> int:
        return len(self.task)

    def frames_of(self, episodes: np.ndarray) -> np.ndarray:
        """Global frame indices belonging to the given global episodes."""
        return np.flatnonzero(np.isin(self.episode, episodes))


def encode_datasets(roots, cameras, tokenizer, text_encoder, image_size: int, with_actions: bool = True) -> EncodedData:
    """Load and pre-encode every frame of ``roots`` for ``cameras`` (video) and the instructions."""
    lat: dict[str, list] = {c: [] for c in cameras}
    states, actions, tasks_col, episodes, lengths = [], [], [], [], []
    tasks: list[str] = []
    fps = None
    ep_offset = 0
    for root in roots:
        meta = LeRobotMeta.load(root)
        fps = fps or meta.fps
        if meta.fps != fps:
            raise ValueError(f"{root}: fps {meta.fps} differs from {fps} of the first dataset")
        for c in cameras:
            lat[c].append(encode_camera(meta, c, tokenizer, image_size))
        keys = ["task_index", "episode_index"] + (["observation.state", "action"] if with_actions else [])
        cols = read_columns(meta, keys)
        for t in meta.tasks:  # one task table across datasets, keyed by instruction text
            if t not in tasks:
                tasks.append(t)
        tasks_col.append(np.asarray([tasks.index(t) for t in meta.tasks])[cols["task_index"]])
        ep = np.asarray(cols["episode_index"])  # frames are stored episode after episode
        starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1]
        lens = np.diff(np.r_[starts, len(ep)])
        episodes.append(np.repeat(np.arange(len(lens)) + ep_offset, lens))
        lengths.extend(lens.tolist())
        ep_offset += len(lens)
        if with_actions:
            states.append(torch.as_tensor(np.asarray(cols["observation.state"]), dtype=torch.float32))
            actions.append(torch.as_tensor(np.asarray(cols["action"]), dtype=torch.float32))
    _, ep_from, ep_to = episode_bounds(np.asarray(lengths))
    text, mask = text_encoder.encode(tasks)
    return EncodedData(
        latents={c: torch.cat(v) for c, v in lat.items()},
        state=torch.cat(states) if with_actions else None,
        action=torch.cat(actions) if with_actions else None,
        task=torch.as_tensor(np.concatenate(tasks_col), dtype=torch.long),
        episode=np.concatenate(episodes),
        ep_from=ep_from,
        ep_to=ep_to,
        tasks=tasks,
        text=text.float().cpu(),
        text_mask=mask.cpu(),
        fps=float(fps),
    )


def split_episodes(data: EncodedData, val_every: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold out every ``val_every``-th episode of each task, and at least one of every task with two or
    more episodes (0 = none). Returns (train, val) global episode ids."""
    eps = np.unique(data.episode)
    if val_every <= 0:
        return eps, eps[:0]
    first = {e: int(np.flatnonzero(data.episode == e)[0]) for e in eps}
    val, count, last = [], {}, {}
    for e in eps:
        t = int(data.task[first[e]])
        count[t] = count.get(t, 0) + 1
        last[t] = e
        if count[t] % val_every == 0:
            val.append(e)
    held = {int(data.task[first[e]]) for e in val}
    val += [last[t] for t in count if t not in held and count[t] >= 2]  # every task keeps a held-out episode
    val = np.asarray(sorted(val), dtype=eps.dtype)
    return np.setdiff1d(eps, val), val


def action_stats(data: EncodedData, frames: np.ndarray) -> dict:
    """Normalisation statistics of actions and proprioception over the given frames."""
    out = {}
    for key, x in (("action", data.action), ("observation.state", data.state)):
        v = x[torch.as_tensor(frames)].numpy().astype(np.float64)
        out[key] = {"mean": v.mean(0), "std": v.std(0), "min": v.min(0), "max": v.max(0), "count": np.array([len(v)])}
    return out


class WindowSource:
    """Training windows over pre-encoded data: ``batch(idx)`` is one gather (see trainer.BatchSource)."""

    def __init__(self, data: EncodedData, window: WindowConfig, frames: np.ndarray | None = None,
                 normalizer: Normalizer | None = None, with_actions: bool = True, wrist_history: bool = False):
        self.data, self.window, self.normalizer, self.with_actions = data, window, normalizer, with_actions
        self.wrist_history = wrist_history  # wrist latents of the m history frames (PolicyConfig.wrist_history)
        self.frames = np.arange(len(data)) if frames is None else np.asarray(frames)
        if with_actions and (data.action is None or normalizer is None):
            raise ValueError("WindowSource(with_actions=True) needs actions in the data and a Normalizer")
        missing = [c for c in (*window.cameras, *window.wrist_cameras) if c not in data.latents]
        if missing:
            raise KeyError(f"cameras {missing} were not encoded; encoded: {sorted(data.latents)}")

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, idx: np.ndarray) -> dict:
        d, w = self.data, self.window
        cur = self.frames[np.asarray(idx)]
        fidx, fpad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.frame_offsets)  # (B, m+n)
        fidx_t = torch.as_tensor(fidx)
        video = torch.cat([d.latents[c][fidx_t] for c in w.cameras], dim=1)  # (B, cams*(m+n), C, h, w)
        task = d.task[torch.as_tensor(cur)]
        out = {
            "video": video.permute(0, 2, 1, 3, 4).contiguous(),  # (B, C, T, h, w)
            "video_is_pad": torch.as_tensor(np.tile(fpad, (1, len(w.cameras)))),  # (B, T)
            "text": d.text[task],  # (B, L, D)
            "text_mask": d.text_mask[task],  # (B, L)
        }
        if w.wrist_cameras and self.wrist_history:
            hist = fidx_t[:, : w.history]  # (B, m) the history frames, oldest first
            out["wrist"] = torch.cat([d.latents[c][hist] for c in w.wrist_cameras], 1)  # (B, Nw*m, C, h, w)
        elif w.wrist_cameras:
            out["wrist"] = torch.stack([d.latents[c][torch.as_tensor(cur)] for c in w.wrist_cameras], 1)  # (B, Nw, C, h, w)
        if self.with_actions:
            aidx, apad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.action_offsets)  # (B, h)
            out["action"] = self.normalizer.normalize("action", d.action[torch.as_tensor(aidx)])  # (B, h, A)
            out["action_is_pad"] = torch.as_tensor(apad)
            out["state"] = self.normalizer.normalize("observation.state", d.state[torch.as_tensor(cur)])  # (B, D)
        return out
