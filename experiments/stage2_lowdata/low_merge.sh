#!/bin/bash
# merge the split low-data runs into /work/exp/low and write its results.{md,json,html} (every phase done)
set -e
export PYTHONPATH=/work/wt-low MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1
cd /work/exp
mkdir -p low/runs/stage2_only low/stage1/m2n2s3
ln -sfn /work/exp/lowB/runs/stage2_only/seed0 low/runs/stage2_only/seed0
ln -sfn /work/exp/lowB/runs/stage2_only/seed1 low/runs/stage2_only/seed1
ln -sfn /work/exp/lowC/runs/stage2_only/seed2 low/runs/stage2_only/seed2
rm -rf low/runs/vidman/seed2 low/stage1/m2n2s3/seed2   # A's start of seed 2, stopped: D ran it
ln -sfn /work/exp/lowD/runs/vidman/seed2 low/runs/vidman/seed2
ln -sfn /work/exp/lowD/stage1/m2n2s3/seed2 low/stage1/m2n2s3/seed2
python3 - <<'PY'
import json
d = json.load(open("/work/exp/low/phases.json"))
for o in ("lowB", "lowC", "lowD"):
    for k, v in json.load(open(f"/work/exp/{o}/phases.json")).items():
        if "seed" in k:
            d[k] = v
json.dump(d, open("/work/exp/low/phases.json", "w"), indent=2, default=str)
print(sorted(d))
PY
/work/main/.venv/bin/vidman ablate --out low --budget ablate --variants vidman,stage2_only --seeds 3 --workers 1
