"""Per-feature normalisation, one object saved beside the weights; a missing statistic fails loudly.

Modes: "mean_std" -> (x - mean) / (std + 1e-8) (Octo); "min_max" -> [-1, 1]; "identity".
Works on numpy arrays and torch tensors with any leading dims (stats broadcast over the last dims).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from vidman.data.latents import EncodedData

STATE_KEY, ACTION_KEY = "observation.state", "action"  # the feature keys normalised for training
EPS = 1e-8
MODES = {"mean_std": ("mean", "std"), "min_max": ("min", "max"), "identity": ()}


class Normalizer:
    """normalize(key, x) / unnormalize(key, x) with stats {key: {"mean", "std", "min", "max", ...}}."""

    def __init__(self, stats: dict[str, dict[str, np.ndarray]], modes: dict[str, str]):
        self.modes = dict(modes)
        self.stats: dict[str, dict[str, np.ndarray]] = {}
        for key, mode in self.modes.items():
            if mode not in MODES:
                raise ValueError(f"normalisation mode for {key!r} must be one of {sorted(MODES)}, got {mode!r}")
            need = MODES[mode]
            if need and key not in stats:
                raise KeyError(f"no statistics for {key!r} (mode {mode!r}); stats hold {sorted(stats)}")
            missing = [s for s in need if s not in stats.get(key, {})]
            if missing:
                raise KeyError(f"statistics for {key!r} lack {missing} needed by mode {mode!r}")
            self.stats[key] = {s: np.asarray(stats[key][s], dtype=np.float32) for s in need}

    @classmethod
    def from_meta(cls, meta: Any, keys: list[str], modes: dict[str, str] | str = "mean_std") -> Normalizer:
        """From a LeRobotMeta's dataset stats; ``modes`` a mode per key or one mode for all keys."""
        modes = {k: modes for k in keys} if isinstance(modes, str) else {k: modes[k] for k in keys}
        return cls(meta.stats, modes)

    def _mode(self, key: str) -> str:
        if key not in self.modes:
            raise KeyError(f"Normalizer has no entry for {key!r}; it normalises {sorted(self.modes)}")
        return self.modes[key]

    def _stats_like(self, key: str, x: Any) -> list:
        mode = self._mode(key)
        out = []
        for name in MODES[mode]:
            s = self.stats[key][name]
            shape = tuple(x.shape)
            if s.ndim == 0 or shape[len(shape) - s.ndim:] != s.shape:
                raise ValueError(f"{key!r}: statistic {name!r} has shape {s.shape} but the data has shape "
                                 f"{shape} (last dims must match)")
            out.append(torch.as_tensor(s, dtype=x.dtype if x.is_floating_point() else torch.float32,
                                       device=x.device) if isinstance(x, torch.Tensor) else s)
        return out

    def normalize(self, key: str, x: Any) -> Any:
        mode = self._mode(key)
        if mode == "identity":
            return x
        a, b = self._stats_like(key, x)
        if mode == "mean_std":
            return (x - a) / (b + EPS)
        return 2 * (x - a) / (b - a + EPS) - 1

    def unnormalize(self, key: str, x: Any) -> Any:
        mode = self._mode(key)
        if mode == "identity":
            return x
        a, b = self._stats_like(key, x)
        if mode == "mean_std":
            return x * (b + EPS) + a
        return (x + 1) / 2 * (b - a + EPS) + a

    def bounds(self, key: str, multiple: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Values whose normalised magnitude is at most ``multiple``: mean +- multiple * std
        ("mean_std"), or the training range widened ``multiple`` times about its centre ("min_max");
        None for "identity" (no statistics to compare with)."""
        mode = self._mode(key)
        if mode == "identity":
            return None
        a, b = (self.stats[key][s].astype(np.float64) for s in MODES[mode])
        centre, half = (a, b + EPS) if mode == "mean_std" else ((a + b) / 2, (b - a + EPS) / 2)
        return centre - multiple * half, centre + multiple * half

    def state_dict(self) -> dict[str, np.ndarray]:
        return {f"{k}/{s}": v for k, st in self.stats.items() for s, v in st.items()}

    def save(self, path: str | Path) -> None:
        from safetensors.numpy import save_file

        tensors = {k: np.ascontiguousarray(v) for k, v in self.state_dict().items()}
        save_file(tensors, str(path), metadata={"modes": json.dumps(self.modes)})

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"normalizer file not found: {path}")
        from safetensors import SafetensorError

        try:
            with safe_open(str(path), framework="numpy") as f:
                meta = f.metadata() or {}
                stats: dict[str, dict[str, np.ndarray]] = {}
                for name in f.keys():
                    key, stat = name.rsplit("/", 1)
                    stats.setdefault(key, {})[stat] = f.get_tensor(name)
        except (SafetensorError, OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable safetensors file (truncated or corrupt?): {e}") from None
        if "modes" not in meta:
            raise ValueError(f"{path} is not a vidman Normalizer (no 'modes' metadata)")
        return cls(stats, json.loads(meta["modes"]))

    def __repr__(self) -> str:
        return f"Normalizer({self.modes})"


def require_finite(name: str, x: Any, why: str = "") -> Any:
    """``x`` (numpy or torch), or ValueError naming ``name`` and the indices of its NaN/inf values."""
    bad = ~(torch.isfinite(x).cpu().numpy() if isinstance(x, torch.Tensor) else np.isfinite(x))
    if bad.any():
        where = np.argwhere(bad).tolist()
        raise ValueError(f"{name}: non-finite values (NaN/inf) at {where[:8]}{' ...' if len(where) > 8 else ''}"
                         + (f"; {why}" if why else ""))
    return x


__all__ = ["Normalizer", "MODES", "require_finite"]


def action_stats(data: EncodedData, frames: np.ndarray) -> dict:
    """Normalisation statistics of actions and proprioception over the given frames."""
    out = {}
    for key, x in ((ACTION_KEY, data.action), (STATE_KEY, data.state if data.has_state else None)):
        if x is None:
            continue
        v = x[torch.as_tensor(frames)].numpy().astype(np.float64)
        out[key] = {"mean": v.mean(0), "std": v.std(0), "min": v.min(0), "max": v.max(0), "count": np.array([len(v)])}
    return out


def norm_key(key: str, dataset: int) -> str:
    """Normalizer key of one dataset's statistics in a per-dataset mixture: dataset 0 (the first
    ``--data``, whose action space a deployed policy acts in) keeps the plain key, others ``key@k``."""
    return key if dataset == 0 else f"{key}@{dataset}"


def per_dataset_stats(data: EncodedData, frames: np.ndarray, grippers: list[dict | None] | None = None) -> dict:
    """``action_stats`` of each dataset's own training frames, under ``norm_key`` names.

    ``grippers`` (one per dataset, or None: {"index", "open", "closed"}, a mixture file's gripper
    convention) set that action dimension's min/max statistics to (closed, open), so min-max
    normalisation maps every dataset's open gripper to +1 and closed to -1, and the deployed policy's
    unnormalisation gives the first dataset's own values back."""
    owner = data.dataset[frames]
    if not (owner == 0).any():
        raise ValueError(f"the first dataset ({data.roots[0]}) has no training frames; it sets the deployed action space")
    out = {}
    for k in np.unique(owner):
        stats = action_stats(data, frames[owner == k])
        spec = (grippers or [None] * len(data.roots))[int(k)]
        if spec:
            i, width = int(spec["index"]), stats[ACTION_KEY]["min"].shape[0]
            if not -width <= i < width or float(spec["open"]) == float(spec["closed"]):
                raise ValueError(f"{data.roots[k]}: gripper {spec} needs an action index in [0, {width}) and "
                                 "different open and closed values")
            stats[ACTION_KEY]["min"][i], stats[ACTION_KEY]["max"][i] = float(spec["closed"]), float(spec["open"])
        out |= {norm_key(key, int(k)): st for key, st in stats.items()}
    return out


def normalize_by_dataset(normalizer: Normalizer, key: str, x: torch.Tensor, owner: np.ndarray,
                         inverse: bool = False) -> torch.Tensor:
    """(Un)normalise each row of ``x`` with its dataset's statistics when the Normalizer holds
    per-dataset ones (``key@k``), else with the shared ``key``."""
    fn = normalizer.unnormalize if inverse else normalizer.normalize
    if not any(k.startswith(key + "@") for k in normalizer.modes):
        return fn(key, x)
    out = torch.empty_like(x)
    for k in np.unique(owner):
        m = torch.from_numpy(np.asarray(owner) == k)
        out[m] = fn(norm_key(key, int(k)), x[m])
    return out
