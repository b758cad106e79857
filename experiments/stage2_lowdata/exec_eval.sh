#!/usr/bin/env bash
# Closed-loop success of the long study's final VidMan (1000 + 3000) and BC (17742 steps) runs, seeds 0-2, under
# other receding horizons: 1, 3 (the default) and 10 actions executed per chunk. The record ran with the code
# of e0fdd73 (which added --n-action-steps).
#   bash experiments/stage2_lowdata/exec_eval.sh LONG      (LONG: experiments/stage2_long's output)
set -euo pipefail
source "$(dirname "$0")/../env.sh"
LONG=$1
for n in 1 3 10; do for k in 0 1 2; do for kind in vidman bc; do
  R=$LONG/$kind/seed$k
  [ -f "$R/eval_n$n/eval.json" ] && continue
  echo "== $kind seed$k n=$n $(date +%T)"
  $V eval metaworld "$R" --episodes-per-task 10 --seed $k --workers 1 --max-steps 300 --n-action-steps $n | tail -1
done; done; done
echo "done $(date)"
