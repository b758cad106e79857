#!/usr/bin/env bash
# Stage 2 from scratch scored in closed loop at its step 2000 (two-stage's stage-2 steps), the same configurations,
# three processes at once; each seed's log goes to OUT/stage2_only_step2000_K.log.
#   bash experiments/stage2_lowviews/s2k.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$1 pids=()
for k in 0 1 2; do
  $V eval metaworld "$OUT/runs/stage2_only/seed$k" --checkpoint 2000 --episodes-per-task 10 --seed $k --workers 1 \
    --max-steps 300 > "$OUT/stage2_only_step2000_$k.log" 2>&1 & pids+=($!)
done
status=0; for p in "${pids[@]}"; do wait "$p" || status=1; done; exit $status
