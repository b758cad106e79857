"""One LeRobot baseline run's record for docs/results/lerobot_baselines/: its training (steps, time, loss
curve) and the evaluations of its scored checkpoints, with the command that made it.

    python experiments/lerobot_baselines/record.py RUN COMMAND OUT_JSON
RUN: run.sh's OUT/POLICY/seedK; COMMAND: the run.sh line(s) that made it, as text (no machine paths).
"""

import json
import sys
from pathlib import Path

run, command, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
train = json.loads((run / "train.json").read_text())
evals = {}
for ev in sorted(run.glob("eval-*/eval.json")):
    step = int(ev.parent.name.split("-")[1])
    evals[step] = json.loads(ev.read_text())
record = {"study": f"LeRobot's {train['policy']} on the quickstart's target demos, trained until its loss flattens or "
                   f"to the cap, scored by vidman's evaluator at each scored checkpoint",
          "command": command, "run": f"{run.parent.name}/{run.name}", "train": train,
          "eval": {str(k): v for k, v in sorted(evals.items())}}
out.write_text(json.dumps(record, indent=1))
print({k: v["mean_success"] for k, v in record["eval"].items()}, "loss", train["loss"][-1])
