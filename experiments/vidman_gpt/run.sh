#!/usr/bin/env bash
# VidMan-GPT against VidMan on the quickstart's target tasks (issue #29 item 3): `vidman ablate` at the
# quickstart's budget with the variants vidman (video diffusion over the n future frames) and gpt
# (frame-causal next-frame prediction, models/gpt.py), 3 seeds, one process of one torch thread,
# resumable (re-run the same command after an interrupt). Both variants share one VAE, the text encoder,
# the token grid, the data and the budgets (1000 stage-1 + 1200 stage-2 steps at batch 32); each seed
# trains its own stage 1 of each backbone and evaluates on its own held-out configurations.
#   bash experiments/vidman_gpt/run.sh Q OUT     Q: a `vidman quickstart` output (its data phases suffice)
# OUT/results.md is the table. Python and source: experiments/env.sh.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$(realpath "$1"); OUT=$(realpath -m "$2")
mkdir -p "$OUT/data"
ln -sfn "$Q/data/target" "$OUT/data/target"; ln -sfn "$Q/data/pretrain" "$OUT/data/pretrain"
[ -f "$OUT/phases.json" ] || "$PY" - "$Q/phases.json" "$OUT/phases.json" <<'PY'
import json, sys
done = json.load(open(sys.argv[1]))
json.dump({k: v for k, v in done.items() if k in ("collect target demos", "collect pretraining videos")},
          open(sys.argv[2], "w"), indent=2)
PY
exec $V ablate --out "$OUT" --budget quick --variants vidman,gpt --seeds 3 --workers 1
