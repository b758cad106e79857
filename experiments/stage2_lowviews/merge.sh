#!/bin/bash
# merge the split runs (bc.sh's too) into /work/exp/low2 and write its results.{md,json,html} (every phase done)
set -e
export PYTHONPATH=/work/wt-lowv2 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1
cd /work/exp
for k in 1 2; do
  o=$([ $k = 1 ] && echo low2B || echo low2C)
  mkdir -p low2/runs/vidman low2/runs/stage2_only low2/runs/bc low2/stage1/m2n2s3
  for v in vidman stage2_only bc; do ln -sfn /work/exp/$o/runs/$v/seed$k low2/runs/$v/seed$k; done
  ln -sfn /work/exp/$o/stage1/m2n2s3/seed$k low2/stage1/m2n2s3/seed$k
done
/work/main/.venv/bin/python - <<'PY'
import json
d = json.load(open("/work/exp/low2/phases.json"))
for o in ("low2B", "low2C"):
    for k, v in json.load(open(f"/work/exp/{o}/phases.json")).items():
        if "seed" in k:
            d[k] = v
json.dump(d, open("/work/exp/low2/phases.json", "w"), indent=2, default=str)
print(sorted(d))
PY
/work/main/.venv/bin/vidman ablate --out low2 --budget ablate --variants vidman,stage2_only,bc --seeds 3 --workers 1 --shift-views 8 --shift-pad 4
