"""Equal compute for VidMan against image BC: seconds per optimizer step of stage 1, stage 2 and BC,
measured in one run, alternating, on a quickstart's data; and the BC step count that costs what
VidMan's stage 1 + stage 2 cost.

`vidman ablate` turns VidMan's recorded wall-clock into BC steps with a 20-step BC probe. When other
jobs share the cores, the two are timed under different loads, and the budget follows the load,
not the models. This script times the three training loops in turns (``--repeats`` rounds of
stage 1, stage 2, BC, each ``--steps`` steps in a process of its own with ``--threads`` threads), so
that load hits all three alike; the ratio of their medians is the figure. Set-up (loading the
cached latents or frames, the text encoder) is not counted: it is paid once per run by both arms.

    .venv/bin/python benchmarks/equal_compute.py Q --stage1-steps 1000 --stage2-steps 3000 [--steps 60] [--repeats 2]

Q is a `vidman quickstart` output (its data/target, data/pretrain and vae are used).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WARM = 10  # metrics rows are every 10 steps; the time of the first 10 (allocation, first batches) is left out


def seconds_per_step(run: Path) -> float:
    """(time of the last logged step - time at step WARM) / steps between them, from RUN/metrics.jsonl."""
    path = Path(run) / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    timed = [r for r in rows if r["step"] >= WARM]
    if len(timed) < 2:
        raise ValueError(f"{path}: no two logged steps at or after step {WARM} to time (train for more steps)")
    return (timed[-1]["time"] - timed[0]["time"]) / (timed[-1]["step"] - timed[0]["step"])


def worker(kind: str, q: str, steps: int, out: str, init: str | None, token_grid: int | None = None,
           wrist_token_grid: int | None = None) -> None:
    """Train ``kind`` (stage1 | stage2 | bc) for ``steps`` steps the way `vidman ablate --budget quick` does
    (``token_grid``: stage 1's tokens per side instead of the preset's; stage 2 keeps stage 1's;
    ``wrist_token_grid``: stage 2's wrist tokens per side)."""
    import dataclasses

    from vidman.pipelines.ablate import VARIANTS, ablate_profile, bc_config, stage1_config, stage2_config
    from vidman.training.bc import train_bc
    from vidman.training.stages import finetune, pretrain

    prof, v, qd = ablate_profile("quick"), VARIANTS["vidman"], Path(q)
    target = str(qd / "data" / "target")
    if kind == "stage1":
        videos = [target] + ([str(qd / "data" / "pretrain")] if (qd / "data" / "pretrain").exists() else [])
        cfg = dataclasses.replace(stage1_config(v, prof, 0), steps=steps)
        if token_grid:
            cfg = dataclasses.replace(cfg, token_grid=token_grid)
        pretrain(videos, out, cfg, vae=str(qd / "vae"), progress=False)
    elif kind == "stage2":
        cfg = dataclasses.replace(stage2_config(v, prof, 0), steps=steps, wrist_token_grid=wrist_token_grid)
        finetune([target], out, cfg, init=str(init), progress=False)
    else:
        train_bc([target], out, bc_config(v, prof, 0, steps=steps), progress=False)


def run_one(kind: str, q: str, steps: int, threads: int, tmp: Path, i: int, init: str | None,
            token_grid: int | None = None, wrist_token_grid: int | None = None) -> tuple[float, Path]:
    out = tmp / f"{kind}-{i}"
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    job = json.dumps({"kind": kind, "q": q, "steps": steps, "out": str(out), "init": init, "token_grid": token_grid,
                      "wrist_token_grid": wrist_token_grid})
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", job], env=env, check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    return seconds_per_step(out), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("quickstart", help="a `vidman quickstart` output directory (data/target, data/pretrain, vae)")
    ap.add_argument("--stage1-steps", type=int, default=1000, help="VidMan's stage-1 steps to price")
    ap.add_argument("--stage2-steps", type=int, default=1200, help="VidMan's stage-2 steps to price")
    ap.add_argument("--steps", type=int, default=60, help="steps of each timed run")
    ap.add_argument("--repeats", type=int, default=2, help="rounds of stage 1, stage 2, BC")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each timed process")
    ap.add_argument("--token-grid", type=int, default=None,
                    help="VidMan's spatial tokens per side (`vidman pretrain --token-grid`; default: the preset's)")
    ap.add_argument("--wrist-token-grid", type=int, default=None,
                    help="stage 2's wrist-camera tokens per side (`vidman finetune --wrist-token-grid`; default: the backbone's)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args()
    if a.steps <= WARM + 10:
        ap.error(f"--steps must be > {WARM + 10} (the first {WARM} steps are not timed)")
    times: dict[str, list[float]] = {"stage1": [], "stage2": [], "bc": []}
    with tempfile.TemporaryDirectory() as tmp:
        init = None
        for i in range(a.repeats):
            for kind in times:
                sec, out = run_one(kind, a.quickstart, a.steps, a.threads, Path(tmp), i, init, a.token_grid,
                                   a.wrist_token_grid)
                times[kind].append(sec)
                if kind == "stage1" and init is None:
                    init = str(out)  # stage 2 starts from a (short) stage 1, as it would from a long one
                print(f"round {i}: {kind} {sec:.3f} s/step", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    vidman_s = a.stage1_steps * med["stage1"] + a.stage2_steps * med["stage2"]
    bc_steps = int(vidman_s / med["bc"])
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    grid = (f" --token-grid {a.token_grid}" if a.token_grid else "") + (
        f" --wrist-token-grid {a.wrist_token_grid}" if a.wrist_token_grid else "")
    print(f"\nequal compute, quickstart profile, batch 32, {a.threads} thread(s), {a.steps} steps x {a.repeats} "
          f"alternating rounds, commit {head}{grid}")
    print(f"{'loop':<10} {'s/step (median)':>16} {'all rounds':>24} {'x BC':>6}")
    for k, v in times.items():
        print(f"{k:<10} {med[k]:>16.3f} {', '.join(f'{x:.3f}' for x in v):>24} {med[k] / med['bc']:>6.2f}")
    print(f"VidMan {a.stage1_steps} + {a.stage2_steps} steps = {vidman_s:.0f} s at these rates = {bc_steps} BC steps")
    print(f"reproduce: .venv/bin/python benchmarks/equal_compute.py {a.quickstart} --stage1-steps {a.stage1_steps} "
          f"--stage2-steps {a.stage2_steps} --steps {a.steps} --repeats {a.repeats} --threads {a.threads}{grid}")
    if a.json:
        Path(a.json).write_text(json.dumps({"seconds_per_step": times, "median": med, "stage1_steps": a.stage1_steps,
                                            "stage2_steps": a.stage2_steps, "vidman_seconds": vidman_s,
                                            "bc_steps": bc_steps, "threads": a.threads, "token_grid": a.token_grid, "wrist_token_grid": a.wrist_token_grid,
                                            "commit": head}, indent=2))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:  # one timed run (run_one)
        worker(**json.loads(sys.argv[2]))
    else:
        main()
