"""Human-readable summary of a LeRobot v3.0 dataset or a video index (``vidman dataset info ROOT``): what
to pass to ``--cameras``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vidman.data.lerobot import LeRobotMeta, camera_name
from vidman.data.video_folder import VideoFolder, is_video_index


def _fmt(v: np.ndarray) -> str:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


def dataset_info(root: str | Path) -> str:
    """Plain-text report: episodes, frames, fps, features (dtype/shape/codec), tasks, vector stats."""
    if is_video_index(root):
        return _index_info(VideoFolder.load(root))
    meta = LeRobotMeta.load(root)
    lengths = np.array([ep["length"] for ep in meta.episodes])
    lines = [
        f"dataset   {meta.root}",
        f"version   {meta.info['codebase_version']}   robot {meta.robot_type}",
        f"episodes  {meta.total_episodes}   frames {meta.total_frames}   fps {meta.fps}   "
        f"episode length min/mean/max {lengths.min()}/{lengths.mean():.1f}/{lengths.max()}",
        "",
        "features",
    ]
    width = max(len(k) for k in meta.features)
    for key, ft in meta.features.items():
        extra = ""
        if ft["dtype"] == "video":
            vi = ft.get("info", {})
            extra = f"codec {vi.get('video.codec', '?')} {vi.get('video.pix_fmt', '')}"
        lines.append(f"  {key:<{width}}  {ft['dtype']:<8} shape {tuple(ft['shape'])}  {extra}".rstrip())
    lines += ["", "cameras (--cameras / --wrist-cameras take the short name or the full key)"]
    for key in meta.camera_keys:
        h, w = meta.image_size(key)
        lines.append(f"  {camera_name(key):<16} {key}  {meta.features[key]['dtype']} {h}x{w}")
    if not meta.camera_keys:
        lines.append("  none")
    state = meta.features.get("observation.state")
    lines.append(f"proprio   observation.state {tuple(state['shape'])}" if state else
                 "proprio   none (no observation.state: stage 2 trains without proprioception)")
    lines += ["", f"tasks ({len(meta.tasks)})"]
    lines += [f"  {i:>4}  {t}" for i, t in enumerate(meta.tasks)]
    lines += ["", "stats (vector features)"]
    for key, ft in meta.features.items():
        st = meta.stats.get(key)
        if st is None or ft["dtype"] in ("video", "image") or list(ft["shape"]) == [1]:
            continue
        lines.append(f"  {key}")
        for name in ("mean", "std", "min", "max"):
            if name in st:
                lines.append(f"    {name:<4} {_fmt(st[name])}")
    return "\n".join(lines)


def _index_info(v: VideoFolder) -> str:
    lengths = np.array([ep["length"] for ep in v.episodes])
    sizes = sorted(set(v.sizes))
    lines = [
        f"video index {v.root}",
        f"episodes  {v.total_episodes} videos   frames {v.total_frames}   fps {v.fps:g}   "
        f"episode length min/mean/max {lengths.min()}/{lengths.mean():.1f}/{lengths.max()}",
        f"frames    {', '.join(f'{h}x{w}' for h, w in sizes)} (each resized to the model's square)",
        f"camera    {v.camera!r} (--cameras {v.camera})" if v.camera else
        "camera    none named: the videos stand for the one camera a run trains on (--cameras NAME)",
        "actions   none: stage 1 (vidman pretrain) and train-vae only",
        "", f"tasks ({len(v.tasks)})",
    ]
    lines += [f"  {i:>4}  {t}" for i, t in enumerate(v.tasks)]
    return "\n".join(lines)


__all__ = ["dataset_info"]
