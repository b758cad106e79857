"""``vidman curves``: learning curves of trained runs, from their kept checkpoints.

Each run's checkpoints (``--keep-checkpoints``) are turned into runs of their own
(``vidman.runs.checkpoint_run``) and scored like a final model: Octo's offline metrics on the held-out
demos and, optionally, closed-loop success on held-out configurations. Runs that share a label
(``VidMan=A/seed0 VidMan=A/seed1``) are averaged point by point (the i-th scored checkpoint of each). The x axes are optimizer steps and
training wall-clock; a two-stage run's clock starts with its stage-1 training time, and BC's
includes its timing probe. Results are cached in each checkpoint's run, so a re-run resumes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vidman.errors import MissingInput
from vidman.evaluation.runs import EvalConfig, eval_metaworld, eval_offline
from vidman.runs import checkpoint_run, read_run
from vidman.io import read_json, save_json
from vidman.sim.collect import read_collection


def kept_steps(run_dir: str | Path) -> list[int]:
    from vidman.runs import checkpoints  # complete ones, not the .tmp/.old of a write in progress

    return [int(c.name.split("-")[1]) for c in checkpoints(run_dir)]


def wallclock(run_dir: str | Path) -> dict[int, float]:
    """Training seconds at each logged step of a run, plus the stage-1 run's training seconds for a two-stage run.
    Since 3871fd9 a resumed run's clock goes on from its checkpoint; in runs from before, it restarted, and the
    segments are chained here."""
    run_dir = Path(run_dir)
    info = read_run(run_dir)
    offset = 0.0
    if info.get("init"):
        offset = float(read_json(Path(info["init"]) / "train_result.json")["seconds"])
    out, prev = {0: offset}, 0.0  # step 0: the clock's start
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["time"] < prev:  # a new training process in a run from before 3871fd9 (resume, or BC's probe then its run)
            offset += prev
        prev = row["time"]
        out[int(row["step"])] = offset + row["time"]
    return out


def closed_loop_steps(steps: list[int], k: int | None) -> set[int]:
    """The checkpoints scored in closed loop: all (k None), else the last and k evenly spaced others."""
    if k is None:
        return set(steps)
    inner = steps[:-1]
    if k >= len(inner):
        return set(steps)
    return {steps[-1]} | {inner[round((i + 1) * len(inner) / (k + 1)) - 1] for i in range(k)}


def _final_step(run_dir: Path) -> int | None:
    res = run_dir / "train_result.json"
    return int(read_json(res)["step"]) if res.exists() and (run_dir / "model").is_dir() else None


def _score(run_dir: Path, step: int, closed_loop: bool, episodes: int, workers: int, seed: int, max_steps: int) -> dict:
    info = read_run(run_dir)
    # the last checkpoint's EMA weights are the final export: reuse the run's own scores when it has them
    run = run_dir if step == _final_step(run_dir) else checkpoint_run(run_dir, step)
    off_file = run / "offline.json"
    off = read_json(off_file) if off_file.exists() else eval_offline(str(run), seed=seed)
    success = None
    if closed_loop:
        ev_file = run / "eval" / "eval.json"
        if ev_file.exists():
            ev = read_json(ev_file)
        else:
            tasks = read_collection(info["data"][0])["tasks"]
            ev = eval_metaworld(str(run), EvalConfig(",".join(tasks), episodes, seed, workers, max_steps))
        success = float(ev["mean_success"])
    return {"xyz_accuracy": off.get("xyz_accuracy"), "mse": off.get("mse"), "success": success}


def learning_curves(runs: list[tuple[str, str]], out: str | Path, closed_loop: bool = True, episodes: int = 10,
                    workers: int = 2, max_steps: int = 300, every: int = 1, closed_loop_points: int | None = None,
                    points: int | None = None) -> dict:
    """Score every ``every``-th kept checkpoint (and the last) of each (label, run_dir); write
    OUT/curves.{json,png}. The evaluation seed is each run's training seed. ``closed_loop_points``
    K limits closed-loop evaluation (the costly part) to the last checkpoint and K evenly spaced
    others; offline metrics are scored at every point. ``points`` N keeps at most N evenly spaced
    checkpoints per run (the last included): runs of very different lengths get comparable curves."""
    from vidman.evaluation.plots import plot_learning_curves

    out = Path(out)
    per_label: dict[str, dict[int, list[dict]]] = {}
    for label, run_dir in runs:
        run_dir = Path(run_dir)
        steps = kept_steps(run_dir)
        if not steps:
            raise MissingInput(f"{run_dir}: no kept checkpoints to draw a curve from")
        steps = sorted(set(steps[every - 1 :: every]) | {steps[-1]})
        if points is not None and len(steps) > points:
            steps = sorted(closed_loop_steps(steps, points - 1))  # the last and N-1 evenly spaced others
        with_loop = closed_loop_steps(steps, closed_loop_points)
        seed = int(read_run(run_dir)["config"]["train"]["seed"])
        clock = wallclock(run_dir)
        logged = np.array(sorted(clock))
        for i, step in enumerate(steps):
            # checkpoints of the CLI's runs fall on logged steps; others are interpolated between them
            seconds = clock.get(step, float(np.interp(step, logged, [clock[s] for s in logged])))
            rec = {"run": str(run_dir), "step": step, "seconds": seconds,
                   **_score(run_dir, step, closed_loop and step in with_loop, episodes, workers, seed, max_steps)}
            # runs of one label are averaged point by point: the i-th scored checkpoint of each (BC runs
            # of different seeds have different step budgets, so their steps differ a little)
            per_label.setdefault(label, {}).setdefault(i, []).append(rec)
    curves = {}
    for label, by_point in per_label.items():
        pts = []
        for _, recs in sorted(by_point.items()):
            pt = {"step": int(round(np.mean([r["step"] for r in recs]))), "seeds": len(recs),
                  "seconds": float(np.mean([r["seconds"] for r in recs]))}
            for key in ("success", "xyz_accuracy", "mse"):
                vals = [r[key] for r in recs if r[key] is not None]
                pt[key] = float(np.mean(vals)) if vals else None
                pt[f"{key}_std"] = float(np.std(vals)) if len(vals) > 1 else None
            pts.append(pt)
        curves[label] = pts
    out.mkdir(parents=True, exist_ok=True)
    result = {"curves": curves, "runs": [[label, str(r)] for label, r in runs], "episodes_per_task": episodes,
              "closed_loop": closed_loop, "records": per_label}
    save_json(out / "curves.json", result)
    plot_learning_curves(curves, out / "curves.png")
    return result
