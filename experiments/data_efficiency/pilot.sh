#!/usr/bin/env bash
# Issue #29's pilot: which 4 Meta-World tasks the data-efficiency study uses, chosen by image BC alone,
# before any VidMan run of the study.
#   bash experiments/data_efficiency/pilot.sh OUT
# 12 candidate tasks: MT50 tasks whose scripted expert is reliable (docs/METHOD.md section 7) and that are
# not the easy contact tasks a small BC solves in a few epochs (drawer, button, window): assembly,
# basketball, bin-picking, box-close, coffee-push, door-open, hammer, peg-insert-side, pick-place, push,
# shelf-place, sweep-into. One image-BC model on 5 demos of each (all 5 trained on), the study's BC
# settings (corner + gripperPOV at 64 px, 8 shifted views of at most 4 px, 6000 steps at batch 32, seed 0),
# scored on 30 held-out configurations a task, 300-step limit.
# The rule, fixed before the pilot ran (choose.py): the tasks whose BC success lies in [0.2, 0.8], nearest
# 0.5 first (ties: task name); fewer than 4 inside the band are filled by the nearest outside it, and
# choice.json says so. Resumable: finished steps are skipped. Python and source: experiments/env.sh.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$1
TASKS=assembly-v3,basketball-v3,bin-picking-v3,box-close-v3,coffee-push-v3,door-open-v3,hammer-v3,peg-insert-side-v3,pick-place-v3,push-v3,shelf-place-v3,sweep-into-v3
mkdir -p "$OUT"
if ! grep -q '"complete": true' "$OUT/data/meta/vidman_collection.json" 2>/dev/null; then
  $V collect metaworld --tasks $TASKS --episodes-per-task 5 --cameras corner,gripperPOV --image-size 64 --seed 0 \
    --max-steps 300 --workers 1 --out "$OUT/data"
fi
[ -f "$OUT/bc/model/config.json" ] || $V train-bc --data "$OUT/data" --out "$OUT/bc" --steps 6000 --seed 0 --batch-size 32 \
  --val-every 0 --cameras corner --wrist-cameras gripperPOV --shift-views 8 --shift-pad 4 --keep-checkpoints 1
[ -f "$OUT/bc/eval/eval.json" ] || $V eval metaworld "$OUT/bc" --episodes-per-task 30 --seed 0 --workers 1 --max-steps 300 \
  --videos-per-task 1
"$PY" "$EXP/data_efficiency/choose.py" "$OUT/bc/eval/eval.json" "$OUT/choice.json"
