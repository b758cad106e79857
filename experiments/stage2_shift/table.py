"""The shifted-views study's table (mean ± population std over seeds 0, 1, 2) and each seed's failed
drawer-open configurations, from OUT/{vidman,bc}-v{0,8}/seedK/{eval/eval.json,offline.json}.
    python experiments/stage2_shift/table.py OUT [OUT.json]"""
import json
import sys
from pathlib import Path

import numpy as np

out = Path(sys.argv[1])
TASKS = ["door-open-v3", "drawer-open-v3", "push-v3"]
ROWS = {"VidMan, 8 shifted views, 1000 + 1200": "vidman-v8", "image BC, 8 shifted views, 9500 steps": "bc-v8",
        "VidMan, no augmentation, 1000 + 1200": "vidman-v0", "image BC, no augmentation, 9500 steps": "bc-v0",
        "VidMan, 8 shifted views, 1000 + 3000": "vidman-v8-3000", "image BC, 8 shifted views, 17742 steps": "bc-v8-17742"}
table = {}
for name, sub in ROWS.items():
    per, misses, wins = [], {}, []
    for k in range(3):
        ev, off = out / sub / f"seed{k}" / "eval" / "eval.json", out / sub / f"seed{k}" / "offline.json"
        if ev.exists() and off.exists():
            e, o = json.loads(ev.read_text()), json.loads(off.read_text())
            per.append([e["tasks"][t]["success_rate"] for t in TASKS] + [e["mean_success"], o["mse"], o["xyz_accuracy"],
                                                                         o["gripper_accuracy"]])
            misses[k] = [r["config_index"] for r in e["episodes"] if r["task"] == "drawer-open-v3" and not r["success"]]
            wins.append(sum(r["success"] for r in e["episodes"]))
    if not per:
        continue
    a = np.array(per)
    cols = TASKS + ["mean_success", "mse", "xyz_accuracy", "gripper_accuracy"]
    table[name] = {"dir": sub, "seeds": sorted(misses), "per_seed_mean": a[:, 3].round(3).tolist(),
                   "drawer_open_failed_configs": misses, "successes": sum(wins), "episodes": sum(len(json.loads((out / sub / f"seed{k}" / "eval" / "eval.json").read_text())["episodes"]) for k in misses),
                   **{c: [round(float(m), 4), round(float(s), 4)] for c, m, s in zip(cols, a.mean(0), a.std(0))}}
print("| run (seeds) | " + " | ".join(TASKS) + " | mean success (per seed) | offline MSE | xyz acc. | gripper acc. |")
print("|---" * 8 + "|")
for name, r in table.items():
    cells = [f"{r[t][0]:.2f} ± {r[t][1]:.2f}" for t in TASKS]
    per = " / ".join(f"{v:.2f}" for v in r["per_seed_mean"])
    print(f"| {name} ({', '.join(map(str, r['seeds']))}) | " + " | ".join(cells)
          + f" | **{r['mean_success'][0]:.2f} ± {r['mean_success'][1]:.2f}** ({per}) | {r['mse'][0]:.3f} ± {r['mse'][1]:.3f}"
          f" | {100 * r['xyz_accuracy'][0]:.1f}% | {100 * r['gripper_accuracy'][0]:.0f}% |")
for name, r in table.items():
    print(f"{name}: {r['successes']} of {r['episodes']} episodes; drawer-open failed configurations per seed {r['drawer_open_failed_configs']}")
if len(sys.argv) > 2:
    Path(sys.argv[2]).write_text(json.dumps(table, indent=1))
