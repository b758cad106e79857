#!/bin/bash
# image BC with the same views on the same data, for context (not a part of bar 2): each launch.sh process's
# out dir, once that process has exited, gets `--variants bc` for its seed (BC's budget: that seed's VidMan
# wall-clock, ablate's rule)
export PYTHONPATH=/work/wt-lowv2 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
VM=/work/main/.venv/bin/vidman
cd /work/exp
A="--budget ablate --variants bc --seeds 1 --workers 1 --shift-views 8 --shift-pad 4"
k=0
for o in low2 low2B low2C; do
  (while pgrep -f "[a]blate --out $o --budget ablate --variants vidman,stage2_only" > /dev/null; do sleep 15; done
   $VM ablate --out $o $A --first-seed $k > low2_bc_$o.log 2>&1) &
  k=$((k + 1))
done
wait
echo "bc done $(date)"
