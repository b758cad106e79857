#!/usr/bin/env bash
# Continue one seed's shifted-views runs of run.sh (8 views) to the long study's budget: VidMan's stage 2 from
# 1200 to 3000 steps, image BC from 9500 to 17742 steps (its equal compute for 1000 + 3000,
# docs/results/equal_compute.md). Both resume from a copy of the 1200 / 9500-step run (constant LR after the
# warm-up, which is 100 steps in both lengths, so the continuation is the longer run), then score as run.sh does.
#   bash experiments/stage2_shift/extend.sh Q OUT vidman|bc K
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$1 OUT=$2 ARM=$3 K=$4
case "$ARM" in vidman) N=3000 ;; bc) N=17742 ;; *) echo "error: ARM is vidman or bc, not $ARM" >&2; exit 2 ;; esac
SRC_RUN=$OUT/$ARM-v8/seed$K R=$OUT/$ARM-v8-$N/seed$K
if [ ! -d "$R" ]; then
  mkdir -p "$R"; cp -r "$SRC_RUN/run.json" "$SRC_RUN/metrics.jsonl" "$SRC_RUN/checkpoints" "$R/"
  echo "copied from ../../$ARM-v8/seed$K (its last checkpoint), continued to $N steps" > "$R/CONTINUED.txt"
fi
case "$ARM" in
  vidman) $V finetune --init "$Q/stage1" --data "$Q/data/target" --out "$R" --steps 3000 --seed "$K" --batch-size 32 \
            --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 --shift-views 8 --shift-pad 4 ;;
  bc) [ -f "$R/model/config.json" ] || "$PY" "$EXP/stage2_shift/bc.py" "$Q/data/target" "$R" "$K" 17742 8 4 ;;
esac
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300
