#!/usr/bin/env bash
# Stage 2 from scratch (no video pretraining) with the 8 shifted views, for 4000 steps: the same total
# optimizer steps as the two-stage 1000 + 3000 rows (docs/results/stage2.md, "Shifted views in stage 1 too").
#   bash experiments/stage2_s1views/scratch.sh Q OUT K
set -euo pipefail
Q=$1 OUT=$2 K=$3
source "$(dirname "$0")/../env.sh"
R=$OUT/scratch-v8-4000/seed$K
$V finetune --vae "$Q/vae" --data "$Q/data/target" --out "$R" --steps 4000 --seed "$K" --batch-size 32 \
  --history 2 --future 2 --interval 3 --cameras corner --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 \
  --shift-views 8 --shift-pad 4
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300
