#!/usr/bin/env bash
# The stage-2 study (docs/results/vidman_vs_bc.md, docs/results/stage2_choices.md; issue #15), on a 2-core CPU: two processes of one
# torch thread each, resumable (re-run the same command after an interrupt).
#   A: VidMan (two-stage) and image BC at VidMan's wall-clock, 3 seeds (vidman ablate). Seed 0 trains
#      stage 1; seeds 1 and 2 run in processes of their own (A1, A2) that share seed 0's stage 1
#      (each seed re-trains stage 2 and BC, and evaluates on its own seed); `merge` then links
#      them into A and writes the 3-seed table. BC's budget is always stage 1 + stage 2 seconds.
#   B: stage 2 from scratch (2200 steps) and no_adapter (1200 steps), seed 0; then the mechanism
#      runs, 500 steps each from A's seed-0 stage 1: the defaults, gates closed (Flamingo), the
#      paper's inverse-sqrt LR, and wrist history frames (short runs: the question is how fast
#      stage 2 starts learning; 500 steps and 5 episodes per task also fit this machine's budget)
# Both reuse one quickstart data directory (demos, pretraining videos, VAE): Q=a `vidman quickstart`
# output, or the data phases of one.
#   bash experiments/stage2_study/run.sh Q OUT [A|B|seeds|merge|all]   (all = A, B and seeds; then merge)
# OUT: any directory. Python and source: experiments/env.sh (the record ran with the code of 89c1696).
set -euo pipefail
source "$(dirname "$0")/../env.sh"
Q=$(realpath "$1"); OUT=$(realpath -m "$2"); PART=${3:-all}
for d in A B A1 A2; do
  mkdir -p "$OUT/$d/data"
  ln -sfn "$Q/data/target" "$OUT/$d/data/target"; ln -sfn "$Q/data/pretrain" "$OUT/$d/data/pretrain"; ln -sfn "$Q/vae" "$OUT/$d/vae"
  [ -f "$OUT/$d/phases.json" ] || "$PY" - "$Q/phases.json" "$OUT/$d/phases.json" <<'PY'
import json, sys
done = json.load(open(sys.argv[1]))
json.dump({k: v for k, v in done.items() if k in ("collect target demos", "collect pretraining videos", "train VAE")},
          open(sys.argv[2], "w"), indent=2)
PY
done
ln -sfn "$OUT/A/stage1" "$OUT/B/stage1"

S1="$OUT/A/stage1/m2n2s3/seed0"
share_stage1() {  # A's seed-0 stage 1 as seed K's, in directory D
  local D=$1 K=$2
  while [ ! -f "$S1/model/config.json" ]; do sleep 30; done
  mkdir -p "$OUT/$D/stage1/m2n2s3"; ln -sfn "$S1" "$OUT/$D/stage1/m2n2s3/seed$K"
  "$PY" - "$OUT/A/phases.json" "$OUT/$D/phases.json" "$K" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
b[f"stage 1 m2n2s3/seed{sys.argv[3]}"] = a["stage 1 m2n2s3/seed0"]
json.dump(b, open(sys.argv[2], "w"), indent=2)
PY
}
if [ "$PART" = merge ]; then
  "$PY" - "$OUT" <<'PY'
import json, os, sys
from pathlib import Path
out = Path(sys.argv[1]); a = json.loads((out / "A" / "phases.json").read_text())
for d, k in (("A1", 1), ("A2", 2)):
    for v in ("vidman", "bc"):
        link = out / "A" / "runs" / v / f"seed{k}"
        if not link.exists():
            link.symlink_to(out / d / "runs" / v / f"seed{k}")
    a.update({p: r for p, r in json.loads((out / d / "phases.json").read_text()).items() if p not in a})
(out / "A" / "phases.json").write_text(json.dumps(a, indent=2))
PY
  exec $V ablate --out "$OUT/A" --budget quick --variants vidman,bc --seeds 3 --workers 1
fi
case "$PART" in A|all) $V ablate --out "$OUT/A" --budget quick --variants vidman,bc --seeds 1 --workers 1 > "$OUT/A.log" 2>&1 & ;; esac
case "$PART" in seeds|all)
  for K in 1 2; do
    ( share_stage1 "A$K" "$K"
      $V ablate --out "$OUT/A$K" --budget quick --variants vidman,bc --seeds 1 --first-seed "$K" --workers 1
    ) > "$OUT/A$K.log" 2>&1 &
  done ;;
esac
case "$PART" in B|all) (
  $V ablate --out "$OUT/B" --budget quick --variants stage2_only --seeds 1 --workers 1
  while [ ! -f "$S1/model/config.json" ]; do sleep 30; done
  "$PY" - "$OUT/A/phases.json" "$OUT/B/phases.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:])
b.update({k: v for k, v in a.items() if k.startswith("stage 1 ")})  # A's stage 1, shared through the symlink
json.dump(b, open(sys.argv[2], "w"), indent=2)
PY
  $V ablate --out "$OUT/B" --budget quick --variants no_adapter --seeds 1 --workers 1
  for m in "defaults" "gates_closed --gate-init 0" "inverse_sqrt --schedule inverse_sqrt" "wrist_history --wrist-history"; do
    set -- $m; name=$1; shift
    R="$OUT/B/mechanism/$name"
    [ -f "$R/eval/eval.json" ] && continue
    $V finetune --init "$S1" --data "$Q/data/target" --out "$R" --steps 500 --seed 0 --batch-size 32 \
      --wrist-cameras gripperPOV --ckpt-every 250 --keep-checkpoints 1000 "$@"
    $V eval offline "$R" --seed 0
    $V eval metaworld "$R" --episodes-per-task 5 --seed 0 --workers 1 --max-steps 300
  done
) > "$OUT/B.log" 2>&1 & ;; esac
wait
