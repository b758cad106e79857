#!/bin/bash
# after merge.sh: offline learning curves of both arms (every run, 5 kept checkpoints each; BC for context)
export PYTHONPATH=/work/wt-lowv2 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=2
VM=/work/main/.venv/bin/vidman
cd /work/exp
R=/work/exp/low2/runs
$VM curves --out /work/exp/low2_curves --no-closed-loop --points 5 \
  VidMan=$R/vidman/seed0 VidMan=$R/vidman/seed1 VidMan=$R/vidman/seed2 \
  "stage 2 from scratch=$R/stage2_only/seed0" "stage 2 from scratch=$R/stage2_only/seed1" "stage 2 from scratch=$R/stage2_only/seed2" \
  "image BC=$R/bc/seed0" "image BC=$R/bc/seed1" "image BC=$R/bc/seed2" > low2_curves.log 2>&1
echo "curves done $(date)" >> low2_curves.log
