"""Closed-loop Meta-World episodes with the frames rendered at every step (eager) against rendered when a
policy reads them (lazy, ``MetaWorldEnv(lazy_frames=True)``, what ``run_episodes`` uses), side by side.

A VidMan policy predicts a chunk every ``n_action_steps`` steps and its window reads the frames at
``t - j*s``; with the quickstart's s = 3 and 3 executed steps it reads only the prediction steps'
frames, so two of every three steps' renders are never needed. Both variants run the same policy on the
same configurations, in alternating rounds, and must give the same actions (checked); the figure is the
ratio of their seconds per episode in the same run.

    .venv/bin/python benchmarks/rollout_frames.py [--run RUN_DIR] [--episodes 3] [--rounds 3] [--max-steps 150]

Without ``--run`` the policy is a freshly initialised one of the tiny preset (its cost does not depend
on training); it fails every episode, so each runs ``--max-steps``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import build_policy  # noqa: E402  (benchmarks/ is a folder of scripts)

from vidman.sim.metaworld import INSTRUCTIONS, MetaWorldEnv  # noqa: E402

TASK = "push-v3"


def episode(policy, lazy: bool, config: tuple[int, int], cameras: tuple[str, ...], size: int, max_steps: int):
    """(seconds, actions (T, 4), frames rendered) of one episode."""
    env = MetaWorldEnv(TASK, cameras=cameras, size=size, max_steps=max_steps, lazy_frames=lazy)
    renders, render = [0], env.render
    env.render = lambda cam: renders.__setitem__(0, renders[0] + 1) or render(cam)
    try:
        t = time.perf_counter()
        obs, acts, done = env.reset(config), [], False
        policy.reset()
        while not done:
            acts.append(policy.select_action(obs))
            obs, _, _, done = env.step(acts[-1])
        return time.perf_counter() - t, np.stack(acts), renders[0]
    finally:
        env.close()


def compare(policy, episodes: int, rounds: int, cameras: tuple[str, ...], size: int, max_steps: int) -> dict:
    out = {"eager": {"seconds": [], "renders": []}, "lazy": {"seconds": [], "renders": []}}
    episode(policy, True, (0, 0), cameras, size, 5)  # warm-up: allocation, the renderer's first frame
    for r in range(rounds):
        order = ("eager", "lazy") if r % 2 == 0 else ("lazy", "eager")
        for e in range(episodes):
            acts = {}
            for name in order:
                sec, acts[name], n = episode(policy, name == "lazy", (0, e), cameras, size, max_steps)
                out[name]["seconds"].append(sec)
                out[name]["renders"].append(n)
            if not np.array_equal(acts["eager"], acts["lazy"]):
                raise AssertionError(f"episode {e}: lazy frames changed the actions")
    for v in out.values():
        v["median_seconds"] = float(np.median(v["seconds"]))
        v["median_renders"] = float(np.median(v["renders"]))
    out["ratio_lazy_to_eager"] = out["lazy"]["median_seconds"] / out["eager"]["median_seconds"]
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default=None, help="a trained run or model directory (default: a fresh tiny-preset policy)")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="write the figures here too")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.run:
        from vidman.models import load_policy

        policy = load_policy(a.run)
    else:
        policy = build_policy("tiny", "cpu")  # its one cached instruction is push-v3's
        assert policy.knows_instruction(INSTRUCTIONS[TASK])
    cameras = tuple(policy.cameras)
    size = policy.input_image_size or policy.cfg.image_size
    res = compare(policy, a.episodes, a.rounds, cameras, size, a.max_steps)
    res["settings"] = {"task": TASK, "run": "given" if a.run else "fresh tiny preset", "cameras": list(cameras), "size": size,
                       "max_steps": a.max_steps, "episodes": a.episodes, "rounds": a.rounds, "threads": a.threads,
                       "n_action_steps": policy.executed_steps, "interval": policy.window.interval,
                       "history": policy.window.history}
    print(f"{TASK}, {a.max_steps} steps an episode, cameras {', '.join(cameras)} at {size} px, n_action_steps "
          f"{policy.executed_steps}, s = {policy.window.interval}, m = {policy.window.history}; medians over "
          f"{a.rounds} rounds x {a.episodes} episodes:")
    for name in ("eager", "lazy"):
        v = res[name]
        print(f"  {name:5s} {v['median_seconds']:.2f} s an episode, {v['median_renders']:.0f} frames rendered")
    print(f"  lazy / eager: {res['ratio_lazy_to_eager']:.2f} (the same actions in every episode)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
