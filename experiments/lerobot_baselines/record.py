"""The records of run.sh's LeRobot runs.

    python experiments/lerobot_baselines/record.py train-json RUN POLICY SEED STEPS
        RUN/train.json: the loss curve from lerobot-train's log, the steps and the training seconds of its
        segments, from the log's timestamps (run.sh calls it)
    python experiments/lerobot_baselines/record.py record RUN COMMAND OUT_JSON
        the record for docs/results/lerobot_baselines/: the training so far and the evaluation of every
        scored checkpoint (RUN/eval-STEPS), with COMMAND, the run.sh line(s) that made it (no machine paths)
    python experiments/lerobot_baselines/record.py table RECORD.json [RECORD.json ...]
        the markdown table over seeds of those records: one row per checkpoint scored in them (mean ± std
        over the seeds that scored it, the count named), with the loss and training hours at that step
    python experiments/lerobot_baselines/record.py prune-states RUN
        removes the optimizer state (``training_state``) of every checkpoint but the one ``last`` points to:
        only a resume reads it, and diffusion's is 2.1 GB a checkpoint; the models stay, to be scored
        (run.sh calls it after each training segment unless KEEP_STATES=1)
"""

import json
import re
import shutil
import sys
from datetime import datetime
from pathlib import Path


def losses_of(log: Path) -> list[list]:
    """[step, loss, l1_loss or None] of every logged step (one each 50), over all of a run's segments.

    The log names a step "1K" once past 1000, so the step is the progress bar's count, which counts from
    the segment's start: global step = the segment's end (its ``cfg.steps=N`` line) - the bar's total + count."""
    out, end = {}, None
    for line in log.read_text(errors="replace").splitlines():
        if m := re.search(r"cfg\.steps=(\d+)", line):
            end = int(m[1])
        head, _, tail = line.partition(" step:")
        if tail and (loss := re.search(r" loss:([0-9.]+)", tail)):
            count, total = map(int, re.findall(r"(\d+)/(\d+) \[", head)[-1])
            step = (end if end is not None else total) - total + count
            l1 = re.search(r" l1_loss:([0-9.]+)", tail)
            out[step] = [step, float(loss[1]), float(l1[1]) if l1 else None]
    return sorted(out.values())


def training_segments(log: Path) -> list[dict]:
    """Each lerobot-train segment of a run: from its "Start offline training" line to its last "Checkpoint
    policy after step N" line (the log's timestamps). A segment stopped from outside (a session's end) counts
    up to the checkpoint the next segment resumed from; the steps it took after that were lost and are not
    counted, nor is a segment that wrote no checkpoint. Each segment's ``allocator`` is run.sh's line before
    it (``LD_PRELOAD=... MALLOC_CONF=...``), None in logs from before run.sh wrote one."""
    stamp = r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) ot_train\.py:\d+ "
    out: list[dict] = []
    allocator = None
    for line in log.read_text(errors="replace").replace("\r", "\n").splitlines():
        if line.startswith("run.sh allocator: "):
            allocator = line.removeprefix("run.sh allocator: ").strip()
        elif m := re.search(stamp + "Start offline training", line):
            out.append({"start": m[1], "checkpoint": None, "step": None, "allocator": allocator})
            allocator = None
        elif (m := re.search(stamp + r"Checkpoint policy after step (\d+)", line)) and out:
            out[-1].update(checkpoint=m[1], step=int(m[2]))
    for seg in out:
        seg["seconds"] = ((datetime.fromisoformat(seg["checkpoint"]) - datetime.fromisoformat(seg["start"])).total_seconds()
                          if seg["checkpoint"] else 0.0)
    return out


def train_json(run: Path, policy: str, seed: int, steps: int) -> dict:
    segments = training_segments(run / "train.log")
    rec = {"policy": policy, "seed": seed, "steps": steps, "batch_size": 8,
           "train_seconds": sum(seg["seconds"] for seg in segments), "segments": segments,
           "loss": losses_of(run / "train.log")}
    (run / "train.json").write_text(json.dumps(rec))
    return rec


def record(run: Path, command: str, out: Path) -> dict:
    train = json.loads((run / "train.json").read_text())
    train["loss"] = losses_of(run / "train.log")  # a training still running (or stopped from outside) has logged further
    train["segments"] = training_segments(run / "train.log")
    train["train_seconds"] = sum(seg["seconds"] for seg in train["segments"])
    train["steps_logged"] = train["loss"][-1][0] if train["loss"] else 0
    evals = {int(ev.parent.name.split("-")[1]): json.loads(ev.read_text()) for ev in sorted(run.glob("eval-*/eval.json"))}
    rec = {"study": f"LeRobot's {train['policy']} on the quickstart's target demos, trained towards its loss plateau "
                    "(to a stated cap), scored by vidman's evaluator at each scored checkpoint",
           "command": command, "run": f"{run.parent.name}/{run.name}", "train": train,
           "eval": {str(k): v for k, v in sorted(evals.items())}}
    out.write_text(json.dumps(rec, indent=1))
    return rec


def loss_at(train: dict, step: int) -> float | None:
    """The loss logged at ``step`` (or the last one before it)."""
    before = [loss for s, loss, _ in train["loss"] if s <= step]
    return before[-1] if before else None


def table(records: list[dict]) -> str:
    """Success per scored checkpoint over the records' seeds: a markdown table (mean ± std, seeds named)."""
    from vidman.evaluation.tables import fmt, mean_std
    steps = sorted({int(k) for r in records for k in r["eval"]})
    tasks = sorted({t for r in records for e in r["eval"].values() for t in e["tasks"]})
    lines = ["| steps (batch 8) | seeds | loss | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " | mean |",
             "|---" * (len(tasks) + 4) + "|"]
    for step in steps:
        scored = [r for r in records if str(step) in r["eval"]]
        evs = [r["eval"][str(step)] for r in scored]
        seeds = ", ".join(str(r["train"]["seed"]) for r in scored)
        loss = fmt(mean_std([loss_at(r["train"], step) for r in scored]))
        per_task = [fmt(mean_std([e["tasks"].get(t, {}).get("success_rate") for e in evs])) for t in tasks]
        lines.append(f"| {step} | {seeds} | {loss} | " + " | ".join(per_task)
                     + f" | **{fmt(mean_std([e['mean_success'] for e in evs]))}** |")
    return "\n".join(lines)


def prune_states(run: Path) -> list[Path]:
    """Delete ``training_state`` from each of RUN's checkpoints except ``last``'s target; returns what went.
    Without a ``last`` link (or with a dangling one) nothing is deleted."""
    ckpts = run / "train" / "checkpoints"
    last = ckpts / "last"
    if not last.is_symlink() or not last.resolve().is_dir():
        return []
    keep = last.resolve()
    gone = [d / "training_state" for d in sorted(ckpts.iterdir())
            if d.name.isdigit() and d.resolve() != keep and (d / "training_state").is_dir()]
    for state in gone:
        shutil.rmtree(state)
    return gone


if __name__ == "__main__":
    what, args = sys.argv[1], sys.argv[2:]
    if what == "train-json":
        train_json(Path(args[0]), args[1], int(args[2]), int(args[3]))
    elif what == "record":
        rec = record(Path(args[0]), args[1], Path(args[2]))
        print({k: v["mean_success"] for k, v in rec["eval"].items()}, "last loss", rec["train"]["loss"][-1])
    elif what == "table":
        print(table([json.loads(Path(a).read_text()) for a in args]))
    elif what == "prune-states":
        print(f"removed the optimizer state of {len(prune_states(Path(args[0])))} checkpoint(s) before the last")
    else:
        sys.exit(f"usage: record.py train-json RUN POLICY SEED STEPS | record RUN COMMAND OUT_JSON | table RECORD.json... | prune-states RUN "
                 f"(got {what!r})")
