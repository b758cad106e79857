"""Table of the receding-horizon study: mean success (3 seeds) per policy and n_action_steps.
    python experiments/stage2_lowdata/exec_table.py LONG [OUT.json]   (LONG: experiments/stage2_long's output)"""
import json, sys
from pathlib import Path
import numpy as np
L = Path(sys.argv[1])
tasks = ["door-open-v3", "drawer-open-v3", "push-v3"]
out = {}
for kind in ("vidman", "bc"):
    for n in (1, 3, 10):
        rows = []
        for k in range(3):
            f = L / kind / f"seed{k}" / f"eval_n{n}" / "eval.json"
            if f.exists():
                d = json.loads(f.read_text())
                rows.append([d["tasks"][t]["success_rate"] for t in tasks] + [d["mean_success"]])
        if rows:
            a = np.array(rows)
            out[f"{kind}/n{n}"] = {"seeds": len(rows), "per_seed": a[:, -1].round(3).tolist(),
                                   **{c: f"{m:.2f} ± {s:.2f}" for c, m, s in zip(tasks + ["mean"], a.mean(0), a.std(0))}}
for k, v in out.items():
    print(k, v)
if len(sys.argv) > 2:
    Path(sys.argv[2]).write_text(json.dumps(out, indent=1))
