#!/usr/bin/env bash
# Extend VidMan stage 2 of the stage-2 study's seed K from 1200 to 3000 steps (resume of a copy; constant LR
# after warm-up, so the continuation is the 3000-step run). The record ran with the code of 9adf9bd.
#   bash experiments/stage2_long/extend.sh Q STUDY OUT K
# Q: a `vidman quickstart` output (data); STUDY: experiments/stage2_study's output (its A, A1, A2 runs);
# OUT: this study's output. Python and source: experiments/env.sh.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$1 STUDY=$2 OUT=$3 K=$4
case "$K" in 0) A=A ;; *) A=A$K ;; esac
S1=$STUDY/A/stage1/m2n2s3/seed0 R=$OUT/vidman/seed$K
if [ ! -d "$R" ]; then
  mkdir -p "$R"; cp -r "$STUDY/$A/runs/vidman/seed$K/." "$R/"
  [ -d "$R/eval" ] && mv "$R/eval" "$R/eval_before_extension"
  [ -f "$R/offline.json" ] && mv "$R/offline.json" "$R/offline_before_extension.json"
fi
[ -f "$R/checkpoints/step-0003000/state.json" ] || $V finetune --init "$S1" --data "$Q/data/target" --out "$R" \
  --steps 3000 --seed "$K" --batch-size 32 --wrist-cameras gripperPOV --ckpt-every 250 --keep-checkpoints 1000
