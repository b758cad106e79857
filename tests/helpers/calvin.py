"""A synthetic CALVIN split in the real layout (vidman/data/calvin.py's docstring), tiny."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# frames 0..39 in one play segment: two annotated windows (3..12, 20..31) and unannotated stretches between
SEGMENTS = [(0, 39)]
WINDOWS = [(3, 12, "pull the handle to open the drawer", "open_drawer"),
           (20, 31, "go push the red block right", "push_red_block_right")]
UNANNOTATED = list(range(0, 3)) + list(range(13, 20)) + list(range(32, 40))


def frame(i: int) -> dict[str, np.ndarray]:
    """Frame i's npz content: every key of a real CALVIN frame, values that tell frames apart."""
    rng = np.random.default_rng(i)
    yy, xx = np.mgrid[0:200, 0:200]
    static = np.stack([(xx + 5 * i) % 256, (yy + 3 * i) % 256, np.full_like(xx, (40 + 9 * i) % 256)], -1).astype(np.uint8)
    gy, gx = np.mgrid[0:84, 0:84]
    gripper = np.stack([(gy * 2 + 7 * i) % 256, np.full_like(gx, (200 - 4 * i) % 256), (gx * 3) % 256], -1).astype(np.uint8)
    return {
        "rgb_static": static, "rgb_gripper": gripper,
        "rgb_tactile": np.zeros((160, 120, 6), np.uint8),
        "depth_static": np.full((200, 200), i, np.float32), "depth_gripper": np.full((84, 84), i, np.float32),
        "depth_tactile": np.zeros((160, 120, 2), np.float32),
        "robot_obs": rng.normal(size=15), "scene_obs": rng.normal(size=24),  # float64, as CALVIN stores them
        "actions": rng.normal(size=7),
        "rel_actions": np.r_[rng.uniform(-1, 1, 6), rng.choice([-1.0, 1.0])],
    }


def write_calvin_split(root: Path, segments=SEGMENTS, windows=WINDOWS) -> Path:
    """``root`` as a CALVIN split folder: episode_XXXXXXX.npz per frame, ep_start_end_ids.npy,
    lang_annotations/auto_lang_ann.npy (np.save of the pickled dict, numpy ints in indx as CALVIN's)."""
    root.mkdir(parents=True, exist_ok=True)
    for first, last in segments:
        for i in range(first, last + 1):
            np.savez_compressed(root / f"episode_{i:07d}.npz", **frame(i))
    np.save(root / "ep_start_end_ids.npy", np.asarray(segments, dtype=np.int64))
    (root / "lang_annotations").mkdir(exist_ok=True)
    ann = {
        "language": {"ann": [w[2] for w in windows], "task": [w[3] for w in windows],
                     "emb": np.zeros((len(windows), 1, 384), np.float32)},
        "info": {"episodes": [], "indx": [(np.int64(w[0]), np.int64(w[1])) for w in windows]},
    }
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    return root
