"""Score one run of the long study as `vidman ablate` scores it (API of 9adf9bd): offline on the held-out demos,
closed loop on 10 held-out configurations per task, seed K. KIND vidman|bc; STEP: a kept checkpoint instead of the end.
    python experiments/stage2_long/eval_run.py vidman|bc RUN K [STEP]"""
import sys, json
from pathlib import Path
kind, run, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
step = int(sys.argv[4]) if len(sys.argv) > 4 else None
from vidman.pipelines import steps, ablate
tasks = ["door-open-v3", "drawer-open-v3", "push-v3"]
if step is not None:
    run = str(steps.checkpoint_run(run, step))
if kind == "bc":
    off = ablate.eval_offline_bc(run, seed=k)
    cl = ablate.eval_closed_loop_bc(run, tasks, 10, k, 1, 300)
else:
    off = steps.eval_offline(run, seed=k)
    cl = steps.eval_metaworld(run, ",".join(tasks), 10, k, 1, 300)
print(json.dumps({"run": run, "mean_success": cl["mean_success"], "tasks": {t: v["success_rate"] for t, v in cl["tasks"].items()}}))
