import sys, json
from vidman.pipelines import steps
for k in range(3):
    for s in (1500, 2000, 2500):
        r = steps.checkpoint_run(f"/work/exp/long/vidman/seed{k}", s)
        if not (r / "offline.json").exists():
            steps.eval_offline(str(r), seed=k)
        print(k, s, round(json.loads((r / "offline.json").read_text())["xyz_accuracy"], 3), flush=True)
