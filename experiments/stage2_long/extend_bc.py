"""Extend the study's image-BC runs (seed K) from their budgeted steps to N steps (resume; constant LR after the
20-step warm-up, so the continuation is the N-step run). The copy's run.json gets budget_seconds=None: its steps
now come from benchmarks/equal_compute.py, not from a wall-clock budget (BUDGET.txt in the run says so)."""
import json, shutil, subprocess, sys
from pathlib import Path
k, n = int(sys.argv[1]), int(sys.argv[2])
src, dst = Path(f"/work/exp/study/A/runs/bc/seed{k}").resolve(), Path(f"/work/exp/long/bc/seed{k}")
if not dst.exists():
    shutil.copytree(src, dst, symlinks=False)
    r = json.loads((dst / "run.json").read_text())
    was = r["config"]["budget_seconds"]
    r["config"]["budget_seconds"] = None
    (dst / "run.json").write_text(json.dumps(r, indent=2))
    (dst / "BUDGET.txt").write_text(f"copied from {src}: {r['config']['train']['steps']} steps for {was} s of VidMan "
                                    f"(20-step probe); extended to {n} steps = VidMan 1000 + 3000 steps at the step-time "
                                    "ratios of /work/exp/long/equal_compute.json\n")
from vidman.config import WindowConfig
from vidman.training.bc import train_bc
w = WindowConfig(history=2, future=2, interval=3, cameras=("corner",), wrist_cameras=("gripperPOV",))
train_bc(["/work/exp/q/data/target"], dst, window=w, image_size=64, steps=n, batch_size=32, seed=k, ckpt_every=250,
         keep_checkpoints=1000, progress=False)
print("done", k, n)
