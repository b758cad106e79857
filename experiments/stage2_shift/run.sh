#!/usr/bin/env bash
# Image augmentation by shifted views on the quickstart's tasks and budget (docs/results/stage2.md,
# "Shifted views"): VidMan's stage 2 (1200 steps from the quickstart's 1000-step stage 1, shared) and
# image BC (9500 steps, equal compute), each with and without the same 8 shifted views (at most 4 px).
# Code: a frozen worktree W of the commit named in the docs (git worktree add --detach W REV).
#   bash run.sh W Q OUT vidman|bc K VIEWS      train and evaluate one arm (VIEWS 0: no augmentation)
# Q: a `vidman quickstart` output (its data, VAE and stage 1); OUT: this study's output. Resumable.
set -euo pipefail
W=$1 Q=$2 OUT=$3 ARM=$4 K=$5 VIEWS=$6 PAD=4
export PYTHONPATH=$W MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
PY=/work/main/.venv/bin/python V="/work/main/.venv/bin/python -m vidman.cli"
R=$OUT/$ARM-v$VIEWS/seed$K
case "$ARM" in
  vidman) $V finetune --init "$Q/stage1" --data "$Q/data/target" --out "$R" --steps 1200 --seed "$K" --batch-size 32 \
            --wrist-cameras gripperPOV --ckpt-every 200 --keep-checkpoints 1000 --shift-views "$VIEWS" --shift-pad $PAD ;;
  bc) [ -f "$R/model/config.json" ] || $PY "$W/scripts/stage2_shift/bc.py" "$Q/data/target" "$R" "$K" 9500 "$VIEWS" $PAD ;;
esac
[ -f "$R/offline.json" ] || $V eval offline "$R" --seed "$K"
[ -f "$R/eval/eval.json" ] || $V eval metaworld "$R" --episodes-per-task 10 --seed "$K" --workers 1 --max-steps 300
