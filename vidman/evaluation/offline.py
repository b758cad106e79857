"""Offline action metrics: Octo's xyz / angle accuracy and normalised-action MSE (VidMan Table 2).

Definitions (docs/METHOD.md section 5, Octo's evaluation code), with a = ground truth and p = the first
action of the predicted chunk, both un-normalised, xyz = dims 0..2:

- ``angle = arccos(clip(<a/(|a|+1e-6), p/(|p|+1e-6)>, -1, 1))`` on the xyz vectors;
- angle accuracy: ``angle < 0.5`` (strict);
- xyz accuracy: angle accuracy and ``|a| > 0.5 |p|`` and ``|p| > 0.5 |a|`` (strict);
- both averaged only over *moving* steps, ``|a_xyz| > 0.01``;
- MSE: sum over all action dims of the squared error of the *normalised* actions, mean over steps,
  no mask;
- averages run over all timesteps of all trajectories concatenated (masked mean).

Project choices where the paper is silent (stated here so results can be compared):

- "Euler angle accuracy" = the same direction test (``angle < 0.5``) applied to the rotation
  delta dims (default 3..5), averaged over *rotating* steps (``|a_rot| > eps``), because the
  direction of a zero rotation is undefined. It is NaN when the action has no rotation dims
  (Meta-World's 4-d actions).
- Gripper accuracy = agreement of the binarised gripper command, ``(a_g > thr) == (p_g > thr)``,
  over all steps. ``thr = 0.5`` for VidMan's standardised gripper (+1 open / 0 closed);
  ``thr = 0`` for Meta-World's gripper command in [-1, 1].

Per-step functions return boolean arrays (N,); :func:`masked_mean` and :func:`offline_metrics`
aggregate them. An empty mask gives NaN, never an error.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vidman.errors import InvalidInput
from vidman.io import atomic_file, atomic_write_text

EPS_NORM = 1e-6  # Octo's denominator guard for zero-length vectors
ANGLE_THRESHOLD = 0.5  # radians; Octo's direction tolerance
MOVING_EPS = 0.01  # |a_xyz| above this counts as a moving step (Octo)
GRIPPER_THRESHOLD_STANDARD = 0.5  # VidMan/OXE standardised gripper: +1 open, 0 closed
GRIPPER_THRESHOLD_METAWORLD = 0.0  # Meta-World gripper command in [-1, 1]


def _as_2d(x: Any, name: str) -> np.ndarray:
    """(N, A) float64 array from an array-like or a list of (T_i, A) trajectories."""
    if isinstance(x, (list, tuple)) and len(x) > 0 and np.ndim(x[0]) == 2:
        x = np.concatenate([np.asarray(t, dtype=np.float64) for t in x], axis=0)
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (N, A) or a list of (T, A) trajectories, got shape {arr.shape}")
    return arr


def _check_pair(a: np.ndarray, p: np.ndarray, min_dim: int, what: str) -> None:
    if a.shape != p.shape:
        raise ValueError(f"{what}: ground truth shape {a.shape} != prediction shape {p.shape}")
    if a.shape[-1] < min_dim:  # the dataset's action space: the user's input
        raise InvalidInput(f"{what}: actions need at least {min_dim} dims, got {a.shape[-1]}")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / (np.linalg.norm(v, axis=-1, keepdims=True) + EPS_NORM)


def xyz_angle(a_xyz: np.ndarray, p_xyz: np.ndarray) -> np.ndarray:
    """Angle (N,) in radians between ground-truth and predicted vectors (N, D), Octo's formula."""
    a_xyz, p_xyz = np.asarray(a_xyz, np.float64), np.asarray(p_xyz, np.float64)
    if a_xyz.shape != p_xyz.shape:
        raise ValueError(f"xyz_angle: shapes differ: {a_xyz.shape} vs {p_xyz.shape}")
    cos = np.sum(_unit(a_xyz) * _unit(p_xyz), axis=-1)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def angle_accuracy(a: np.ndarray, p: np.ndarray, threshold: float = ANGLE_THRESHOLD) -> np.ndarray:
    """(N,) bool: the xyz direction is within ``threshold`` radians (strict ``<``)."""
    a, p = _as_2d(a, "a"), _as_2d(p, "p")
    _check_pair(a, p, 3, "angle_accuracy")
    return xyz_angle(a[:, :3], p[:, :3]) < threshold


def xyz_accuracy(a: np.ndarray, p: np.ndarray, threshold: float = ANGLE_THRESHOLD) -> np.ndarray:
    """(N,) bool: direction within ``threshold`` and each length more than half the other's."""
    a, p = _as_2d(a, "a"), _as_2d(p, "p")
    _check_pair(a, p, 3, "xyz_accuracy")
    na, np_ = np.linalg.norm(a[:, :3], axis=-1), np.linalg.norm(p[:, :3], axis=-1)
    return (xyz_angle(a[:, :3], p[:, :3]) < threshold) & (na > 0.5 * np_) & (np_ > 0.5 * na)


def moving_mask(a: np.ndarray, eps: float = MOVING_EPS) -> np.ndarray:
    """(N,) bool: steps whose ground-truth xyz delta is longer than ``eps`` (strict)."""
    a = _as_2d(a, "a")
    if a.shape[-1] < 3:
        raise InvalidInput(f"moving_mask: actions need at least 3 dims, got {a.shape[-1]}")
    return np.linalg.norm(a[:, :3], axis=-1) > eps


def _valid_rotation_dims(dims: Sequence[int] | None, action_dim: int) -> bool:
    return bool(dims) and all(-action_dim <= d < action_dim for d in dims)


def rotation_angle_accuracy(
    a: np.ndarray, p: np.ndarray, dims: Sequence[int] | None = (3, 4, 5), threshold: float = ANGLE_THRESHOLD
) -> np.ndarray | None:
    """"Euler angle accuracy": the xyz direction test applied to the rotation delta ``dims``.

    Returns (N,) bool ``angle(a[:, dims], p[:, dims]) < threshold``, or None when the action has no
    such dims (e.g. Meta-World's 4-d xyz + gripper actions) or ``dims`` is empty/None.
    Average it over :func:`rotating_mask` steps.
    """
    a, p = _as_2d(a, "a"), _as_2d(p, "p")
    _check_pair(a, p, 1, "rotation_angle_accuracy")
    if not _valid_rotation_dims(dims, a.shape[-1]):
        return None
    idx = list(dims)
    return xyz_angle(a[:, idx], p[:, idx]) < threshold


def rotating_mask(a: np.ndarray, dims: Sequence[int] | None = (3, 4, 5), eps: float = MOVING_EPS) -> np.ndarray | None:
    """(N,) bool: steps whose ground-truth rotation delta is longer than ``eps``; None without dims."""
    a = _as_2d(a, "a")
    if not _valid_rotation_dims(dims, a.shape[-1]):
        return None
    return np.linalg.norm(a[:, list(dims)], axis=-1) > eps


MSE_NORMALIZATION = "min-max to [-1, 1] over the training episodes' actions"  # one unit for every policy's MSE


def minmax_normalizer(train_actions: np.ndarray):
    """The offline tables' action normalisation, the same for every policy whatever it trained with
    (VidMan's head diffuses min-max actions, BC regresses mean/std ones): x -> [-1, 1] per dim over
    the training episodes' range; a constant dim maps to 0."""
    lo, hi = np.min(train_actions, axis=0), np.max(train_actions, axis=0)
    span = np.where(hi - lo > 1e-8, hi - lo, 1.0)
    return lambda x: (2.0 * (np.asarray(x, dtype=np.float64) - lo) / span - 1.0)


def action_mse(a_norm: np.ndarray, p_norm: np.ndarray) -> float:
    """Sum over dims of the squared error of normalised actions, mean over steps (no mask)."""
    a, p = _as_2d(a_norm, "a_norm"), _as_2d(p_norm, "p_norm")
    _check_pair(a, p, 1, "action_mse")
    if len(a) == 0:
        return float("nan")
    return float(np.mean(np.sum((a - p) ** 2, axis=-1)))


def gripper_accuracy(
    a: np.ndarray, p: np.ndarray, index: int = -1, threshold: float = GRIPPER_THRESHOLD_STANDARD
) -> np.ndarray:
    """(N,) bool: the binarised gripper commands agree, ``(a[:, index] > thr) == (p[:, index] > thr)``.

    Threshold convention: 0.5 for the standardised gripper (+1 open, 0 closed; VidMan/OXE),
    0.0 for Meta-World's gripper command in [-1, 1] (``GRIPPER_THRESHOLD_METAWORLD``).
    """
    a, p = _as_2d(a, "a"), _as_2d(p, "p")
    _check_pair(a, p, 1, "gripper_accuracy")
    if not -a.shape[-1] <= index < a.shape[-1]:
        raise ValueError(f"gripper_accuracy: gripper index {index} out of range for {a.shape[-1]}-d actions")
    return (a[:, index] > threshold) == (p[:, index] > threshold)


def masked_mean(values: np.ndarray | None, mask: np.ndarray | None = None) -> float:
    """Mean of ``values`` over ``mask``; NaN when values is None or nothing is selected."""
    if values is None:
        return float("nan")
    values = np.asarray(values, dtype=np.float64)
    if mask is not None:
        values = values[np.asarray(mask, dtype=bool)]
    return float(values.mean()) if values.size else float("nan")


def offline_metrics(
    gt: np.ndarray | Sequence[np.ndarray],
    pred: np.ndarray | Sequence[np.ndarray],
    gt_norm: np.ndarray | Sequence[np.ndarray] | None,
    pred_norm: np.ndarray | Sequence[np.ndarray] | None,
    rotation_dims: Sequence[int] | None = (3, 4, 5),
    gripper_index: int | None = -1,
    gripper_threshold: float = GRIPPER_THRESHOLD_STANDARD,
    moving_eps: float = MOVING_EPS,
) -> dict[str, float]:
    """All offline metrics over the concatenation of every trajectory's steps.

    gt / pred: un-normalised actions, (N, A) or a list of (T_i, A) trajectories.
    gt_norm / pred_norm: the same actions normalised (for MSE); None gives ``mse = NaN``.
    Accuracies are fractions in [0, 1]; ``xyz_angle_avg`` is the mean of xyz and angle accuracy
    (the number VidMan's Table 2 reports, there in %). NaN marks a metric with no steps to average.
    """
    a, p = _as_2d(gt, "gt"), _as_2d(pred, "pred")
    _check_pair(a, p, 3, "offline_metrics")
    moving = moving_mask(a, moving_eps)
    xyz = masked_mean(xyz_accuracy(a, p), moving)
    ang = masked_mean(angle_accuracy(a, p), moving)
    rot_mask = rotating_mask(a, rotation_dims, moving_eps)
    rot = masked_mean(rotation_angle_accuracy(a, p, rotation_dims), rot_mask)
    if gt_norm is None or pred_norm is None:
        mse = float("nan")
    else:
        an, pn = _as_2d(gt_norm, "gt_norm"), _as_2d(pred_norm, "pred_norm")
        if an.shape != a.shape:
            raise ValueError(f"offline_metrics: gt_norm shape {an.shape} != gt shape {a.shape}")
        mse = action_mse(an, pn)
    grip = float("nan") if gripper_index is None else masked_mean(gripper_accuracy(a, p, gripper_index, gripper_threshold))
    return {
        "xyz_accuracy": xyz,
        "angle_accuracy": ang,
        "xyz_angle_avg": (xyz + ang) / 2,
        "rotation_accuracy": rot,
        "gripper_accuracy": grip,
        "mse": mse,
        "num_steps": int(len(a)),
        "num_moving": int(moving.sum()),
        "num_rotating": 0 if rot_mask is None else int(rot_mask.sum()),
    }


def save_offline(path: str | Path, metrics: dict, gt: np.ndarray | None = None, pred: np.ndarray | None = None,
                 dim_names: Sequence[str] | None = None) -> Path:
    """Write ``offline.json`` (NaN -> null) and, given arrays, ``offline_episode.npz`` beside it (each atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in metrics.items()}
    atomic_write_text(path, json.dumps(clean, indent=2))
    if gt is not None and pred is not None:
        extra = {} if dim_names is None else {"dim_names": np.asarray(list(dim_names))}
        with atomic_file(path.parent / "offline_episode.npz") as tmp, open(tmp, "wb") as f:  # a file: savez adds no suffix
            np.savez(f, gt=np.asarray(gt), pred=np.asarray(pred), **extra)
    return path


__all__ = [
    "xyz_angle", "angle_accuracy", "xyz_accuracy", "moving_mask", "rotation_angle_accuracy", "rotating_mask",
    "action_mse", "gripper_accuracy", "masked_mean", "offline_metrics", "save_offline", "GRIPPER_THRESHOLD_STANDARD", "GRIPPER_THRESHOLD_METAWORLD",
]
