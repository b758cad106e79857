#!/usr/bin/env bash
# After the low-data runs: offline learning curves of both arms (every run, 5 kept checkpoints each) into
# CURVES, and stage 2 from scratch scored in closed loop at its step 2000 (the two-stage runs' stage-2 steps).
#   bash experiments/stage2_lowdata/low_after.sh OUT CURVES
set -euo pipefail
source "$(dirname "$0")/../env.sh"
R=$1/runs CURVES=$2
$V curves --out "$CURVES" --no-closed-loop --points 5 \
  VidMan=$R/vidman/seed0 VidMan=$R/vidman/seed1 VidMan=$R/vidman/seed2 \
  "stage 2 from scratch=$R/stage2_only/seed0" "stage 2 from scratch=$R/stage2_only/seed1" "stage 2 from scratch=$R/stage2_only/seed2"
for k in 0 1 2; do
  $V eval metaworld "$R/stage2_only/seed$k" --checkpoint 2000 --episodes-per-task 10 --seed $k --workers 2 --max-steps 300 | tail -12
done
