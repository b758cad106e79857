"""The records of run.sh's LeRobot runs.

    python experiments/lerobot_baselines/record.py train-json RUN POLICY SEED STEPS
        RUN/train.json: the loss curve from lerobot-train's log, the steps and training seconds (run.sh calls it)
    python experiments/lerobot_baselines/record.py record RUN COMMAND OUT_JSON
        the record for docs/results/lerobot_baselines/: the training so far and the evaluation of every
        scored checkpoint (RUN/eval-STEPS), with COMMAND, the run.sh line(s) that made it (no machine paths)
"""

import json
import re
import sys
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


def train_json(run: Path, policy: str, seed: int, steps: int) -> dict:
    seconds = sum(int(x) for x in (run / "train_segments.txt").read_text().split())
    rec = {"policy": policy, "seed": seed, "steps": steps, "batch_size": 8, "train_seconds": seconds,
           "loss": losses_of(run / "train.log")}
    (run / "train.json").write_text(json.dumps(rec))
    return rec


def record(run: Path, command: str, out: Path) -> dict:
    train = json.loads((run / "train.json").read_text())
    train["loss"] = losses_of(run / "train.log")  # a training still running has logged further
    train["steps_logged"] = train["loss"][-1][0] if train["loss"] else 0
    evals = {int(ev.parent.name.split("-")[1]): json.loads(ev.read_text()) for ev in sorted(run.glob("eval-*/eval.json"))}
    rec = {"study": f"LeRobot's {train['policy']} on the quickstart's target demos, trained towards its loss plateau "
                    "(to a stated cap), scored by vidman's evaluator at each scored checkpoint",
           "command": command, "run": f"{run.parent.name}/{run.name}", "train": train,
           "eval": {str(k): v for k, v in sorted(evals.items())}}
    out.write_text(json.dumps(rec, indent=1))
    return rec


if __name__ == "__main__":
    what, args = sys.argv[1], sys.argv[2:]
    if what == "train-json":
        train_json(Path(args[0]), args[1], int(args[2]), int(args[3]))
    elif what == "record":
        rec = record(Path(args[0]), args[1], Path(args[2]))
        print({k: v["mean_success"] for k, v in rec["eval"].items()}, "last loss", rec["train"]["loss"][-1])
    else:
        sys.exit(f"usage: record.py train-json RUN POLICY SEED STEPS | record RUN COMMAND OUT_JSON (got {what!r})")
