"""Closed-loop Meta-World rollouts of any policy, in worker processes, reproducibly.

``run_episodes(make_policy, ...)`` builds the policy once per worker (``make_policy`` is a picklable
zero-arg callable, e.g. ``functools.partial(load_policy, path)``), and runs each (task, config)
episode with numpy/torch/random seeded from ``(seed, task, config)``, so the records do not depend
on which worker ran what. Policies follow docs/DESIGN.md: ``reset()``, ``select_action(obs) -> (A,)``.
A policy with ``needs_raw_obs = True`` (the scripted expert) also gets ``obs["_raw"]`` (39,).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import sys
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vidman.sim.metaworld import INSTRUCTIONS, cached_env, close_cached_env, expert_action, resolve_tasks

VIDEO_FPS = 20  # playback rate of rollout videos (the collector's dataset fps)


@dataclass
class EpisodeResult:
    """One closed-loop episode."""

    task: str
    config_seed: int
    config_index: int
    success: bool
    length: int  # env steps taken (success step, or max_steps)
    seed: int  # per-episode seed of numpy / torch / random
    video: str | None = None  # mp4 path, or None when no video was recorded


class ExpertPolicy:
    """Meta-World's scripted expert behind the policy interface (reads obs["_raw"]).

    With task=None the task is looked up from obs["instruction"], so one instance serves MT50."""

    needs_raw_obs = True  # run_episodes asks the env for the raw (39,) state only for such policies

    def __init__(self, task: str | None = None) -> None:
        if task is not None:
            resolve_tasks([task])
        self.task = task
        self._by_instruction = {text: name for name, text in INSTRUCTIONS.items()}

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict) -> np.ndarray:
        if "_raw" not in obs:
            raise KeyError("ExpertPolicy needs obs['_raw']: build MetaWorldEnv(..., raw_obs=True)")
        task = self.task or self._by_instruction[obs["instruction"]]
        return np.clip(expert_action(task, obs["_raw"]), -1.0, 1.0)


class RandomPolicy:
    """Uniform actions in [-1, 1]^4; each episode's stream is drawn from (seed, episode seed)."""

    def __init__(self, seed: int = 0, action_dim: int = 4) -> None:
        self.seed, self.action_dim = seed, action_dim
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        # np.random was just seeded per episode by run_episodes; mix it in so episodes differ.
        self._rng = np.random.default_rng([self.seed, int(np.random.randint(2**31))])

    def select_action(self, obs: dict) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)


def episode_seed(seed: int, task: str, config: tuple[int, int]) -> int:
    """Deterministic 31-bit seed of one episode (independent of scheduling and of PYTHONHASHSEED)."""
    return zlib.crc32(f"{seed}/{task}/{config[0]}/{config[1]}".encode()) & 0x7FFFFFFF


def _seed_everything(s: int) -> None:
    random.seed(s)
    np.random.seed(s)
    if "torch" in sys.modules:  # only a torch policy has imported it; don't pay the import otherwise
        sys.modules["torch"].manual_seed(s)


# ------------------------------------------------------------------------- worker side
_POLICY: dict[str, Any] = {}


def _init_worker(make_policy: Callable[[], Any], threads: int = 1) -> None:
    # one torch thread per worker: N workers x default threads on N cores oversubscribe the CPU and
    # made rollouts several times slower here
    import torch

    torch.set_num_threads(threads)
    _POLICY["policy"] = make_policy()


def run_episode(policy: Any, task: str, config: tuple[int, int], cameras: tuple[str, ...], size: int,
                max_steps: int, seed: int, video: str | None = None) -> EpisodeResult:
    """One episode of ``policy`` on ``config``; writes an mp4 (cameras side by side) when asked."""
    # lazy frames: a policy that predicts every few steps reads (so renders) few of them; the video reads all
    env = cached_env(task, cameras, size, max_steps, raw_obs=bool(getattr(policy, "needs_raw_obs", False)), lazy_frames=True)
    _seed_everything(seed)
    policy.reset()
    obs = env.reset(config)
    frames = [np.concatenate([obs["images"][c] for c in cameras], axis=1)] if video else None
    done = success = False
    while not done:
        action = np.asarray(policy.select_action(obs), dtype=np.float32)
        obs, _, success, done = env.step(action)
        if frames is not None:
            frames.append(np.concatenate([obs["images"][c] for c in cameras], axis=1))
    if video:
        from vidman.data.video import encode_frames

        Path(video).parent.mkdir(parents=True, exist_ok=True)
        encode_frames(video, np.stack(frames), fps=VIDEO_FPS, codec="h264")
    return EpisodeResult(task, int(config[0]), int(config[1]), bool(success), env.steps, seed, video)


def _run_job(job: tuple) -> EpisodeResult:
    return run_episode(_POLICY["policy"], *job)


# ------------------------------------------------------------------------- parent side
def run_episodes(
    make_policy: Callable[[], Any],
    tasks: list[str],
    configs: dict[str, list[tuple[int, int]]],
    cameras: tuple[str, ...] | list[str] = ("corner",),
    size: int = 64,
    max_steps: int = 500,
    workers: int = 2,
    seed: int = 0,
    video_dir: str | Path | None = None,
    videos_per_task: int = 2,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Every (task, config) episode, in task order then config order; the first ``videos_per_task``
    episodes of each task are recorded to ``video_dir/<task>_<NNN>.mp4`` when video_dir is set.
    workers=1 runs in this process (make_policy is still called exactly once)."""
    tasks = resolve_tasks(list(tasks))
    cameras = tuple(cameras)
    missing = [t for t in tasks if t not in configs]
    if missing:
        raise ValueError(f"run_episodes: no configurations given for task(s) {missing}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    jobs = []
    for task in tasks:
        for j, config in enumerate(configs[task]):
            video = (str(Path(video_dir) / f"{task}_{j:03d}.mp4")
                     if video_dir is not None and j < videos_per_task else None)
            config = (int(config[0]), int(config[1]))
            jobs.append((task, config, cameras, size, max_steps, episode_seed(seed, task, config), video))
    if not jobs:
        return []
    if workers == 1 or len(jobs) == 1:
        policy = make_policy()
        try:
            return _with_progress((run_episode(policy, *job) for job in jobs), len(jobs), progress)
        finally:
            close_cached_env()
    ctx = mp.get_context("spawn")
    n = min(workers, len(jobs))
    threads = max(1, (os.cpu_count() or 1) // n)
    with ProcessPoolExecutor(n, mp_context=ctx, initializer=_init_worker, initargs=(make_policy, threads)) as pool:
        return _with_progress(pool.map(_run_job, jobs), len(jobs), progress)


def _with_progress(results, total: int, enabled: bool) -> list[EpisodeResult]:
    """Collect results in order, with a progress bar (ETA and running success rate) when enabled."""
    if not enabled:
        return list(results)
    from tqdm.auto import tqdm

    out: list[EpisodeResult] = []
    with tqdm(total=total, desc="rollouts", unit="ep", mininterval=0.5 if sys.stderr.isatty() else 10.0) as bar:
        for r in results:
            out.append(r)
            bar.update(1)
            bar.set_postfix(success=f"{sum(x.success for x in out) / len(out):.2f}", refresh=False)
    return out
