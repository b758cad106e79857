"""VidMan training windows over a LeRobot v3.0 dataset.

Every frame of the selected episodes is once the *current* frame: the sample holds the m + n frames at
``window.frame_offsets`` of each camera, the h actions from now on, and the current proprioception.
Offsets outside the episode are clamped and flagged, exactly as lerobot's ``delta_timestamps`` do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.data.lerobot import LeRobotMeta, _FrameStore
from vidman.data.windows import window_indices


def camera_key(meta: LeRobotMeta, cam: str) -> str:
    """Feature key of a camera: a full key, or a short name ("corner" -> "observation.images.corner",
    "image" -> "observation.image"); see ``LeRobotMeta.camera_key``."""
    return meta.camera_key(cam)


class WindowDataset(torch.utils.data.Dataset):
    """Samples {"frames", "frames_is_pad", "wrist", "state", "action", "action_is_pad", indices}.

    frames: {cam: uint8 (m+n, 3, H, W)}; wrist: {cam: uint8 (3, H, W)} at the current frame;
    state float32 (D,); action float32 (h, A). Video containers are opened lazily in each worker.
    """

    def __init__(self, root: str | Path | LeRobotMeta, window: WindowConfig, episodes: list[int] | None = None,
                 tolerance_s: float = 1e-4):
        self.meta = root if isinstance(root, LeRobotMeta) else LeRobotMeta.load(root)
        self.window = window
        for key in (window.state_key, window.action_key):
            self.meta.check_key(key)
        self.cam_keys = {c: camera_key(self.meta, c) for c in window.cameras}
        self.wrist_keys = {c: camera_key(self.meta, c) for c in window.wrist_cameras}
        self.store = _FrameStore(self.meta, episodes, tolerance_s)
        self.frame_offsets = np.asarray(window.frame_offsets, dtype=np.int64)
        self.action_offsets = np.asarray(window.action_offsets, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.store)

    def image_size(self, cam: str) -> tuple[int, int]:
        key = self.cam_keys.get(cam) or self.wrist_keys[cam]
        return self.meta.image_size(key)

    def __getitem__(self, pos: int) -> dict:
        if not 0 <= pos < len(self):
            raise IndexError(f"index {pos} out of range for {len(self)} windows")
        st = self.store
        cur, lo, hi = np.array([pos]), st.pos_from[pos : pos + 1], st.pos_to[pos : pos + 1]
        f_idx, f_pad = window_indices(cur, lo, hi, self.frame_offsets)  # (1, m+n)
        a_idx, a_pad = window_indices(cur, lo, hi, self.action_offsets)  # (1, h)
        frames = {c: _chw(st.frames(k, f_idx[0])) for c, k in self.cam_keys.items()}  # (m+n, 3, H, W)
        wrist = {c: _chw(st.frames(k, cur))[0] for c, k in self.wrist_keys.items()}  # (3, H, W)
        cols = st.columns
        return {
            "frames": frames,
            "frames_is_pad": torch.from_numpy(f_pad[0]),
            "wrist": wrist,
            "state": torch.from_numpy(np.asarray(cols[self.window.state_key][pos], dtype=np.float32)),
            "action": torch.from_numpy(np.asarray(cols[self.window.action_key][a_idx[0]], dtype=np.float32)),
            "action_is_pad": torch.from_numpy(a_pad[0]),
            "task_index": torch.tensor(int(cols["task_index"][pos]), dtype=torch.int64),
            "episode_index": torch.tensor(int(cols["episode_index"][pos]), dtype=torch.int64),
            "index": torch.tensor(int(cols["index"][pos]), dtype=torch.int64),
        }


def _chw(frames: np.ndarray) -> torch.Tensor:
    """uint8 (K, H, W, 3) -> uint8 (K, 3, H, W)."""
    return torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))


__all__ = ["WindowDataset", "camera_key"]
