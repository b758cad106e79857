#!/usr/bin/env bash
# Image augmentation by shifted views on the quickstart's tasks and budget (docs/results/augmentation.md):
# VidMan's stage 2 (1200 steps from the quickstart's 1000-step stage 1, shared) and image BC (9500 steps,
# equal compute), each with and without the same 8 shifted views (at most 4 px).
#   bash experiments/stage2_shift/run.sh Q OUT vidman|bc K VIEWS [STEPS]
# Q: a `vidman quickstart` output (its data, VAE and stage 1); OUT: this study's output (any directory);
# K: the seed; VIEWS: 8, or 0 for no augmentation; STEPS: the training steps (default 1200 for vidman,
# 9500 for bc; a smaller number is a quick check, not the record). EPISODES (default 10): held-out episodes
# per task. Resumable: a finished run or score is skipped. Python and source: experiments/env.sh.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$1 OUT=$2 ARM=$3 K=$4 VIEWS=$5 PAD=4 EPISODES=${EPISODES:-10}
case "$ARM" in vidman) STEPS=${6:-1200} ;; bc) STEPS=${6:-9500} ;; *) echo "error: ARM is vidman or bc, not $ARM" >&2; exit 2 ;; esac
R=$OUT/$ARM-v$VIEWS/seed$K
[ "$STEPS" = 1200 ] || [ "$STEPS" = 9500 ] || R=$OUT/$ARM-v$VIEWS-$STEPS/seed$K
case "$ARM" in
  vidman) $V finetune --init "$Q/stage1" --data "$Q/data/target" --out "$R" --steps "$STEPS" --seed "$K" --batch-size 32 \
            --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 --shift-views "$VIEWS" --shift-pad $PAD ;;
  bc) [ -f "$R/model/config.json" ] || "$PY" "$EXP/stage2_shift/bc.py" "$Q/data/target" "$R" "$K" "$STEPS" "$VIEWS" $PAD ;;
esac
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task "$EPISODES" --seed "$K" --workers 1 --max-steps 300
echo "scores: $R/offline.json $R/eval/eval.json"
