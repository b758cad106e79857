#!/usr/bin/env bash
# The low-data profile with 8 shifted views, split over three `vidman ablate --shift-views 8` processes of one
# torch thread each, one seed each (vidman, then stage2_only): seed 0 in OUT, seeds 1 and 2 in OUT_B and OUT_C,
# whose data and VAE are links to OUT's (prep.py, run first, here). The first process encodes the shifted views
# into the shared latent cache; the others start 240 s later and wait on its lock.
#   bash experiments/stage2_lowviews/launch.sh OUT      then bc.sh OUT, merge.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$(realpath -m "$1")
OMP_NUM_THREADS=2 "$PY" "$EXP/stage2_lowviews/prep.py" "$OUT"
grep -q "train VAE" "$OUT/phases.json" || { echo "error: the shared phases did not finish" >&2; exit 1; }
for d in B C; do
  mkdir -p "${OUT}_$d/data"; cp "$OUT/profile.json" "$OUT/phases.json" "${OUT}_$d/"
  ln -sfn "$OUT/data/target" "${OUT}_$d/data/target"; ln -sfn "$OUT/data/pretrain" "${OUT}_$d/data/pretrain"; ln -sfn "$OUT/vae" "${OUT}_$d/vae"
done
A="--budget ablate --variants vidman,stage2_only --seeds 1 --workers 1 --shift-views 8 --shift-pad 4"
pids=()
$V ablate --out "$OUT" $A > "$OUT.A.log" 2>&1 & pids+=($!)
sleep 240
$V ablate --out "${OUT}_B" $A --first-seed 1 > "$OUT.B.log" 2>&1 & pids+=($!)
$V ablate --out "${OUT}_C" $A --first-seed 2 > "$OUT.C.log" 2>&1 & pids+=($!)
status=0; for p in "${pids[@]}"; do wait "$p" || status=1; done
echo "all done $(date)"; exit $status
