"""Extend the stage-2 study's image-BC run of seed K from its budgeted steps to N steps (resume of a copy;
constant LR after the 20-step warm-up, so the continuation is the N-step run). The copy's run.json gets
budget_seconds=None: its steps now come from benchmarks/equal_compute.py, not from a wall-clock budget
(BUDGET.txt in the run says so). API of commit 9adf9bd (train_bc(..., steps=)): run it with that code.
    python experiments/stage2_long/extend_bc.py Q STUDY OUT K N"""
import json
import shutil
import sys
from pathlib import Path

q, study, out, k, n = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
src, dst = (study / ("A" if k == 0 else f"A{k}") / "runs" / "bc" / f"seed{k}").resolve(), out / "bc" / f"seed{k}"
if not dst.exists():
    shutil.copytree(src, dst, symlinks=False)
    for old, new in (("eval", "eval_before_extension"), ("offline.json", "offline_before_extension.json")):
        if (dst / old).exists():
            (dst / old).rename(dst / new)
    r = json.loads((dst / "run.json").read_text())
    was = r["config"]["budget_seconds"]
    r["config"]["budget_seconds"] = None
    (dst / "run.json").write_text(json.dumps(r, indent=2))
    (dst / "BUDGET.txt").write_text(f"copied from the study's bc/seed{k}: {r['config']['train']['steps']} steps for {was} s "
                                    f"of VidMan (20-step probe); extended to {n} steps = VidMan 1000 + 3000 steps at the "
                                    "step-time ratios of equal_compute.json\n")
from vidman.config import WindowConfig  # noqa: E402
from vidman.training.bc import train_bc  # noqa: E402

w = WindowConfig(history=2, future=2, interval=3, cameras=("corner",), wrist_cameras=("gripperPOV",))
train_bc([str(q / "data" / "target")], dst, window=w, image_size=64, steps=n, batch_size=32, seed=k, ckpt_every=250,
         keep_checkpoints=1000, progress=False)
print("done", k, n)
