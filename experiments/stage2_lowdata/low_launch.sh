#!/bin/bash
# #15 low-data profile, after low_prep.py: vidman (seeds 0-2) | stage2_only seeds 0-1 | stage2_only seed 2,
# each one torch thread, separate --out dirs sharing the data and VAE (code of b69c45d, worktree /work/wt-low)
export PYTHONPATH=/work/wt-low MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
VM=/work/main/.venv/bin/vidman
cd /work/exp
while pgrep -f "[l]ow_prep.py" > /dev/null; do sleep 10; done
grep -q "train VAE" low/phases.json || { echo "prep failed"; exit 1; }
echo "prep done $(date)"
for d in lowB lowC; do
  mkdir -p $d/data; cp low/profile.json low/phases.json $d/
  ln -sfn /work/exp/low/data/target $d/data/target; ln -sfn /work/exp/low/data/pretrain $d/data/pretrain; ln -sfn /work/exp/low/vae $d/vae
done
$VM ablate --out low --budget ablate --variants vidman --seeds 3 --workers 1 > low_A.log 2>&1 &
$VM ablate --out lowB --budget ablate --variants stage2_only --seeds 2 --workers 1 > low_B.log 2>&1 &
$VM ablate --out lowC --budget ablate --variants stage2_only --seeds 1 --first-seed 2 --workers 1 > low_C.log 2>&1 &
wait
echo "all done $(date)"
