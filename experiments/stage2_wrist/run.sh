#!/usr/bin/env bash
# Finer wrist-camera tokens (docs/results/stage2.md, "Finer wrist tokens"): the shifted-views study's
# VidMan (a 1000-step stage 1, stage 2 with 8 shifted views for 3000 steps) with `--wrist-token-grid 8`,
# 64 gripperPOV tokens a frame instead of 16; the backbone keeps 4 x 4 tokens.
#   bash experiments/stage2_wrist/run.sh Q OUT K [S1]    stage 2 of seed K, then offline and closed-loop scores (final and step 1200)
# Q: a `vidman quickstart` output (its data, VAE and stage 1); S1: the stage 1 to start from (default: the
# quickstart's, Q/stage1; the run goes to OUT/vidman-v8-wrist8), or the stage-1 shifted-views study's
# (experiments/stage2_s1views: its stage1-v8; the run goes to OUT/vidman-s1v8-wrist8). OUT: this study's output. Resumable. Python and source: experiments/env.sh
# (the record ran with the code of 4339dcd).
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$1 OUT=$2 K=$3 S1=${4:-$1/stage1}
if [ "$S1" = "$Q/stage1" ]; then R=$OUT/vidman-v8-wrist8/seed$K; else R=$OUT/vidman-s1v8-wrist8/seed$K; fi
$V finetune --init "$S1" --data "$Q/data/target" --out "$R" --steps 3000 --seed "$K" --batch-size 32 \
  --wrist-cameras gripperPOV --wrist-token-grid 8 --ckpt-every 200 --keep-checkpoints 1000 --shift-views 8 --shift-pad 4
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300
[ -f "$R/curve/step-0001200/eval/eval.json" ] || $V eval metaworld "$R" --checkpoint 1200 --episodes-per-task 10 --seed "$K" \
  --workers 1 --max-steps 300
