"""Scripted-expert Meta-World collection into a LeRobot v3.0 dataset.

Worker processes render whole episodes (one training configuration each); the parent writes the
successful ones in a fixed order (task after task, configurations in split order), so the dataset
does not depend on worker timing. Per task the dataset holds the first ``episodes_per_task``
*successful* expert episodes along that task's training configurations; a failed expert episode is
skipped (and recorded under ``attempts``).

fps: Meta-World's control step is 5 x 2.5 ms = 12.5 ms of sim time (80 Hz). We store ``fps=20``
(a common lerobot playback rate; mp4s stay watchable): ``frame_index`` is the env step and
``timestamp = frame_index / fps``; nothing in vidman reads real time out of it.

``video_only=True`` (``vidman collect metaworld --video-only``) keeps the camera frames alone: the expert
still acts, but the dataset has no ``action`` or ``observation.state`` feature, as raw footage has none.
Such a dataset is for stage 1 (``vidman pretrain``), which reads no actions.

Bookkeeping lives in ``meta/vidman_collection.json``; it is rewritten (atomically) before every
episode is appended, with ``"complete": false`` until the end, so an interrupted run is
recognisable and re-running the same command resumes after the last complete episode. Each episode's
entry there holds ``frames_sha256``, the SHA-256 of each camera's raw frames before encoding: two
collections with equal digests rendered the same pixels, so a difference in their videos is the encoder's.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_write_text
from vidman.sim.metaworld import INSTRUCTIONS, MetaWorldEnv, cached_env, close_cached_env, resolve_tasks, split_configs

COLLECTION_FILE = "meta/vidman_collection.json"
DEFAULT_FPS = 20  # playback rate stored in the dataset (sim control rate is 80 Hz, see module doc)
MAX_ATTEMPT_FACTOR = 4  # give up on a task after 4 x episodes + 20 expert attempts


# ------------------------------------------------------------------------- one episode (worker side)
def expert_episode(task: str, config: tuple[int, int], cameras: tuple[str, ...], size: int,
                   max_steps: int, video_only: bool = False) -> dict:
    """Roll the scripted expert on one configuration. Returns {"success", "length", "frames", "data"}
    with data = {"observation.images.<cam>": (T, H, W, 3) uint8, "observation.state": (T, 4),
    "action": (T, 4) clipped}; row t is (observation before step t, action of step t). With
    ``video_only`` data holds the images alone."""
    env = cached_env(task, tuple(cameras), size, max_steps)
    obs = env.reset(config)
    images: dict[str, list] = {c: [] for c in cameras}
    states, actions = [], []
    done = success = False
    while not done:
        action = np.clip(env.expert_action(), -1.0, 1.0).astype(np.float32)
        for c in cameras:
            images[c].append(obs["images"][c])
        states.append(obs["state"])
        actions.append(action)
        obs, _, success, done = env.step(action)
    data = {f"observation.images.{c}": np.stack(v) for c, v in images.items()}
    if not video_only:
        data["observation.state"] = np.stack(states).astype(np.float32)
        data["action"] = np.stack(actions).astype(np.float32)
    # frames rendered: every stored observation plus the final one, per camera
    return {"success": bool(success), "length": len(actions), "frames": (len(actions) + 1) * len(cameras),
            "data": data, "frames_sha256": {c: frames_digest(data[f"observation.images.{c}"]) for c in cameras}}


def frames_digest(frames: np.ndarray) -> str:
    """SHA-256 of a camera's raw frames as rendered (before encoding): the collection record keeps one per
    episode and camera, so two collections can be compared below the video encoder."""
    return hashlib.sha256(np.ascontiguousarray(frames).tobytes()).hexdigest()


# ------------------------------------------------------------------------- bookkeeping
def features(cameras: tuple[str, ...], size: int, video_only: bool = False) -> dict:
    """LeRobot feature spec of the collector's columns (the cameras alone with ``video_only``)."""
    feats = {
        f"observation.images.{c}": {"dtype": "video", "shape": [size, size, 3],
                                     "names": ["height", "width", "channels"]}
        for c in cameras
    }
    if video_only:
        return feats
    feats["observation.state"] = {"dtype": "float32", "shape": [4],
                                  "names": ["hand_x", "hand_y", "hand_z", "gripper_opening"]}
    feats["action"] = {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]}
    return feats


def _write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


def read_collection(root: str | Path) -> dict:
    """meta/vidman_collection.json of a collected dataset (raises naming the file if missing/bad)."""
    path = Path(root) / COLLECTION_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise MissingInput(f"{path} not found: {root} was not written by collect_metaworld") from None
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{path} is not valid JSON: {e}") from None


_SETTINGS = ("tasks", "episodes_per_task", "cameras", "size", "seed", "max_steps", "fps", "n_eval_configs", "video_only")
_SETTING_DEFAULTS = {"video_only": False}  # what a record written before the setting existed means


def _resume_state(out: Path, settings: dict, num_written: int) -> tuple[list, dict]:
    """Episodes and attempts of an interrupted run, cut back to the episodes the writer completed."""
    meta = read_collection(out)
    for k in _SETTINGS:
        if meta.get(k, _SETTING_DEFAULTS.get(k)) != settings[k]:
            raise InvalidInput(f"cannot resume {out}: {k} was {meta.get(k)!r}, now {settings[k]!r}; "
                               "use the same arguments or a new output directory")
    episodes = meta["episodes"][:num_written]
    attempts: dict[str, list] = {}
    for task in settings["tasks"]:
        kept = [e for e in episodes if e["task"] == task]
        if not kept:
            continue
        last = (kept[-1]["config_seed"], kept[-1]["config_index"])
        rows = meta["attempts"][task]
        upto = next(i for i, a in enumerate(rows) if (a["config_seed"], a["config_index"]) == last)
        attempts[task] = rows[: upto + 1]
    return episodes, attempts


# ------------------------------------------------------------------------- collection
@dataclass
class CollectConfig:
    """What ``collect_metaworld`` collects (``vidman collect metaworld``'s flags)."""

    tasks: str | list[str]  # task names, comma list, or a set name (mt10, mt50, ...)
    episodes_per_task: int  # successful episodes to keep per task
    cameras: tuple[str, ...] = ("corner",)  # rendered cameras
    size: int = 128  # square frame side in pixels
    seed: int = 0  # training and held-out configurations derive from it
    workers: int = 2  # parallel simulator processes
    max_steps: int = 500  # episode step limit
    fps: int = DEFAULT_FPS  # the dataset's frame rate
    n_eval_configs: int = 50  # held-out configurations recorded per task
    video_only: bool = False  # keep the camera frames alone (no actions or states: a stage-1 dataset)

    def __post_init__(self) -> None:
        self.tasks = resolve_tasks(self.tasks)
        self.cameras = tuple(self.cameras)
        if self.episodes_per_task < 1:
            raise InvalidInput(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.workers < 1:
            raise InvalidInput(f"workers must be >= 1, got {self.workers}")
        MetaWorldEnv.check_settings(self.cameras, self.size, self.max_steps)


def collect_metaworld(cfg: CollectConfig, out: str | Path, progress: bool = True) -> dict:
    """Collect successful scripted-expert episodes into the LeRobot dataset ``out``; returns a summary
    (episodes, attempts, frames, seconds, frames_per_second, out). Re-running the same call on an
    interrupted output resumes."""
    out = Path(out)
    col = _Collection.open(cfg, out)
    start, frames, n_attempts = time.perf_counter(), 0, 0
    bar = _progress(len(cfg.tasks) * cfg.episodes_per_task, len(col.episodes), progress)
    pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) if cfg.workers > 1 else None
    inflight: dict[tuple[int, int], Future] = {}  # (task position, k) -> running attempt
    try:
        for ti, task in enumerate(cfg.tasks):
            while col.done[task] < cfg.episodes_per_task:
                k, res = _next_attempt(col, cfg, pool, inflight, ti)
                frames += res["frames"]
                n_attempts += 1
                if col.record(task, k, res):
                    bar.update(1)
                    bar.set_postfix(task=task, frames_per_s=f"{frames / (time.perf_counter() - start):.0f}", refresh=False)
        col.writer.finalize()
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        close_cached_env()
    seconds = time.perf_counter() - start
    episodes = col.episodes
    summary = dict(out=str(out), tasks=len(cfg.tasks), episodes=len(episodes), attempts=n_attempts,
                   frames_rendered=frames, seconds=round(seconds, 3),
                   frames_per_second=round(frames / max(seconds, 1e-9), 1),
                   mean_length=float(np.mean([e["length"] for e in episodes])) if episodes else 0.0)
    col.meta["complete"] = True
    col.meta["summary"] = summary
    _write_json(col.meta_path, col.meta)
    return summary


@dataclass
class _Collection:
    """A collection being written: its dataset writer, its record (meta/vidman_collection.json) and, per
    task, the successes so far (``done``) and the next training configuration to try (``next_k``)."""

    out: Path
    writer: object  # LeRobotWriter
    meta: dict  # the record; its "episodes" and "attempts" are the lists below
    episodes: list
    attempts: dict
    train: list  # the training configurations, in split order
    max_attempts: int
    done: dict
    next_k: dict

    @property
    def meta_path(self) -> Path:
        return self.out / COLLECTION_FILE

    @classmethod
    def open(cls, cfg: CollectConfig, out: Path) -> "_Collection":
        """A new collection in ``out``, or the interrupted one there (same settings), resumed."""
        from vidman.data.lerobot import LeRobotWriter

        tasks = cfg.tasks
        settings = dict(tasks=tasks, episodes_per_task=cfg.episodes_per_task, cameras=list(cfg.cameras), size=cfg.size,
                        seed=cfg.seed, max_steps=cfg.max_steps, fps=cfg.fps, n_eval_configs=cfg.n_eval_configs,
                        video_only=bool(cfg.video_only))
        max_attempts = MAX_ATTEMPT_FACTOR * cfg.episodes_per_task + 20
        train, evals = split_configs(cfg.seed, max_attempts, cfg.n_eval_configs)
        meta_path = out / COLLECTION_FILE
        resume = meta_path.exists()
        if resume and read_collection(out).get("complete"):
            raise FileExistsError(f"{out} already holds a finished collection ({meta_path}); "
                                  "choose a new output directory or delete it")
        writer = LeRobotWriter(out, fps=cfg.fps, features=features(cfg.cameras, cfg.size, cfg.video_only),
                               robot_type="sawyer", codec="h264", resume=resume)
        episodes, attempts = _resume_state(out, settings, writer.num_episodes) if resume else ([], {})
        meta = dict(format="vidman_collection", complete=False, **settings,
                    instructions={t: INSTRUCTIONS[t] for t in tasks}, episodes=episodes, attempts=attempts,
                    eval_configs={t: [list(c) for c in evals] for t in tasks})
        done = {t: sum(e["task"] == t for e in episodes) for t in tasks}
        next_k = {t: len(attempts.get(t, [])) for t in tasks}
        for t in tasks:
            attempts.setdefault(t, [])
        return cls(out, writer, meta, episodes, attempts, train, max_attempts, done, next_k)

    def record(self, task: str, k: int, res: dict) -> bool:
        """Record attempt ``k`` of ``task``; append its episode to the dataset if it succeeded (whether it did)."""
        cfg_seed, cfg_idx = self.train[k]
        self.attempts[task].append(dict(config_seed=cfg_seed, config_index=cfg_idx, success=res["success"],
                                        length=res["length"]))
        if not res["success"]:
            _write_json(self.meta_path, self.meta)
            return False
        self.episodes.append(dict(episode_index=len(self.episodes), task=task, config_seed=cfg_seed,
                                  config_index=cfg_idx, success=True, length=res["length"],
                                  frames_sha256=res["frames_sha256"]))
        _write_json(self.meta_path, self.meta)  # before the episode: resume cuts back to num_episodes
        index = self.writer.add_episode(res["data"], task=INSTRUCTIONS[task])
        if index != self.episodes[-1]["episode_index"]:
            raise RuntimeError(f"{self.out}: writer numbered episode {index}, expected "
                               f"{self.episodes[-1]['episode_index']}")
        self.done[task] += 1
        return True


def _next_attempt(col: _Collection, cfg: CollectConfig, pool, inflight: dict, ti: int) -> tuple[int, dict]:
    """The next attempt of task ``cfg.tasks[ti]`` (k, expert_episode's result), strictly in configuration
    order: from the pool (topped up first), or run here without one."""
    task = cfg.tasks[ti]
    if pool is not None:
        _submit(pool, inflight, cfg.tasks[ti:], ti, col.done, col.next_k, col.train, col.max_attempts,
                2 * cfg.workers, cfg.episodes_per_task, (cfg.cameras, cfg.size, cfg.max_steps, cfg.video_only))
    if col.next_k[task] >= col.max_attempts and not any(key[0] == ti for key in inflight):
        raise RuntimeError(f"{task}: the scripted expert succeeded on only {col.done[task]} of "
                           f"{col.max_attempts} training configurations (seed {cfg.seed})")
    if pool is not None:
        k = min(key[1] for key in inflight if key[0] == ti)
        return k, inflight.pop((ti, k)).result()
    k = col.next_k[task]
    col.next_k[task] += 1
    return k, expert_episode(task, col.train[k], cfg.cameras, cfg.size, cfg.max_steps, cfg.video_only)


def _submit(pool, inflight: dict, upcoming: list[str], first: int, done: dict, next_k: dict, train: list,
            max_attempts: int, limit: int, per_task: int, render: tuple) -> None:
    """Top up the pool to ``limit`` attempts, current task first, never more attempts for a task
    than the successes it still needs (so no speculative work is thrown away)."""
    for ti, task in enumerate(upcoming, start=first):
        while next_k[task] < max_attempts:
            running = sum(key[0] == ti for key in inflight)
            if done[task] + running >= per_task:
                break
            if len(inflight) >= limit and not (ti == first and running == 0):
                break  # the current task always gets one attempt, even when later tasks fill the pool
            k = next_k[task]
            inflight[(ti, k)] = pool.submit(expert_episode, task, train[k], *render)
            next_k[task] += 1
        if len(inflight) >= limit:
            return


def _progress(total: int, initial: int, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="ep", desc="collect", dynamic_ncols=True)
