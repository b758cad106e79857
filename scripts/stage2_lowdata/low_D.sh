#!/bin/bash
# vidman seed 2 of the low-data profile in its own --out (lowD); stop the A process once its seed 1 is scored
export PYTHONPATH=/work/wt-low MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
cd /work/exp
(while ! grep -q '"vidman/seed1: closed loop"' low/phases.json; do sleep 15; done; pkill -f "ablate --out low --budget"; echo "A stopped $(date)") &
/work/main/.venv/bin/vidman ablate --out lowD --budget ablate --variants vidman --seeds 1 --first-seed 2 --workers 1 > low_D.log 2>&1
echo "D done $(date)"
wait
