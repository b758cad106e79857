#!/bin/bash
# #15 bar 2 with shifted views, after prep.py: three `vidman ablate --budget ablate --shift-views 8` processes,
# one seed each (vidman, then stage2_only), one torch thread each, in separate --out dirs whose data and VAE
# are links to prep.py's (code of 5a6fd6f, worktree /work/wt-lowv2).
export PYTHONPATH=/work/wt-lowv2 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
VM=/work/main/.venv/bin/vidman
cd /work/exp
while pgrep -f "[p]rep_lowv.py" > /dev/null; do sleep 10; done
grep -q "train VAE" low2/phases.json || { echo "prep failed"; exit 1; }
echo "prep done $(date)"
for d in low2B low2C; do
  mkdir -p $d/data; cp low2/profile.json low2/phases.json $d/
  ln -sfn /work/exp/low2/data/target $d/data/target; ln -sfn /work/exp/low2/data/pretrain $d/data/pretrain; ln -sfn /work/exp/low2/vae $d/vae
done
A="--budget ablate --variants vidman,stage2_only --seeds 1 --workers 1 --shift-views 8 --shift-pad 4"
$VM ablate --out low2 $A > low2_A.log 2>&1 &
sleep 240  # the first process encodes the shared views; the others then find them in the cache
$VM ablate --out low2B $A --first-seed 1 > low2_B.log 2>&1 &
$VM ablate --out low2C $A --first-seed 2 > low2_C.log 2>&1 &
wait
echo "all done $(date)"
