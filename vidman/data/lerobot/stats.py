"""Feature statistics with lerobot's ``compute_stats`` semantics, and their aggregation over episodes.
"""

from __future__ import annotations

import numpy as np

from vidman.data.lerobot.layout import QUANTILES


def _feature_stats(x: np.ndarray, visual: bool) -> dict[str, np.ndarray]:
    if visual:  # (T, H, W, 3) uint8 -> per channel (3, 1, 1) in [0, 1]
        step = max(1, int(max(x.shape[1:3]) // 150)) if max(x.shape[1:3]) >= 300 else 1
        sample = x[_sample_indices(len(x)), ::step, ::step].astype(np.float32) / 255.0
        flat = sample.reshape(-1, 3)
        shape = (3, 1, 1)
    else:
        flat = x.reshape(len(x), -1).astype(np.float64)
        shape = x.shape[1:] if x.ndim > 1 else (1,)
    st = {
        "min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0),
        **{name: np.quantile(flat, q, axis=0) for name, q in QUANTILES.items()},
    }
    st = {k: np.asarray(v, dtype=np.float64).reshape(shape) for k, v in st.items()}
    st["count"] = np.array([len(x)], dtype=np.int64)
    return st


def _sample_indices(n: int) -> np.ndarray:
    """lerobot's estimate_num_samples: all frames up to 100, then n**0.75 capped at 10k."""
    k = n if n < 100 else max(100, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Merge per-episode stats: count-weighted mean, pooled variance, global min/max, weighted quantiles."""
    keys = dict.fromkeys(k for s in stats_list for k in s)  # first-seen order: a set's would follow the hash seed
    out = {}
    for key in keys:
        parts = [s[key] for s in stats_list if key in s]
        counts = np.stack([p["count"] for p in parts]).astype(np.float64)  # (E, 1)
        means = np.stack([p["mean"] for p in parts])
        w = counts.reshape(-1, *([1] * (means.ndim - 1)))
        total = counts.sum()
        mean = (means * w).sum(0) / total
        var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(0) / total
        agg = {"min": np.min(np.stack([p["min"] for p in parts]), 0),
               "max": np.max(np.stack([p["max"] for p in parts]), 0), "mean": mean, "std": np.sqrt(var),
               "count": np.array([int(total)], dtype=np.int64)}
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([p[q] for p in parts]) * w).sum(0) / total
        out[key] = agg
    return out


def _stats_json(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}
