"""The long study's table: VidMan 1000 + 3000 steps against image BC at equal compute (17742 steps), and BC of the
first study at its equal-compute step (9500) for VidMan 1000 + 1200. Mean ± population std over seeds 0, 1, 2.
    python experiments/stage2_long/table.py OUT [OUT.json]"""
import json, sys
from pathlib import Path
import numpy as np
L = Path(sys.argv[1])
T = ["door-open-v3", "drawer-open-v3", "push-v3"]
def row(ev, off):
    e, o = json.loads(Path(ev).read_text()), json.loads(Path(off).read_text())
    return [e["tasks"][t]["success_rate"] for t in T] + [e["mean_success"], o["mse"], o["xyz_accuracy"], o["gripper_accuracy"]]
sets = {
  "VidMan 1000 + 3000": [(L / f"vidman/seed{k}/eval/eval.json", L / f"vidman/seed{k}/offline.json") for k in range(3)],
  "VidMan 1000 + 2000 (checkpoint)": [(L / f"vidman/seed{k}/curve/step-0002000/eval/eval.json", L / f"vidman/seed{k}/curve/step-0002000/offline.json") for k in range(3)],
  "image BC 17742 (equal compute)": [(L / f"bc/seed{k}/eval/eval.json", L / f"bc/seed{k}/offline.json") for k in range(3)],
  "VidMan 1000 + 1200 (first study)": [(L / f"vidman/seed{k}/eval_before_extension/eval.json", L / f"vidman/seed{k}/offline_before_extension.json") for k in range(3)],
  "image BC 9500 (equal compute for 1000 + 1200)": [(L / f"bc/seed{k}/curve/step-0009500/eval/eval.json", L / f"bc/seed{k}/curve/step-0009500/offline.json") for k in range(3)],
  "image BC 11234-11488 (ablate's probe rule, first study)": [(L / f"bc/seed{k}/eval_before_extension/eval.json", L / f"bc/seed{k}/offline_before_extension.json") for k in range(3)],
}
out = {}
for name, files in sets.items():
    rows = [row(e, o) for e, o in files if Path(e).exists() and Path(o).exists()]
    if not rows:
        print(name, "-"); continue
    r = np.array(rows)
    out[name] = {"per_seed": rows, "mean": r.mean(0).tolist(), "std": r.std(0).tolist(), "seeds": len(rows)}
    cells = [f"{m:.2f} ± {s:.2f}" for m, s in zip(r.mean(0)[:4], r.std(0)[:4])]
    cells += [f"{r[:, 4].mean():.3f} ± {r[:, 4].std():.3f}", f"{100 * r[:, 5].mean():.1f}%", f"{100 * r[:, 6].mean():.1f}%"]
    print(f"| {name} ({len(rows)} seeds) | " + " | ".join(cells) + " |", "per seed:", [round(x[3], 2) for x in rows])
if len(sys.argv) > 2:
    Path(sys.argv[2]).write_text(json.dumps(out, indent=2))
