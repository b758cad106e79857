#!/usr/bin/env bash
# Extend VidMan stage 2 of the study's three seeds from 1200 to 3000 steps (resume; constant LR after warm-up, so
# the continuation is the 3000-step run). Code: frozen worktree /work/wt-exp at 9adf9bd.
set -uo pipefail
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
export PYTHONPATH=/work/wt-exp
V=/work/main/.venv/bin
S1=/work/exp/study/A/stage1/m2n2s3/seed0
one() {
  k=$1; R=/work/exp/long/vidman/seed$k
  [ -f "$R/checkpoints/step-0003000/state.json" ] || $V/python -m vidman.cli finetune --init $S1 --data /work/exp/q/data/target --out $R \
     --steps 3000 --seed $k --batch-size 32 --wrist-cameras gripperPOV --ckpt-every 250 --keep-checkpoints 1000 2>&1 | grep -v Warning
}
case "$1" in
  a) one 0; one 2 ;;
  b) one 1 ;;
esac
