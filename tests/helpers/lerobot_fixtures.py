"""Builder of the tiny test dataset (``from tests.helpers.lerobot_fixtures import write_tiny_dataset``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vidman.data.lerobot import LeRobotWriter

TINY_LENGTHS = (20, 17, 23)  # three short episodes; odd lengths exercise edge clamping
TINY_FPS = 10
TINY_SIZE = 32
TINY_TASKS = ("pick up the block", "open the drawer", "pick up the block")


def tiny_frames(ep: int, t: int, size: int = TINY_SIZE, cam: int = 0) -> np.ndarray:
    """Frames whose mean brightness encodes (episode, frame): easy to check after lossy coding."""
    level = (40 + 60 * ep + 6 * np.arange(t) + 17 * cam) % 250
    img = np.zeros((t, size, size, 3), np.uint8)
    img[:] = level[:, None, None, None].astype(np.uint8)
    img[:, : size // 4, : size // 4, 0] = 255 - cam * 100  # a fixed corner patch per camera
    return img


def tiny_episode(ep: int, t: int, size: int = TINY_SIZE) -> dict[str, np.ndarray]:
    """state[i] = (ep, i, 0.5, 1.0); action[i] = (ep, i, -i/100, gripper in {-1, 1})."""
    i = np.arange(t, dtype=np.float32)
    state = np.stack([np.full(t, ep, np.float32), i, np.full(t, 0.5, np.float32), np.ones(t, np.float32)], 1)
    grip = np.where(np.arange(t) % 2 == 0, 1.0, -1.0).astype(np.float32)
    action = np.stack([np.full(t, ep, np.float32), i, -i / 100, grip], 1)
    return {
        "observation.images.corner": tiny_frames(ep, t, size, 0),
        "observation.images.gripperPOV": tiny_frames(ep, t, size, 1),
        "observation.state": state,
        "action": action,
    }


TINY_FEATURES = {
    "observation.images.corner": {"dtype": "video", "shape": [TINY_SIZE, TINY_SIZE, 3]},
    "observation.images.gripperPOV": {"dtype": "video", "shape": [TINY_SIZE, TINY_SIZE, 3]},
    "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "gripper"]},
    "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
}


def write_tiny_dataset(root: Path, codec: str = "h264", lengths=TINY_LENGTHS) -> Path:
    w = LeRobotWriter(root, fps=TINY_FPS, features=TINY_FEATURES, robot_type="sawyer", codec=codec)
    for ep, t in enumerate(lengths):
        w.add_episode(tiny_episode(ep, t), TINY_TASKS[ep % len(TINY_TASKS)])
    w.finalize()
    return root
