#!/usr/bin/env bash
# Continue one seed's stage 2 of run.sh (stage 1 and stage 2 with 8 shifted views, 3000 steps) to 6000 steps:
# a resume from a copy of its step-3000 checkpoint (constant LR after the same 100-step warm-up, so the
# continuation is the 6000-step run), then the offline and closed-loop scores of run.sh.
#   bash experiments/stage2_s1views/extend.sh Q OUT K
set -euo pipefail
Q=$1 OUT=$2 K=$3 N=6000
source "$(dirname "$0")/../env.sh"
FROM=$OUT/vidman-s1v8/seed$K R=$OUT/vidman-s1v8-$N/seed$K
if [ ! -d "$R" ]; then
  mkdir -p "$R/checkpoints"; cp -r "$FROM/run.json" "$FROM/metrics.jsonl" "$R/"; cp -r "$FROM/checkpoints/step-0003000" "$R/checkpoints/"
  echo "copied from ../../vidman-s1v8/seed$K (its step-3000 checkpoint), continued to $N steps" > "$R/CONTINUED.txt"
fi
$V finetune --init "$OUT/stage1-v8" --data "$Q/data/target" --out "$R" --steps $N --seed "$K" --batch-size 32 \
  --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 --shift-views 8 --shift-pad 4
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300
