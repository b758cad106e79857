"""Meta-World collection speed: fast vs default rendering, and the cost of MT10 x 25 episodes.

Reproduce:  .venv/bin/python benchmarks/collect.py --size 128 --workers 2 [--full]
  render-only and step+render frames/s at --size with vidman's fast settings (offsamples=0, no
  shadows / reflections) and MuJoCo's defaults in the same run; then a measured collection of one
  expert episode per MT10 task with --workers processes, projected to MT10 x 25 (--full measures it).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time

import numpy as np

from vidman.sim.collect import CollectConfig, collect_metaworld
from vidman.sim.metaworld import MT10, MetaWorldEnv


def render_fps(fast: bool, size: int, n: int) -> tuple[float, float]:
    """(render-only frames/s, expert step + render frames/s) for the corner camera on pick-place."""
    env = MetaWorldEnv("pick-place-v3", ("corner",), size, max_steps=500, fast_render=fast)
    try:
        env.reset((0, 0))
        env.render("corner")  # warm-up
        t = time.perf_counter()
        for _ in range(n):
            env.render("corner")
        render = n / (time.perf_counter() - t)
        env.reset((0, 1))
        t, steps = time.perf_counter(), 0
        while steps < n:
            _, _, _, done = env.step(np.clip(env.expert_action(), -1, 1))  # step() renders the obs
            steps += 1
            if done:
                env.reset((0, 2 + steps % 40))
        return render, steps / (time.perf_counter() - t)
    finally:
        env.close()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--frames", type=int, default=100, help="frames per render measurement")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=25, help="episodes per MT10 task to project to")
    p.add_argument("--full", action="store_true", help="measure the whole MT10 x episodes collection")
    a = p.parse_args(argv)
    print("command:", " ".join([sys.executable, "benchmarks/collect.py", *(argv or sys.argv[1:])]))

    fast_r, fast_s = render_fps(True, a.size, a.frames)
    slow_r, slow_s = render_fps(False, a.size, max(10, a.frames // 5))
    print(f"{a.size}px render only : fast {fast_r:7.1f} frames/s ({1000 / fast_r:5.1f} ms)  "
          f"default {slow_r:7.1f} frames/s ({1000 / slow_r:5.1f} ms)  ratio {fast_r / slow_r:4.1f}x")
    print(f"{a.size}px step+render : fast {fast_s:7.1f} frames/s  default {slow_s:7.1f} frames/s  "
          f"ratio {fast_s / slow_s:4.1f}x")

    tmp = tempfile.mkdtemp(prefix="vidman_bench_")
    try:
        per_task = a.episodes if a.full else 1
        s = collect_metaworld(CollectConfig(MT10, per_task, ("corner",), a.size, seed=0, workers=a.workers), f"{tmp}/ds")
        label = "measured" if a.full else "measured (1 ep/task)"
        print(f"MT10 x {per_task} with {a.workers} workers, {label}: {s['seconds']:.1f} s, {s['episodes']} "
              f"episodes, {s['frames_rendered']} frames, {s['frames_per_second']:.1f} frames/s, "
              f"mean length {s['mean_length']:.1f}")
        if not a.full:
            # steady state: frames at the measured step+render rate on every worker, plus the fixed
            # cost seen here (process spawn + one env per task per worker), paid once per task
            frames = a.episodes * len(MT10) * (s["mean_length"] + 1)
            fixed = max(0.0, s["seconds"] - s["frames_rendered"] / (a.workers * fast_s))
            proj = fixed + frames / (a.workers * fast_s)
            print(f"projected MT10 x {a.episodes} with {a.workers} workers: ~{proj / 60:.1f} min "
                  f"({frames:.0f} frames at {a.workers} x {fast_s:.0f} frames/s + {fixed:.0f} s fixed); "
                  f"measure it with --full")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
