#!/usr/bin/env bash
# Shifted views in stage 1 too (docs/results/stage2.md, "Shifted views in stage 1 too"): the
# quickstart's 1000-step seed-0 stage 1 re-trained with the 8 shifted views stage 2 takes, then
# stage 2 with those views for 3000 steps per seed (checkpoints 1200 and 2000 kept and scored).
#   bash experiments/stage2_s1views/run.sh Q OUT stage1          train the shifted-view stage 1 (OUT/stage1-v8; S1STEPS=5000: OUT/stage1-v8-5000)
#   bash experiments/stage2_s1views/run.sh Q OUT stage2 K        stage 2 of seed K on it, then offline and closed-loop scores
#   bash experiments/stage2_s1views/run.sh Q OUT eval K STEP     score seed K's kept checkpoint STEP (closed loop)
# Q: a `vidman quickstart` output (its data and VAE); OUT: this study's output. Resumable.
set -euo pipefail
Q=$1 OUT=$2 PART=$3 K=${4:-0} VIEWS=8 PAD=4 S1STEPS=${S1STEPS:-1000}
source "$(dirname "$0")/../env.sh"
TAG=v$VIEWS$([ "$S1STEPS" = 1000 ] || echo "-$S1STEPS")
S1=$OUT/stage1-$TAG R=$OUT/vidman-s1$TAG/seed$K
case "$PART" in
  stage1) [ -f "$S1/model/config.json" ] || $V pretrain --data "$Q/data/target" "$Q/data/pretrain" --vae "$Q/vae" --out "$S1" \
            --steps "$S1STEPS" --seed 0 --batch-size 32 --history 2 --future 2 --interval 3 --cameras corner --ckpt-every 250 \
            --shift-views $VIEWS --shift-pad $PAD
          for M in "$S1" "$Q/stage1"; do  # the shifted-view stage 1 and the quickstart's, on the same windows
            [ -d "$OUT/vp_mean_$(basename "$M")" ] || $V predict-video "$M" --data "$Q/data/target" --samples 24 --steps 1 \
              --out "$OUT/vp_mean_$(basename "$M")"
          done ;;
  stage2) $V finetune --init "$S1" --data "$Q/data/target" --out "$R" --steps 3000 --seed "$K" --batch-size 32 \
            --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 --shift-views $VIEWS --shift-pad $PAD
          [ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
          [ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300 ;;
  eval) $V eval metaworld "$R" --checkpoint "$5" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300 ;;
esac
