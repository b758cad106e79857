#!/usr/bin/env bash
# After merge.sh: offline learning curves of both arms (every run, 5 kept checkpoints each; BC for context) into CURVES.
#   bash experiments/stage2_lowviews/after.sh OUT CURVES
set -euo pipefail
source "$(dirname "$0")/../env.sh"
R=$1/runs CURVES=$2
OMP_NUM_THREADS=2 $V curves --out "$CURVES" --no-closed-loop --points 5 \
  VidMan=$R/vidman/seed0 VidMan=$R/vidman/seed1 VidMan=$R/vidman/seed2 \
  "stage 2 from scratch=$R/stage2_only/seed0" "stage 2 from scratch=$R/stage2_only/seed1" "stage 2 from scratch=$R/stage2_only/seed2" \
  "image BC=$R/bc/seed0" "image BC=$R/bc/seed1" "image BC=$R/bc/seed2"
