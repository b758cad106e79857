#!/usr/bin/env bash
# The low-data profile split over four `vidman ablate` processes of one torch thread each: vidman seeds 0-1 in
# OUT, vidman seed 2 in OUT_D, stage2_only seeds 0-1 in OUT_B, stage2_only seed 2 in OUT_C. Each split directory's
# data and VAE are links to OUT's (low_prep.py, run first, here), so no two processes write one phases.json.
#   bash experiments/stage2_lowdata/low_launch.sh OUT        then low_merge.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$(realpath -m "$1")
OMP_NUM_THREADS=2 "$PY" "$EXP/stage2_lowdata/low_prep.py" "$OUT"
grep -q "train VAE" "$OUT/phases.json" || { echo "error: the shared phases did not finish" >&2; exit 1; }
for d in B C D; do
  mkdir -p "${OUT}_$d/data"; cp "$OUT/profile.json" "$OUT/phases.json" "${OUT}_$d/"
  ln -sfn "$OUT/data/target" "${OUT}_$d/data/target"; ln -sfn "$OUT/data/pretrain" "${OUT}_$d/data/pretrain"; ln -sfn "$OUT/vae" "${OUT}_$d/vae"
done
pids=()
$V ablate --out "$OUT" --budget ablate --variants vidman --seeds 2 --workers 1 > "$OUT.A.log" 2>&1 & pids+=($!)
$V ablate --out "${OUT}_D" --budget ablate --variants vidman --seeds 1 --first-seed 2 --workers 1 > "$OUT.D.log" 2>&1 & pids+=($!)
$V ablate --out "${OUT}_B" --budget ablate --variants stage2_only --seeds 2 --workers 1 > "$OUT.B.log" 2>&1 & pids+=($!)
$V ablate --out "${OUT}_C" --budget ablate --variants stage2_only --seeds 1 --first-seed 2 --workers 1 > "$OUT.C.log" 2>&1 & pids+=($!)
status=0; for p in "${pids[@]}"; do wait "$p" || status=1; done
echo "all done $(date)"; exit $status
