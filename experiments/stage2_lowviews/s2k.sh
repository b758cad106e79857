#!/bin/bash
# stage 2 from scratch scored in closed loop at its step 2000 (two-stage's stage-2 steps), the same configurations
export PYTHONPATH=/work/wt-lowv2 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1
VM=/work/main/.venv/bin/vidman
R=/work/exp/low2/runs
for k in 0 1 2; do
  $VM eval metaworld $R/stage2_only/seed$k --checkpoint 2000 --episodes-per-task 10 --seed $k --workers 1 --max-steps 300 > /work/exp/low2_s2k_$k.log 2>&1 &
done
wait
