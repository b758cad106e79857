"""CALVIN's long-horizon evaluation (LH-MTLC) of a vidman policy -> results.json (docs/guide/calvin_libero.md).

The protocol of ``calvin_models/calvin_agent/evaluation/evaluate_policy.py`` (mees/calvin fa03f01):
each of ``num_sequences`` chains (the standard 1000, ``sim.calvin.eval_sequences``) resets the
environment to its start state (``env.reset(robot_obs=, scene_obs=)``, ``sim.calvin.initial_state``),
then runs its 5 subtasks in turn, each with the policy reset, the subtask's validation instruction and
at most ``ep_len`` (360) steps; a subtask succeeds at the first step where the task oracle
(``Tasks.get_task_info_for_set(start_info, current_info, {subtask})``, start_info taken when the
subtask begins) reports it, and the chain stops at its first failure. As in CALVIN's env wrapper
(``CalvinEnvWrapper.step``) the gripper action is binarised to +-1. Results: the success rate of 1..5
subtasks in a row (``chain_success``, CALVIN's ``count_success``), the average length, per-task
success (``task_success``, as ``print_and_save`` counts it) and every chain. results.json is rewritten
after each chain, so an interrupted evaluation resumes with the same settings.

``env`` is anything with calvin_env's interface: ``reset(robot_obs=, scene_obs=)``, ``get_obs()`` ->
{"rgb_obs": {"rgb_static", "rgb_gripper"}, "robot_obs", ...}, ``step(action) -> (obs, reward, done,
info)``, ``get_info()``; ``oracle`` has ``get_task_info_for_set``; ``policy`` has vidman's ``reset()``,
``select_action(obs)`` and ``metadata["cameras"]`` (a ``Policy`` or the websocket ``Client``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidman.errors import InvalidInput
from vidman.io import atomic_write_text
from vidman.sim.calvin import CHAIN_LENGTH, EP_LEN, NUM_SEQUENCES, VAL_INSTRUCTIONS, initial_state

VIDEO_FPS = 30  # CALVIN's control rate
RESULTS = "results.json"


@dataclass
class CalvinEvalConfig:
    """How the long-horizon evaluation runs (the defaults are CALVIN's protocol)."""

    num_sequences: int = NUM_SEQUENCES  # chains: CALVIN reports 1000
    ep_len: int = EP_LEN  # steps a subtask may take: CALVIN's 360
    videos: int = 5  # the first N chains are recorded, one mp4 per subtask attempted
    seed: int = 0  # seeds numpy / torch / random before each chain (the policy's sampling noise)
    binarize_gripper: bool = True  # CalvinEnvWrapper.step: gripper = 1 if > 0 else -1
    camera_map: dict = dataclasses.field(default_factory=dict)  # policy camera -> rgb_obs key, e.g. stage 1's
    # "primary" -> "rgb_static"; a camera not named reads rgb_obs[c], else rgb_obs["rgb_" + c]

    def __post_init__(self):
        if self.num_sequences < 1 or self.ep_len < 1 or self.videos < 0:
            raise InvalidInput(f"num_sequences and ep_len must be positive and videos >= 0; got {self.num_sequences}, "
                               f"{self.ep_len}, {self.videos}")


# ------------------------------------------------------------------------- pure summaries
def chain_success(lengths: list[int]) -> list[float]:
    """Fraction of chains that completed at least i subtasks, i = 1..5 (CALVIN's count_success)."""
    n = max(len(lengths), 1)
    return [sum(x >= i for x in lengths) / n for i in range(1, CHAIN_LENGTH + 1)]


def average_length(lengths: list[int]) -> float:
    """Mean number of subtasks completed in a row (0..5): the benchmark's headline number."""
    return float(np.mean(lengths)) if lengths else 0.0


def task_success(chains: list[tuple[tuple[str, ...], int]]) -> dict[str, dict]:
    """{task: {"success", "total", "success_rate"}} over (chain, completed) pairs: a chain counts its
    completed subtasks as successes and its first failed one as a failure; later ones are not tried."""
    ok, tried = Counter(), Counter()
    for chain, done in chains:
        ok.update(chain[:done])
        tried.update(chain[: done + 1])
    return {t: {"success": ok[t], "total": tried[t], "success_rate": ok[t] / tried[t]} for t in sorted(tried)}


# ------------------------------------------------------------------------- one chain
def policy_obs(obs: dict, cameras: list[str], instruction: str, camera_map: dict | None = None) -> dict:
    """calvin_env's observation as vidman's (docs/DESIGN.md): a camera ``c`` is rgb_obs[camera_map[c]], else
    rgb_obs[c], else rgb_obs["rgb_" + c]."""
    rgb = obs["rgb_obs"]
    images = {}
    for c in cameras:
        key = (camera_map or {}).get(c) or (c if c in rgb else f"rgb_{c}")
        if key not in rgb:
            raise KeyError(f"the policy reads camera {c!r}; calvin_env renders {sorted(rgb)}")
        images[c] = np.asarray(rgb[key])
    return {"images": images, "state": np.asarray(obs["robot_obs"], dtype=np.float32), "instruction": instruction}


def _frame(obs: dict) -> np.ndarray:
    """Static camera beside the wrist camera (resized to the static camera's height) for rollout videos."""
    from PIL import Image

    rgb = obs["rgb_obs"]
    static = np.asarray(rgb["rgb_static"])
    if "rgb_gripper" not in rgb:
        return static
    h = static.shape[0]
    wrist = np.asarray(Image.fromarray(np.asarray(rgb["rgb_gripper"])).resize((h, h), Image.BILINEAR))
    return np.concatenate([static, wrist], axis=1)


def _seed(seed: int) -> None:
    import random
    import sys

    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def run_chain(env, policy, oracle, condition: dict, chain: tuple[str, ...], cfg: CalvinEvalConfig, seed: int,
              video_prefix: Path | None = None) -> dict:
    """One chain (evaluate_sequence + rollout): {"completed", "steps" per subtask attempted, "videos"}."""
    robot_obs, scene_obs = initial_state(condition)
    env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    _seed(seed)
    cameras = list(policy.metadata["cameras"])
    steps, videos = [], []
    for j, subtask in enumerate(chain):
        obs = env.get_obs()
        instruction = VAL_INSTRUCTIONS[subtask]
        policy.reset()
        start_info = env.get_info()
        frames = [_frame(obs)] if video_prefix is not None else None
        success = False
        for t in range(cfg.ep_len):
            action = np.asarray(policy.select_action(policy_obs(obs, cameras, instruction, cfg.camera_map)), dtype=np.float64).copy()
            if cfg.binarize_gripper:
                action[-1] = 1.0 if action[-1] > 0 else -1.0
            obs, _, _, info = env.step(action)
            if frames is not None:
                frames.append(_frame(obs))
            if oracle.get_task_info_for_set(start_info, info, {subtask}):
                success = True
                break
        steps.append(t + 1)
        if frames is not None:
            videos.append(_write_video(video_prefix.with_name(f"{video_prefix.name}_{j + 1}_{subtask}.mp4"), frames))
        if not success:
            break
    completed = len(steps) if success else len(steps) - 1
    return {"completed": completed, "steps": steps, "videos": videos}


def _write_video(path: Path, frames: list[np.ndarray]) -> str:
    from vidman.data.video import encode_frames

    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames)
    stack = stack[:, : stack.shape[1] // 2 * 2, : stack.shape[2] // 2 * 2]  # yuv420p: even sides
    encode_frames(path, stack, fps=VIDEO_FPS, codec="h264")
    return str(path)


# ------------------------------------------------------------------------- the evaluation
def summarize(chains: list[dict]) -> dict:
    lengths = [c["completed"] for c in chains]
    return {"avg_len": average_length(lengths),
            "chain_sr": {str(i + 1): r for i, r in enumerate(chain_success(lengths))},
            "task_info": task_success([(tuple(c["subtasks"]), c["completed"]) for c in chains]),
            "chains_done": len(chains)}


def evaluate_calvin(policy, env, oracle, sequences: list[tuple[dict, tuple[str, ...]]], cfg: CalvinEvalConfig,
                    out_dir: str | Path, settings: dict | None = None, progress: bool = True) -> dict:
    """Run the chains in ``sequences``; write and return OUT/results.json. ``settings``: more of how it
    ran (the policy, the chains' source), recorded and checked on resume."""
    out_dir = Path(out_dir)
    settings = json.loads(json.dumps({**dataclasses.asdict(cfg), **(settings or {})}))
    done = _resume(out_dir / RESULTS, settings, sequences)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(sequences), initial=len(done), unit="chain", desc="calvin", disable=not progress)
    try:
        for i in range(len(done), len(sequences)):
            condition, chain = sequences[i]
            prefix = out_dir / "videos" / f"chain_{i:04d}" if i < cfg.videos else None
            res = run_chain(env, policy, oracle, condition, tuple(chain), cfg, cfg.seed + i, prefix)
            res["videos"] = [Path(v).relative_to(out_dir).as_posix() for v in res["videos"]]
            done.append({"index": i, "initial_state": condition, "subtasks": list(chain), **res})
            report = _report(done, settings, complete=len(done) == len(sequences))
            atomic_write_text(out_dir / RESULTS, json.dumps(report, indent=1))
            bar.update(1)
            bar.set_description(" ".join(f"{k}/5: {v * 100:.0f}%" for k, v in report["chain_sr"].items()))
    finally:
        bar.close()
    return _report(done, settings, complete=True)


def _report(done: list[dict], settings: dict, complete: bool) -> dict:
    return {**summarize(done), "complete": complete, "settings": settings, "chains": done}


def _resume(path: Path, settings: dict, sequences) -> list[dict]:
    if not path.exists():
        return []
    old = json.loads(path.read_text())
    if old.get("settings") != settings:
        raise InvalidInput(f"{path} holds an evaluation with other settings ({old.get('settings')}, now {settings}); "
                           "use another --out or delete it")
    done = old["chains"]
    for c in done:
        if tuple(c["subtasks"]) != tuple(sequences[c["index"]][1]):
            raise InvalidInput(f"{path}: chain {c['index']} was {c['subtasks']}, now {list(sequences[c['index']][1])}")
    return done


def eval_calvin(run_dir: str | None, calvin_data: str, cfg: CalvinEvalConfig, server: str | None = None,
                api_key: str | None = None, out: str | None = None) -> dict:
    """A run's policy (in-process, or behind ``server``) on CALVIN's long-horizon benchmark, in the
    calvin_env of ``calvin_data`` (a task folder such as task_ABC_D: its validation/ scene is D)."""
    from vidman.sim.calvin import eval_sequences, make_env, task_oracle

    if run_dir is None and (server is None or out is None):
        raise InvalidInput("give RUN_DIR, or --server together with --out")
    if server:
        from vidman.serving.client import make_client

        make_policy = functools.partial(make_client, server, api_key)
    else:
        from vidman.models.policy import load_policy

        make_policy = functools.partial(load_policy, str(Path(run_dir) / "model"), "cpu", cfg.seed)
    oracle, env = task_oracle(), make_env(calvin_data)
    sequences, source = eval_sequences(cfg.num_sequences)
    policy = make_policy()
    out_dir = Path(out) if out else Path(run_dir) / "eval_calvin"
    return evaluate_calvin(policy, env, oracle, sequences, cfg, out_dir,
                           settings={"sequences": source, "policy": server or str(Path(run_dir).resolve()),
                                     "calvin_data": str(calvin_data)})
