#!/usr/bin/env bash
# Finer observation tokens on the quickstart's tasks (docs/results/stage2.md, "Finer observation tokens"):
# the long study's recipe (stage 1 1000 steps, seed 0's shared; stage 2 3000 steps per seed) with
# --token-grid 8 (patch 1: 8 x 8 tokens a 64 px frame, against the tiny preset's 4 x 4).
#   bash experiments/stage2_tokens/run.sh Q OUT stage1|stage2 K|eval K [STEP]|evalbc K STEP
# Q: a `vidman quickstart` output (data and VAE); OUT: this study's output. Python and source: experiments/env.sh
# (the record ran with the code of 48f7961).
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$1 OUT=$2 PART=$3
S1=$OUT/stage1/seed0
case "$PART" in
  stage1) $V pretrain --data "$Q/data/target" "$Q/data/pretrain" --vae "$Q/vae" --out "$S1" --steps 1000 --seed 0 \
            --batch-size 32 --history 2 --future 2 --interval 3 --cameras corner --ckpt-every 250 --token-grid 8 ;;
  stage2) K=$4; $V finetune --init "$S1" --data "$Q/data/target" --out "$OUT/vidman/seed$K" --steps 3000 --seed "$K" \
            --batch-size 32 --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 ;;
  eval) K=$4; R=$OUT/vidman/seed$K; STEP=${5:-}
        $V eval offline "$R" --seed "$K" ${STEP:+--checkpoint $STEP}
        $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300 ${STEP:+--checkpoint $STEP} ;;
  evalbc) K=$4; R=$OUT/bc/seed$K; STEP=$5  # the image-BC run extend_bc.py continued, at its checkpoint STEP
        $V eval offline "$R" --seed "$K" --checkpoint "$STEP"
        $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300 --checkpoint "$STEP" ;;
esac
