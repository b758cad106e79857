#!/usr/bin/env bash
# Merge low_launch.sh's split runs into OUT and write its results.{md,json,html} (every phase is done, so
# `vidman ablate` only scores and tabulates).
#   bash experiments/stage2_lowdata/low_merge.sh OUT
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=$(realpath -m "$1")
mkdir -p "$OUT/runs/stage2_only" "$OUT/runs/vidman" "$OUT/stage1/m2n2s3"
ln -sfn "${OUT}_B/runs/stage2_only/seed0" "$OUT/runs/stage2_only/seed0"
ln -sfn "${OUT}_B/runs/stage2_only/seed1" "$OUT/runs/stage2_only/seed1"
ln -sfn "${OUT}_C/runs/stage2_only/seed2" "$OUT/runs/stage2_only/seed2"
ln -sfn "${OUT}_D/runs/vidman/seed2" "$OUT/runs/vidman/seed2"
ln -sfn "${OUT}_D/stage1/m2n2s3/seed2" "$OUT/stage1/m2n2s3/seed2"
"$PY" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
d = json.load(open(f"{out}/phases.json"))
for o in ("B", "C", "D"):
    for k, v in json.load(open(f"{out}_{o}/phases.json")).items():
        if "seed" in k:
            d[k] = v
json.dump(d, open(f"{out}/phases.json", "w"), indent=2, default=str)
print(sorted(d))
PY
$V ablate --out "$OUT" --budget ablate --variants vidman,stage2_only --seeds 3 --workers 1
