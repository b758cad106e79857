#!/usr/bin/env bash
# Merge the split runs (bc.sh's too) into OUT and write its results.{md,json,html} (every phase is done).
#   bash experiments/stage2_lowviews/merge.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$(realpath -m "$1")
for k in 1 2; do
  o=$([ $k = 1 ] && echo "${OUT}_B" || echo "${OUT}_C")
  mkdir -p "$OUT/runs/vidman" "$OUT/runs/stage2_only" "$OUT/runs/bc" "$OUT/stage1/m2n2s3"
  for v in vidman stage2_only bc; do ln -sfn "$o/runs/$v/seed$k" "$OUT/runs/$v/seed$k"; done
  ln -sfn "$o/stage1/m2n2s3/seed$k" "$OUT/stage1/m2n2s3/seed$k"
done
"$PY" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
d = json.load(open(f"{out}/phases.json"))
for o in ("B", "C"):
    for k, v in json.load(open(f"{out}_{o}/phases.json")).items():
        if "seed" in k:
            d[k] = v
json.dump(d, open(f"{out}/phases.json", "w"), indent=2, default=str)
print(sorted(d))
PY
$V ablate --out "$OUT" --budget ablate --variants vidman,stage2_only,bc --seeds 3 --workers 1 --shift-views 8 --shift-pad 4
