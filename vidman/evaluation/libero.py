"""LIBERO's suites (spatial, object, goal, 10) with a vidman policy -> results.json (docs/guide/calvin_libero.md).

The protocol LIBERO reports and LeRobot's ``LiberoEnv`` (lerobot 0.7.1 ``sim/integrations/libero.py``)
runs: for each task of a suite, episodes from the task's fixed initial states (50 per task: LIBERO's
number), each built as ``OffScreenRenderEnv(bddl_file_name=...)``, ``seed``, ``reset``,
``set_init_state(init_states[k])``, then 10 no-op steps (``[0, 0, 0, 0, 0, 0, -1]``) to let objects
settle, then the policy for at most the suite's step limit (LeRobot's ``TASK_SUITE_MAX_STEPS``);
success is ``env.check_success()``. Frames are rotated by 180 degrees (LIBERO renders them upside
down) and the state is LeRobot's 8-D one: eef position, eef orientation as axis-angle, gripper qpos (2),
the layout of LeRobot's LIBERO datasets.

``libero`` is the API object: ``benchmark.get_benchmark_dict()``, ``get_libero_path(name)`` and
``OffScreenRenderEnv`` of the ``libero`` package (``libero_api()``), or a fake with the same interface.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_write_text

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
MAX_STEPS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
DUMMY_ACTION = [0, 0, 0, 0, 0, 0, -1]
CAMERAS = {"image": "agentview_image", "wrist_image": "robot0_eye_in_hand_image",  # LeRobot's LIBERO datasets
           "image2": "robot0_eye_in_hand_image"}  # lerobot-eval's observation name of the wrist camera
VIDEO_FPS = 20  # LIBERO's control rate


@dataclass
class LiberoEvalConfig:
    """Which suites and how many episodes (the defaults are LIBERO's reporting)."""

    suites: tuple[str, ...] = SUITES  # the four suites policies report
    episodes_per_task: int = 50  # LIBERO: one per fixed initial state, 50 per task
    task_ids: tuple[int, ...] | None = None  # a subset of each suite's tasks (None: all 10)
    image_size: int = 256  # render size (LeRobot's LIBERO datasets are 256 x 256)
    num_steps_wait: int = 10  # no-op steps after reset while objects settle
    max_steps: int | None = None  # None: the suite's limit (MAX_STEPS)
    videos_per_task: int = 1  # the first N episodes of each task saved as mp4
    seed: int = 0  # the env's seed and the policy's sampling, offset by the episode
    camera_map: dict = field(default_factory=dict)  # policy camera -> LIBERO camera (over CAMERAS)

    def __post_init__(self):
        self.suites = tuple(self.suites)
        if self.episodes_per_task < 1 or self.image_size < 1 or self.videos_per_task < 0:
            raise InvalidInput(f"episodes_per_task and image_size must be positive, videos_per_task >= 0; got "
                               f"{self.episodes_per_task}, {self.image_size}, {self.videos_per_task}")


def libero_api():
    """The ``libero`` package's benchmark, paths and environment (hf-libero / LIBERO's repository)."""
    try:
        from libero.libero import benchmark, get_libero_path
        from libero.libero.envs import OffScreenRenderEnv
    except Exception as e:  # an ImportError, or libero's own start-up failing (its config, its assets)
        raise MissingInput(f"LIBERO evaluation needs the libero package ({type(e).__name__}: {e}); "
                           "pip install hf-libero (Python >= 3.10, with MuJoCo and EGL rendering)") from None
    return types.SimpleNamespace(benchmark=benchmark, get_libero_path=get_libero_path, OffScreenRenderEnv=OffScreenRenderEnv)


# ------------------------------------------------------------------------- observations
def quat_to_axisangle(quat: np.ndarray) -> np.ndarray:
    """xyzw quaternion -> axis-angle (robosuite's quat2axisangle: zeros near the identity)."""
    q = np.asarray(quat, dtype=np.float64)
    w = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(max(1.0 - w * w, 0.0))
    return (q[:3] * (2 * np.arccos(w) / den) if den > 1e-10 else np.zeros(3)).astype(np.float32)


def policy_obs(raw: dict, cameras: list[str], instruction: str, camera_map: dict | None = None) -> dict:
    """A LIBERO observation as vidman's: each camera rotated 180 degrees, the 8-D state."""
    names = {**CAMERAS, **(camera_map or {})}
    images = {}
    for c in cameras:
        key = names.get(c, c)
        if key not in raw:
            raise KeyError(f"the policy reads camera {c!r} ({key}); LIBERO renders "
                           f"{sorted(k for k in raw if k.endswith('_image'))}")
        images[c] = np.ascontiguousarray(np.asarray(raw[key])[::-1, ::-1])
    state = np.concatenate([raw["robot0_eef_pos"], quat_to_axisangle(raw["robot0_eef_quat"]),
                            raw["robot0_gripper_qpos"]]).astype(np.float32)
    return {"images": images, "state": state, "instruction": instruction}


# ------------------------------------------------------------------------- episodes
def run_episode(env, policy, init_state, instruction: str, max_steps: int, cfg: LiberoEvalConfig, seed: int,
                video: Path | None = None) -> dict:
    """One episode from ``init_state``: {"success", "steps", "video"}."""
    from vidman.evaluation.calvin import _seed

    env.seed(seed)
    env.reset()
    raw = env.set_init_state(init_state)
    for _ in range(cfg.num_steps_wait):
        raw, _, _, _ = env.step(DUMMY_ACTION)
    _seed(seed)
    policy.reset()
    cameras = list(policy.metadata["cameras"])
    frames = [] if video is not None else None
    success, t = False, 0
    for t in range(1, max_steps + 1):
        obs = policy_obs(raw, cameras, instruction, cfg.camera_map)
        if frames is not None:
            frames.append(np.concatenate(list(obs["images"].values()), axis=1))
        raw, _, done, _ = env.step(np.asarray(policy.select_action(obs), dtype=np.float64))
        if env.check_success():
            success = True
            break
        if done:
            break
    if frames:
        from vidman.evaluation.calvin import _write_video

        _write_video(video, frames)
    return {"success": success, "steps": t, "video": str(video) if frames else None}


def evaluate_libero(policy, libero, cfg: LiberoEvalConfig, out_dir: str | Path, settings: dict | None = None,
                    progress: bool = True) -> dict:
    """Every (suite, task, initial state) episode; writes and returns OUT/results.json."""
    out_dir = Path(out_dir)
    bench = libero.benchmark.get_benchmark_dict()
    unknown = [s for s in cfg.suites if s not in bench]
    if unknown:
        raise InvalidInput(f"unknown LIBERO suite(s) {unknown}; libero has {sorted(bench)}")
    from tqdm.auto import tqdm

    episodes, suites = [], {}
    for suite_name in cfg.suites:
        suite = bench[suite_name]()
        ids = list(cfg.task_ids) if cfg.task_ids is not None else list(range(suite.n_tasks))
        steps = cfg.max_steps or MAX_STEPS.get(suite_name, 500)
        per_task = {}
        for tid in tqdm(ids, desc=suite_name, unit="task", disable=not progress):
            task = suite.get_task(tid)
            init_states = suite.get_task_init_states(tid)
            if len(init_states) < cfg.episodes_per_task:
                raise InvalidInput(f"{suite_name} task {tid} has {len(init_states)} initial states; "
                                   f"{cfg.episodes_per_task} episodes requested")
            env = libero.OffScreenRenderEnv(
                bddl_file_name=os.path.join(libero.get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
                camera_heights=cfg.image_size, camera_widths=cfg.image_size)
            try:
                results = []
                for k in range(cfg.episodes_per_task):
                    video = (out_dir / "videos" / f"{suite_name}_{tid:02d}_{k:02d}.mp4") if k < cfg.videos_per_task else None
                    r = run_episode(env, policy, init_states[k], task.language, steps, cfg, cfg.seed + k, video)
                    if r["video"]:
                        r["video"] = Path(r["video"]).relative_to(out_dir).as_posix()
                    results.append(r)
                    episodes.append({"suite": suite_name, "task_id": tid, "task": task.name, "init_state": k, **r})
            finally:
                env.close()
            per_task[task.name] = {"success_rate": float(np.mean([r["success"] for r in results])),
                                   "episodes": len(results), "instruction": task.language}
        suites[suite_name] = {"success_rate": float(np.mean([v["success_rate"] for v in per_task.values()])),
                              "tasks": per_task, "max_steps": steps}
    report = {"suites": suites, "mean_success": float(np.mean([s["success_rate"] for s in suites.values()])),
              "episodes": episodes,
              "settings": json.loads(json.dumps({**dataclasses.asdict(cfg), **(settings or {})}))}
    atomic_write_text(out_dir / "results.json", json.dumps(report, indent=1))
    return report


def eval_libero(run_dir: str | None, cfg: LiberoEvalConfig, server: str | None = None, api_key: str | None = None,
                out: str | None = None) -> dict:
    """A run's policy (in-process, or behind ``server``) on LIBERO's suites."""
    if run_dir is None and (server is None or out is None):
        raise InvalidInput("give RUN_DIR, or --server together with --out")
    libero = libero_api()
    if server:
        from vidman.serving.client import make_client

        policy = make_client(server, api_key)
    else:
        from vidman.models.policy import load_policy

        policy = load_policy(str(Path(run_dir) / "model"), "cpu", cfg.seed)
    out_dir = Path(out) if out else Path(run_dir) / "eval_libero"
    return evaluate_libero(policy, libero, cfg, out_dir, settings={"policy": server or str(Path(run_dir).resolve())})
