"""The finer-token study's table (mean ± population std over seeds 0, 1, 2): VidMan at --token-grid 8
(this study, OUT) against the long study's VidMan (4 x 4 tokens) and image BC (L), same data,
configurations and seeds.  python experiments/stage2_tokens/table.py OUT L [OUT.json]"""
import json
import sys
from pathlib import Path

import numpy as np

out_dir, long_dir = Path(sys.argv[1]), Path(sys.argv[2])
TASKS = ["door-open-v3", "drawer-open-v3", "push-v3"]
ROWS = {"VidMan 8x8 tokens, 1000 + 3000": (out_dir / "vidman", ""),
        "VidMan 8x8 tokens, 1000 + 1200": (out_dir / "vidman", "curve/step-0001200/"),
        "VidMan 4x4 tokens, 1000 + 3000 (long study)": (long_dir / "vidman", ""),
        "image BC, 17742 steps (long study)": (long_dir / "bc", ""),
        "image BC, 46000 steps (equal compute for 8x8 tokens, 1000 + 3000)": (out_dir / "bc", "curve/step-0046000/")}
table = {}
for name, (root, sub) in ROWS.items():
    per = []
    for k in range(3):
        ev, off = root / f"seed{k}" / sub / "eval" / "eval.json", root / f"seed{k}" / sub / "offline.json"
        if ev.exists() and off.exists():
            e, o = json.loads(ev.read_text()), json.loads(off.read_text())
            per.append([e["tasks"][t]["success_rate"] for t in TASKS] + [e["mean_success"], o["mse"], o["xyz_accuracy"]])
    if not per:
        continue
    a = np.array(per)
    table[name] = {"seeds": len(per), "per_seed_mean": a[:, 3].round(3).tolist(),
                   **{c: [round(float(m), 4), round(float(s), 4)]
                      for c, m, s in zip(TASKS + ["mean_success", "mse", "xyz_accuracy"], a.mean(0), a.std(0))}}
print("| run (seeds 0, 1, 2) | " + " | ".join(TASKS) + " | mean success (per seed) | offline MSE | xyz acc. |")
for name, r in table.items():
    cells = [f"{r[t][0]:.2f} ± {r[t][1]:.2f}" for t in TASKS]
    per = " / ".join(f"{v:.2f}" for v in r["per_seed_mean"])
    print(f"| {name} | " + " | ".join(cells) + f" | {r['mean_success'][0]:.2f} ± {r['mean_success'][1]:.2f} ({per}) | "
          f"{r['mse'][0]:.3f} ± {r['mse'][1]:.3f} | {100 * r['xyz_accuracy'][0]:.1f}% |")
if len(sys.argv) > 3:
    Path(sys.argv[3]).write_text(json.dumps(table, indent=1))
