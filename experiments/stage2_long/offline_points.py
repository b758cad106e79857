"""Offline metrics of the long study's VidMan runs at stage-2 steps 1500, 2000 and 2500 (API of 9adf9bd).
    python experiments/stage2_long/offline_points.py OUT"""
import json
import sys
from pathlib import Path

from vidman.pipelines import steps

out = Path(sys.argv[1])
for k in range(3):
    for s in (1500, 2000, 2500):
        r = steps.checkpoint_run(str(out / "vidman" / f"seed{k}"), s)
        if not (r / "offline.json").exists():
            steps.eval_offline(str(r), seed=k)
        print(k, s, round(json.loads((r / "offline.json").read_text())["xyz_accuracy"], 3), flush=True)
