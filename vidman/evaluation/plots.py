"""Figures for the report (matplotlib Agg, PNG): loss curves, per-dim actions, success bars, filmstrips.

Every function writes one PNG and returns its path; inputs are plain arrays / dicts / file paths.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 110  # enough for a 1280-px-wide page without huge embedded files


def read_metrics_jsonl(path: str | Path, key: str = "loss") -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of ``key`` from a metrics.jsonl; lines without it are skipped.

    A truncated last line (a run still writing) is ignored; any other malformed line raises
    ValueError naming the file and line number.
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    steps, values = [], []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}:{i + 1}: not a JSON object ({e})") from e
        if not isinstance(rec, dict):
            raise ValueError(f"{path}:{i + 1}: expected a JSON object, got {type(rec).__name__}")
        if key in rec and "step" in rec and rec[key] is not None:
            steps.append(float(rec["step"]))
            values.append(float(rec[key]))
    return np.asarray(steps), np.asarray(values)


def smooth(values: np.ndarray, weight: float = 0.9) -> np.ndarray:
    """TensorBoard-style debiased exponential moving average."""
    out, avg = np.empty(len(values)), 0.0
    for i, v in enumerate(values):
        avg = weight * avg + (1 - weight) * v
        out[i] = avg / (1 - weight ** (i + 1))
    return out


def _finish(fig: plt.Figure, out_png: str | Path) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def plot_loss_curves(metrics_jsonl_paths: Mapping[str, str | Path], out_png: str | Path, key: str = "loss",
                     weight: float = 0.9) -> Path:
    """Smoothed ``key`` vs step for each labelled metrics.jsonl (raw values faint), log y axis."""
    fig, ax = plt.subplots(figsize=(8, 4))
    all_positive, plotted = True, 0
    for i, (label, path) in enumerate(metrics_jsonl_paths.items()):
        steps, values = read_metrics_jsonl(path, key)
        if len(values) == 0:
            continue
        color = f"C{i}"
        ax.plot(steps, values, color=color, alpha=0.2, linewidth=0.8)
        ax.plot(steps, smooth(values, weight), color=color, linewidth=1.8, label=label)
        all_positive &= bool(np.all(values > 0))
        plotted += 1
    if plotted == 0:
        raise ValueError(f"no {key!r} values in any of {[str(p) for p in metrics_jsonl_paths.values()]}")
    ax.set_yscale("log" if all_positive else "symlog")
    ax.set_xlabel("step")
    ax.set_ylabel(f"{key} (EMA {weight})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _finish(fig, out_png)


def plot_action_dims(gt: np.ndarray, pred: np.ndarray, dim_names: Sequence[str] | None, out_png: str | Path) -> Path:
    """Predicted vs true action of each dimension over an episode, one subplot per dim."""
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise ValueError(f"plot_action_dims: gt {gt.shape} and pred {pred.shape} must both be (T, A)")
    a = gt.shape[1]
    names = list(dim_names) if dim_names is not None else [f"dim {i}" for i in range(a)]
    if len(names) != a:
        raise ValueError(f"plot_action_dims: {len(names)} dim_names for {a}-d actions")
    cols = min(a, 4)
    rows = -(-a // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), sharex=True, squeeze=False)
    t = np.arange(len(gt))
    for i, ax in enumerate(axes.flat):
        if i >= a:
            ax.axis("off")
            continue
        ax.plot(t, gt[:, i], color="C0", label="ground truth")
        ax.plot(t, pred[:, i], color="C3", linestyle="--", label="predicted")
        ax.set_title(names[i], fontsize=10)
        ax.grid(True, alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    return _finish(fig, out_png)


def plot_success_bars(per_task: Mapping[str, float], out_png: str | Path, label: str = "this run",
                      others: Mapping[str, Mapping[str, float]] | None = None) -> Path:
    """Success rate per task as bars (grouped with ``others`` runs, when given), sorted by task."""
    runs = {label: dict(per_task), **{k: dict(v) for k, v in (others or {}).items()}}
    tasks = sorted(set().union(*[r.keys() for r in runs.values()]))
    if not tasks:
        raise ValueError("plot_success_bars: no tasks to plot")
    width = 0.8 / len(runs)
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(tasks) * len(runs) + 2), 3.8))
    for j, (name, rates) in enumerate(runs.items()):
        ys = [rates.get(t, np.nan) for t in tasks]
        ax.bar(x + (j - (len(runs) - 1) / 2) * width, ys, width, label=name, color=f"C{j}")
    ax.set_xticks(x, tasks, rotation=60 if len(tasks) > 4 else 0, ha="right" if len(tasks) > 4 else "center", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.grid(True, axis="y", alpha=0.3)
    if len(runs) > 1:
        ax.legend(fontsize=8)
    return _finish(fig, out_png)


def filmstrip(frames: np.ndarray, out_png: str | Path, every: int = 1, max_frames: int = 12, gap: int = 2) -> Path:
    """Every ``every``-th frame (at most ``max_frames``) of uint8 (T, H, W, 3) frames side by side."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"filmstrip needs uint8 (T, H, W, 3) frames, got {frames.dtype} {frames.shape}")
    if every < 1 or len(frames) == 0:
        raise ValueError(f"filmstrip: every={every} must be >= 1 and frames non-empty (got {len(frames)})")
    picked = frames[::every][:max_frames]  # (K, H, W, 3)
    k, h, w, _ = picked.shape
    strip = np.full((h, k * w + (k - 1) * gap, 3), 255, np.uint8)
    for i, f in enumerate(picked):
        strip[:, i * (w + gap) : i * (w + gap) + w] = f
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(out, strip)
    return out


__all__ = ["read_metrics_jsonl", "smooth", "plot_loss_curves", "plot_action_dims", "plot_success_bars", "filmstrip"]


def plot_learning_curves(curves: Mapping[str, Sequence[Mapping]], out_png: str | Path) -> Path:
    """Success and offline xyz accuracy against optimizer steps and against training wall-clock.

    ``curves``: label -> points ``{"step", "seconds", "success" (mean, or None), "success_std",
    "xyz_accuracy", "xyz_accuracy_std", "seeds"}``, as ``vidman.pipelines.curves`` writes them."""
    ylabels = {"success": "closed-loop success (held-out configs)", "xyz_accuracy": "offline xyz accuracy (held-out demos)"}
    keys = [k for k in ylabels if any(p.get(k) is not None for pts in curves.values() for p in pts)]
    if not keys:
        raise ValueError("plot_learning_curves: no point has a success or an xyz_accuracy")
    # a row per metric that has points: curves drawn without closed loop get no empty success row
    fig, axes = plt.subplots(len(keys), 2, figsize=(11, 3.75 * len(keys) + 0.5), sharey="row", squeeze=False)
    for label, pts in curves.items():
        pts = sorted(pts, key=lambda p: p["seconds"])
        for row, key in enumerate(keys):
            have = [p for p in pts if p.get(key) is not None]
            if not have:
                continue
            y = np.array([p[key] for p in have], dtype=float)
            err = np.array([p.get(f"{key}_std") or 0.0 for p in have], dtype=float)
            for col, xkey in enumerate(("step", "seconds")):
                x = np.array([p[xkey] for p in have], dtype=float) / (60.0 if xkey == "seconds" else 1.0)
                ax = axes[row, col]
                line, = ax.plot(x, y, marker="o", label=label)
                if err.any():
                    ax.fill_between(x, y - err, y + err, color=line.get_color(), alpha=0.15)
    for col, xl in enumerate(("optimizer steps (two-stage: stage 2 only)", "training wall-clock, min (two-stage: stage 1 + stage 2)")):
        axes[-1, col].set_xlabel(xl)
    for row, key in enumerate(keys):
        axes[row, 0].set_ylabel(ylabels[key])
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    with_lines = next((ax for ax in axes.flat if ax.get_legend_handles_labels()[0]), None)
    if with_lines is not None:
        with_lines.legend(fontsize=8, loc="lower right")
    fig.suptitle("Learning curves (mean over seeds; band = std)")
    return _finish(fig, out_png)
