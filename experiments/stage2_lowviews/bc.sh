#!/usr/bin/env bash
# Image BC with the same views on the same data, for context: after launch.sh has returned, each of its output
# directories gets `--variants bc` for its seed (BC's budget: that seed's VidMan wall-clock, ablate's rule).
#   bash experiments/stage2_lowviews/bc.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$(realpath -m "$1")
A="--budget ablate --variants bc --seeds 1 --workers 1 --shift-views 8 --shift-pad 4"
pids=() k=0
for o in "$OUT" "${OUT}_B" "${OUT}_C"; do
  $V ablate --out "$o" $A --first-seed $k > "$OUT.bc$k.log" 2>&1 & pids+=($!)
  k=$((k + 1))
done
status=0; for p in "${pids[@]}"; do wait "$p" || status=1; done
echo "bc done $(date)"; exit $status
