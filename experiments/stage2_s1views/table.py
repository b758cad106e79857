"""The stage-1 shifted-views study's table (mean ± population std over seeds 0, 1, 2), with its 6000-step
continuation, the finer-wrist-token runs (experiments/stage2_wrist) and the shifted-views study's rows with the
quickstart's unshifted stage 1 (docs/results/stage2.md).
A row is a run directory's final evaluation (RUN/eval) or a kept checkpoint's (RUN/curve/step-N/eval);
offline metrics are the final model's (RUN/offline.json), or the checkpoint's where it has them.
A row's "dir" is relative to OUT (the other studies' as ../NAME when they sit beside it).
    python experiments/stage2_s1views/table.py OUT SHIFT_OUT WRIST_OUT [OUT.json]"""
import json
import os
import sys
from pathlib import Path

import numpy as np

out, shift, wrist = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
TASKS = ["door-open-v3", "drawer-open-v3", "push-v3"]
ROWS = {  # name: (study dir, run dir, checkpoint step or None)
    "stage 1 with views (1000), stage 2 with views 6000": (out, "vidman-s1v8-6000", None),
    "stage 1 with views (1000), stage 2 with views 3000": (out, "vidman-s1v8", None),
    "stage 1 with views (1000), stage 2 with views, checkpoint 2000": (out, "vidman-s1v8", 2000),
    "stage 1 with views (1000), stage 2 with views, checkpoint 1200": (out, "vidman-s1v8", 1200),
    "stage 1 with views (5000), stage 2 with views 3000": (out, "vidman-s1v8-5000", None),
    "stage 1 with views (5000), stage 2 with views, checkpoint 2000": (out, "vidman-s1v8-5000", 2000),
    "stage 1 with views (5000), stage 2 with views, checkpoint 1200": (out, "vidman-s1v8-5000", 1200),
    "stage 1 unshifted (1000), stage 2 with views and 8 x 8 wrist tokens, 3000": (wrist, "vidman-v8-wrist8", None),
    "stage 1 unshifted (1000), stage 2 with views and 8 x 8 wrist tokens, checkpoint 1200": (wrist, "vidman-v8-wrist8", 1200),
    "stage 1 unshifted (1000), stage 2 with views 3000 (shift study)": (shift, "vidman-v8-3000", None),
    "stage 1 unshifted (1000), stage 2 with views, checkpoint 2000 (shift study)": (shift, "vidman-v8-3000", 2000),
    "stage 1 unshifted (1000), stage 2 with views 1200 (shift study)": (shift, "vidman-v8", None),
    "image BC, 8 shifted views, 9500 steps (shift study)": (shift, "bc-v8", None),
    "image BC, 8 shifted views, 17742 steps (shift study)": (shift, "bc-v8-17742", None),
}
table = {}
for name, (root, sub, step) in ROWS.items():
    per, misses, wins, episodes = [], {}, 0, 0
    for k in range(3):
        run = root / sub / f"seed{k}"
        at = run / "curve" / f"step-{step:07d}" if step else run
        ev = at / "eval" / "eval.json"
        off = at / "offline.json" if (at / "offline.json").exists() else None
        if not ev.exists():
            continue
        e = json.loads(ev.read_text())
        o = json.loads(off.read_text()) if off else {}
        per.append([e["tasks"][t]["success_rate"] for t in TASKS]
                   + [e["mean_success"]] + [o.get(c, np.nan) for c in ("mse", "xyz_accuracy", "gripper_accuracy")])
        misses[k] = {t: [r["config_index"] for r in e["episodes"] if r["task"] == t and not r["success"]] for t in TASKS}
        wins += sum(r["success"] for r in e["episodes"])
        episodes += len(e["episodes"])
    if not per:
        continue
    a = np.array(per, dtype=float)
    cols = TASKS + ["mean_success", "mse", "xyz_accuracy", "gripper_accuracy"]
    table[name] = {"dir": os.path.relpath(root / sub, out), "checkpoint": step, "seeds": sorted(misses),
                   "per_seed_mean": a[:, 3].round(3).tolist(), "failed_configs": misses,
                   "successes": int(wins), "episodes": episodes,
                   **{c: None if np.isnan(m) else [round(float(m), 4), round(float(s), 4)]
                      for c, m, s in zip(cols, a.mean(0), a.std(0))}}
print("| run (seeds) | " + " | ".join(TASKS) + " | mean success (per seed) | offline MSE | xyz acc. |")
print("|---" * 7 + "|")
for name, r in table.items():
    cells = [f"{r[t][0]:.2f} ± {r[t][1]:.2f}" for t in TASKS]
    per = " / ".join(f"{v:.2f}" for v in r["per_seed_mean"])
    print(f"| {name} ({', '.join(map(str, r['seeds']))}) | " + " | ".join(cells)
          + f" | **{r['mean_success'][0]:.2f} ± {r['mean_success'][1]:.2f}** ({per}) | "
          + (f"{r['mse'][0]:.3f} ± {r['mse'][1]:.3f} | {100 * r['xyz_accuracy'][0]:.1f}% |" if r["mse"] else " | |"))
for name, r in table.items():
    print(f"{name}: {r['successes']} of {r['episodes']} episodes; failed configurations per seed {r['failed_configs']}")
if len(sys.argv) > 4:
    Path(sys.argv[4]).write_text(json.dumps(table, indent=1))
