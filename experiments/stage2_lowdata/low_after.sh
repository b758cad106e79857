#!/bin/bash
# after the low-data runs: offline learning curves of both arms (every run, 5 kept checkpoints each), and
# stage 2 from scratch scored in closed loop at its step 2000 (the two-stage runs' stage-2 steps)
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
VM=/work/main/.venv/bin/vidman
cd /work/exp
R=/work/exp/low/runs
$VM curves --out /work/exp/low_curves --no-closed-loop --points 5 \
  VidMan=$R/vidman/seed0 VidMan=$R/vidman/seed1 VidMan=$R/vidman/seed2 \
  "stage 2 from scratch=$R/stage2_only/seed0" "stage 2 from scratch=$R/stage2_only/seed1" "stage 2 from scratch=$R/stage2_only/seed2" > low_curves.log 2>&1
for k in 0 1 2; do
  $VM eval metaworld $R/stage2_only/seed$k --checkpoint 2000 --episodes-per-task 10 --seed $k --workers 2 --max-steps 300 | tail -12 >> low_s2k.log
done
echo done >> low_s2k.log
