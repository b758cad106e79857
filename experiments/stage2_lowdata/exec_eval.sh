#!/bin/bash
# #15: closed-loop success of the long study's final VidMan (1000+3000) and BC (17742 steps) runs, seeds 0-2,
# under other receding horizons (code of e0fdd73, worktree /work/wt-ev; one torch thread)
export PYTHONPATH=/work/wt-ev MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
VM=/work/main/.venv/bin/vidman
for n in 1 3 10; do for k in 0 1 2; do for kind in vidman bc; do
  R=/work/exp/long/$kind/seed$k
  [ -f $R/eval_n$n/eval.json ] && continue
  echo "== $kind seed$k n=$n $(date +%T)"
  $VM eval metaworld $R --episodes-per-task 10 --seed $k --workers 1 --max-steps 300 --n-action-steps $n | tail -1
done; done; done
echo "done $(date)"
