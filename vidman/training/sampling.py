"""Which samples each optimizer step trains on: a pure function of (seed, step, shard), so a resumed
run draws exactly the batches (and noise) the uninterrupted one would have, and 2 processes see the
samples 1 process with twice the micro-batches sees (``training.trainer``)."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from vidman.errors import InvalidInput


class BatchSource(Protocol):
    """In-memory data: ``len`` sampleable positions and a vectorised gather.

    A source may also have ``sample_weights``: (len,) relative sampling weights of its positions
    (a weighted mixture: ``data.windows.WindowSource(weights=...)``); without it positions are uniform."""

    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray) -> dict: ...


def step_indices(n: int, batch_size: int, seed: int, step: int, micro: int = 0, rank: int = 0,
                 processes: int = 1, grad_accum: int = 1, weights: np.ndarray | None = None) -> np.ndarray:
    """Sample positions of one process's micro-batch, a pure function of the arguments.

    A step's global batch (``batch_size`` positions in [0, n), drawn with replacement) is one draw
    keyed by (seed, step) whatever the number of processes and micro-batches. It is cut into
    ``processes * grad_accum`` equal shards; micro-batch ``micro`` of process ``rank`` is shard
    ``micro * processes + rank`` (``shard_of``). So the shards of a step are disjoint slices that
    together are the global batch, and 2 processes see exactly the samples that 1 process with twice
    the micro-batches sees (and, with ``_step_seed`` keyed by the shard, the same noise).
    ``weights`` (n,) probabilities: the global batch is a weighted draw, cut into the same shards."""
    shards = processes * grad_accum
    if batch_size % shards:
        raise InvalidInput(f"batch_size {batch_size} (the global batch) does not split into {processes} processes x "
                         f"{grad_accum} micro-batches; pick a multiple of {shards}")
    rng = np.random.default_rng([seed, step, 0, 0])
    everything = rng.integers(0, n, size=batch_size) if weights is None else rng.choice(n, size=batch_size, p=weights)
    size, k = batch_size // shards, shard_of(micro, rank, processes)
    return everything[k * size:(k + 1) * size]


def shard_of(micro: int, rank: int, processes: int) -> int:
    """Which shard of a step's global batch micro-batch ``micro`` of process ``rank`` trains on."""
    return micro * processes + rank


def _step_seed(seed: int, step: int, shard: int) -> int:
    return int(np.random.default_rng([seed, step, shard, 0, 7]).integers(0, 2**62))


def sample_weights_of(data) -> np.ndarray | None:
    """``data.sample_weights`` as probabilities over its positions, or None (uniform)."""
    w = getattr(data, "sample_weights", None)
    if w is None:
        return None
    w = np.asarray(w.detach().cpu().numpy() if torch.is_tensor(w) else w, dtype=np.float64)
    if w.shape != (len(data),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"sample_weights must be {len(data)} finite non-negative weights, not all zero "
                         f"(got shape {w.shape})")
    return w / w.sum()
