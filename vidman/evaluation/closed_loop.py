"""Closed-loop Meta-World evaluation on held-out configurations -> eval.json (docs/DESIGN.md).

Held-out configurations come from the dataset's ``meta/vidman_collection.json`` (``eval_configs``)
when the collection is given, else from ``split_configs(seed)``'s evaluation range; either way they
are disjoint from the training configurations. eval.json holds no timing, so the same policy and
seed give a byte-identical file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_write_text
from vidman.sim.metaworld import DIFFICULTY, MT50, resolve_tasks, split_configs
from vidman.sim.rollout import EpisodeResult, run_episodes


# ------------------------------------------------------------------------- pure summaries
def success_rate(results: list[EpisodeResult]) -> float:
    """Fraction of successful episodes (0.0 for no episodes)."""
    return float(np.mean([r.success for r in results])) if results else 0.0


def per_task(results: list[EpisodeResult]) -> dict[str, dict]:
    """{task: {"success_rate", "episodes", "mean_length"}} in first-seen task order."""
    by_task: dict[str, list[EpisodeResult]] = {}
    for r in results:
        by_task.setdefault(r.task, []).append(r)
    return {
        task: {"success_rate": success_rate(rs), "episodes": len(rs),
               "mean_length": float(np.mean([r.length for r in rs]))}
        for task, rs in by_task.items()
    }


def group_success(tasks: dict[str, dict], groups: dict[str, list[str]] = DIFFICULTY) -> dict[str, float]:
    """Mean per-task success of each group whose tasks were all evaluated (others are left out)."""
    return {
        name: float(np.mean([tasks[t]["success_rate"] for t in members]))
        for name, members in groups.items()
        if members and all(t in tasks for t in members)
    }


# ------------------------------------------------------------------------- held-out configurations
def heldout_configs(tasks: list[str], episodes_per_task: int, seed: int,
                    collection_meta: str | Path | dict | None = None) -> dict[str, list[tuple[int, int]]]:
    """Each task's first ``episodes_per_task`` evaluation configurations."""
    if collection_meta is None:
        _, evals = split_configs(seed, 0, episodes_per_task)
        return {t: list(evals) for t in tasks}
    meta, where = _load_meta(collection_meta)
    out = {}
    for t in tasks:
        cfgs = meta.get("eval_configs", {}).get(t)
        if cfgs is None:
            raise InvalidInput(f"{where}: no eval_configs for task {t!r} (collected: {sorted(meta.get('eval_configs', {}))})")
        if len(cfgs) < episodes_per_task:
            raise InvalidInput(f"{where}: task {t!r} holds {len(cfgs)} eval_configs, {episodes_per_task} requested")
        out[t] = [(int(c[0]), int(c[1])) for c in cfgs[:episodes_per_task]]
    return out


def _load_meta(src: str | Path | dict) -> tuple[dict, str]:
    if isinstance(src, dict):
        return src, "collection_meta"
    path = Path(src)
    if path.is_dir():
        path = path / "meta" / "vidman_collection.json"
    try:
        return json.loads(path.read_text()), str(path)
    except FileNotFoundError:
        raise MissingInput(f"collection metadata {path} not found") from None
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{path} is not valid JSON: {e}") from None


# ------------------------------------------------------------------------- evaluation
def evaluate_metaworld(
    make_policy: Callable[[], Any],
    tasks: str | list[str],
    episodes_per_task: int,
    cameras: tuple[str, ...] | list[str] = ("corner",),
    size: int = 64,
    seed: int = 0,
    out_dir: str | Path = "eval",
    workers: int = 2,
    max_steps: int = 500,
    collection_meta: str | Path | dict | None = None,
    videos_per_task: int = 2,
    policy_settings: dict | None = None,
) -> dict:
    """Run ``episodes_per_task`` held-out episodes per task; write and return ``out_dir/eval.json``.
    collection_meta: a dataset root, its vidman_collection.json, or the loaded dict. policy_settings:
    how the policy was run (e.g. its execution overrides), recorded in the report's settings."""
    tasks = resolve_tasks(tasks)
    if episodes_per_task < 1:
        raise InvalidInput(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    out_dir = Path(out_dir)
    configs = heldout_configs(tasks, episodes_per_task, seed, collection_meta)
    results = run_episodes(make_policy, tasks, configs, cameras=tuple(cameras), size=size, max_steps=max_steps,
                           workers=workers, seed=seed, video_dir=out_dir / "videos",
                           videos_per_task=videos_per_task)
    table = per_task(results)
    report: dict = {"tasks": table, "mean_success": float(np.mean([v["success_rate"] for v in table.values()]))}
    if set(MT50) <= set(tasks):
        report["groups"] = group_success(table, DIFFICULTY)
    report["episodes"] = [
        {"task": r.task, "config_seed": r.config_seed, "config_index": r.config_index, "success": r.success,
         "length": r.length, "seed": r.seed,
         "video": None if r.video is None else Path(os.path.relpath(r.video, out_dir)).as_posix()}
        for r in results
    ]
    report["settings"] = {"episodes_per_task": episodes_per_task, "max_steps": max_steps, "seed": seed,
                          "cameras": list(cameras), "size": size,
                          "configs": "collection" if collection_meta is not None else "split_configs",
                          **(policy_settings or {})}
    atomic_write_text(out_dir / "eval.json", json.dumps(report, indent=1))
    return report
