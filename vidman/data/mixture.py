"""Weighted mixtures of window datasets (Octo's Open X-Embodiment "magic soup" recipe).

Each dataset keeps its own statistics: actions and proprioception are normalised with that dataset's
Normalizer (mean/std, Octo), except the gripper dimension, which is standardised instead to
+1 = open, 0 = closed (VidMan). Cameras a dataset lacks are zero-filled and flagged in
``frames_is_missing`` so batches collate; vectors shorter than the widest dataset are zero-padded and
flagged in ``action_dim_is_pad`` / ``state_dim_is_pad``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vidman.data.normalize import Normalizer

# Octo's OXE_MAGIC_SOUP sampling weights (25 datasets), as listed in docs/METHOD.md section 6. Octo's own
# names carry suffixes such as "_converted_externally_to_rlds" (e.g. "stanford_hydra_dataset_...").
OXE_MAGIC_SOUP: dict[str, float] = {
    "fractal20220817_data": 0.54087, "kuka": 0.83410, "bridge": 1.0, "taco_play": 2.0, "jaco_play": 1.0,
    "berkeley_cable_routing": 1.0, "roboturk": 2.0, "nyu_door_opening_surprising_effectiveness": 1.0,
    "viola": 2.0, "berkeley_autolab_ur5": 2.0, "toto": 1.0, "language_table": 0.1, "stanford_hydra": 2.0,
    "austin_buds": 1.0, "nyu_franka_play": 3.0, "furniture_bench": 0.1, "ucsd_kitchen": 2.0,
    "austin_sailor": 1.0, "austin_sirius": 1.0, "bc_z": 0.2, "dlr_edan_shared_control": 1.0,
    "iamlab_cmu_pickup_insert": 1.0, "utaustin_mutex": 1.0, "berkeley_fanuc_manipulation": 2.0,
    "cmu_stretch": 1.0,
}


@dataclass
class GripperSpec:
    """Where a dataset's gripper command lives in its action vector and what its open/closed values are."""

    index: int  # action dimension holding the gripper command
    open: float  # raw value meaning fully open (maps to +1)
    closed: float  # raw value meaning fully closed (maps to 0)

    def __post_init__(self) -> None:
        if self.open == self.closed:
            raise ValueError(f"gripper open and closed values must differ, both are {self.open}")

    def standardise(self, g: torch.Tensor) -> torch.Tensor:
        """Raw gripper values -> [0, 1] with 1 = open, 0 = closed (clipped)."""
        return ((g - self.closed) / (self.open - self.closed)).clamp(0.0, 1.0)


class MixtureDataset(torch.utils.data.Dataset):
    """Concatenation of window datasets with per-dataset sampling weights and harmonised items.

    datasets: [(WindowDataset-like, weight)]; a WindowDataset-like has ``__len__``, ``__getitem__``
    returning WindowDataset items, ``.window`` and ``image_size(cam)``.
    normalizers: one per dataset (None = identity); should cover the state and action keys.
    grippers: one per dataset: {"index", "open", "closed"} or None (no gripper dimension).
    balance_by_size: Octo's ``balance_weights``: dataset probability proportional to weight * size
    (True) or to weight alone (False).
    """

    def __init__(self, datasets: list[tuple], normalizers: list[Normalizer | None] | None = None,
                 grippers: list[dict | None] | None = None, balance_by_size: bool = True):
        if not datasets:
            raise ValueError("MixtureDataset needs at least one (dataset, weight) pair")
        self.datasets = [d for d, _ in datasets]
        self.weights = np.array([float(w) for _, w in datasets])
        if np.any(self.weights < 0) or self.weights.sum() <= 0:
            raise ValueError(f"mixture weights must be >= 0 with a positive sum, got {self.weights.tolist()}")
        n = len(self.datasets)
        self.normalizers = list(normalizers) if normalizers is not None else [None] * n
        specs = list(grippers) if grippers is not None else [None] * n
        if len(self.normalizers) != n or len(specs) != n:
            raise ValueError(f"need one normalizer and one gripper spec per dataset ({n}), got "
                             f"{len(self.normalizers)} and {len(specs)}")
        self.grippers = [GripperSpec(**g) if isinstance(g, dict) else g for g in specs]
        self.sizes = np.array([len(d) for d in self.datasets], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.balance_by_size = balance_by_size
        w = self.weights * (self.sizes if balance_by_size else 1)
        self.probabilities = w / w.sum()  # chance that a sample comes from each dataset

        windows = [d.window for d in self.datasets]
        t = {w.num_frames for w in windows}
        h = {w.chunk for w in windows}
        if len(t) > 1 or len(h) > 1:
            raise ValueError(f"datasets disagree on frames per sample {sorted(t)} or chunk {sorted(h)}")
        self.cameras = list(dict.fromkeys(c for w in windows for c in w.cameras))
        self.wrist_cameras = list(dict.fromkeys(c for w in windows for c in w.wrist_cameras))
        sizes = {}
        for d in self.datasets:
            for c in (*d.window.cameras, *d.window.wrist_cameras):
                sizes.setdefault(c, set()).add(tuple(d.image_size(c)))
        bad = {c: s for c, s in sizes.items() if len(s) > 1}
        if bad:
            raise ValueError(f"camera image sizes differ across datasets: {bad}")
        self.image_sizes = {c: next(iter(s)) for c, s in sizes.items()}
        self.num_frames, self.chunk = t.pop(), h.pop()
        first = [d[0] for d in self.datasets]
        self.action_dims = [int(x["action"].shape[-1]) for x in first]
        self.state_dims = [int(x["state"].shape[-1]) for x in first]
        self.action_dim, self.state_dim = max(self.action_dims), max(self.state_dims)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Global item index -> (dataset index, index inside that dataset)."""
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for mixture of {len(self)} items")
        d = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return d, int(i - self.offsets[d])

    def item_weights(self) -> torch.Tensor:
        """Per-item sampling weight so that dataset d is drawn with ``probabilities[d]``."""
        per = self.probabilities / np.maximum(self.sizes, 1)
        return torch.from_numpy(np.repeat(per, self.sizes)).double()

    def sampler(self, num_samples: int, generator: torch.Generator | None = None
                ) -> torch.utils.data.WeightedRandomSampler:
        return torch.utils.data.WeightedRandomSampler(self.item_weights(), num_samples, replacement=True,
                                                      generator=generator)

    def __getitem__(self, i: int) -> dict:
        d, j = self.locate(i)
        ds = self.datasets[d]
        item = dict(ds[j])
        window = ds.window
        state, action = item["state"].float(), item["action"].float()
        norm, grip = self.normalizers[d], self.grippers[d]
        if norm is not None:
            raw_action = action
            state = torch.as_tensor(norm.normalize(window.state_key, state), dtype=torch.float32)
            action = torch.as_tensor(norm.normalize(window.action_key, action), dtype=torch.float32)
            if grip is not None:
                action[..., grip.index] = raw_action[..., grip.index]  # the gripper is standardised, not normalised
        if grip is not None:
            action = action.clone()
            action[..., grip.index] = grip.standardise(action[..., grip.index])
        item["state"], item["state_dim_is_pad"] = _pad_last(state, self.state_dim)
        item["action"], item["action_dim_is_pad"] = _pad_last(action, self.action_dim)
        item["frames"], item["frames_is_missing"] = self._fill(item["frames"], self.cameras, self.num_frames)
        item["wrist"], item["wrist_is_missing"] = self._fill(item.get("wrist", {}), self.wrist_cameras, None)
        item["dataset_index"] = torch.tensor(d, dtype=torch.int64)
        return item

    def _fill(self, frames: dict, cams: list[str], t: int | None) -> tuple[dict, dict]:
        out, missing = {}, {}
        for c in cams:
            if c in frames:
                out[c], missing[c] = frames[c], torch.tensor(False)
            else:
                h, w = self.image_sizes[c]
                shape = (3, h, w) if t is None else (t, 3, h, w)
                out[c], missing[c] = torch.zeros(shape, dtype=torch.uint8), torch.tensor(True)
        return out, missing


def _pad_last(x: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-pad the last dim to n; mask (n,) True on padded dims."""
    d = x.shape[-1]
    pad = torch.zeros(n, dtype=torch.bool)
    pad[d:] = True
    if d == n:
        return x, pad
    return torch.nn.functional.pad(x, (0, n - d)), pad


__all__ = ["MixtureDataset", "GripperSpec", "OXE_MAGIC_SOUP"]
