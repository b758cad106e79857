#!/usr/bin/env bash
# LeRobot's own ACT and diffusion policy, trained by lerobot-train on the quickstart's target demos and
# scored by vidman's evaluator on the same held-out configurations as vidman's runs (issue #25, item 4).
#   bash experiments/lerobot_baselines/run.sh Q OUT POLICY SEED STEPS [EPISODES]
# Q: a `vidman quickstart --budget quick` output (its data/target collection); OUT: any directory;
# POLICY: act | diffusion; STEPS: optimizer steps at batch 8; EPISODES: held-out configurations per
# task (default 10). Resumable: a finished training or evaluation is not redone, and an interrupted
# training resumes from its last checkpoint (SAVE_FREQ, default STEPS, sets how often one is written;
# a longer STEPS than a finished run's continues it). EVAL=0 trains without evaluating. A STEPS whose
# checkpoint a longer run already wrote (SAVE_FREQ) scores that checkpoint: RUN/eval-STEPS.
# LeRobot's environment: LEROBOT_VENV (default: this clone's .venv-lerobot, `bash scripts/setup_env.sh lerobot`).
# The only changes to LeRobot's defaults are what this offline machine forces: no pretrained ResNet
# weights (--policy.pretrained_backbone_weights=null), and so GroupNorm for diffusion
# (--policy.use_group_norm=true), as LeRobot requires without them. DIFFUSION_INFER_STEPS (default 10)
# sets diffusion's denoising steps for the evaluation only (its default, 100 DDPM steps, took 39 s a chunk
# here by issue #25's measurement: about 10 minutes an episode).
set -euo pipefail
Q=$(realpath "$1"); OUT=$(realpath -m "$2"); POLICY=$3; SEED=$4; STEPS=$5; EPISODES=${6:-10}
source "$(dirname "$0")/../env.sh"
LV=${LEROBOT_VENV:-$REPO/.venv-lerobot}
RUN="$OUT/$POLICY/seed$SEED"
CKPT="$RUN/train/checkpoints/$(printf '%06d' "$STEPS")/pretrained_model"
mkdir -p "$RUN"
case "$POLICY" in
  act) extra=(--policy.pretrained_backbone_weights=null) ;;
  diffusion) extra=(--policy.pretrained_backbone_weights=null --policy.use_group_norm=true) ;;
  *) echo "POLICY must be act or diffusion, got $POLICY" >&2; exit 2 ;;
esac
# the episodes vidman trains on (benchmarks/policy_costs.py train_episodes: every 5th episode of each task held out)
TRAIN_EPS=$("$PY" -c 'import json, sys; sys.path.insert(0, sys.argv[1]); from policy_costs import train_episodes
print(json.dumps(train_episodes(sys.argv[2])).replace(" ", ""))' "$REPO/benchmarks" "$Q/data/target")
if [ ! -f "$CKPT/model.safetensors" ]; then
  LAST="$RUN/train/checkpoints/last/pretrained_model/train_config.json"
  common=(--steps="$STEPS" --save_freq="${SAVE_FREQ:-$STEPS}" --log_freq=50 --trackio.enable=false)
  # the allocator, a line of the log before each segment (record.py's training_segments): a preloaded jemalloc
  # speeds LeRobot's diffusion up on a CPU (docs/guide/lerobot.md, "Train LeRobot's policies on a CPU")
  allocator="run.sh allocator: LD_PRELOAD=${LD_PRELOAD:-} MALLOC_CONF=${MALLOC_CONF:-}"
  if [ -f "$LAST" ]; then  # continue the run from its last checkpoint
    echo "$allocator" >> "$RUN/train.log"
    "$LV/bin/lerobot-train" --resume=true --config_path="$LAST" "${common[@]}" >> "$RUN/train.log" 2>&1
  else
    rm -rf "$RUN/train"
    echo "$allocator" > "$RUN/train.log"
    "$LV/bin/lerobot-train" --policy.type="$POLICY" "${extra[@]}" --policy.device=cpu --policy.push_to_hub=false \
      --dataset.repo_id=local/quickstart_target --dataset.root="$Q/data/target" --dataset.episodes="$TRAIN_EPS" --seed="$SEED" \
      --batch_size=8 --num_workers=0 --output_dir="$RUN/train" "${common[@]}" >> "$RUN/train.log" 2>&1
  fi
  "$PY" "$(dirname "$0")/record.py" train-json "$RUN" "$POLICY" "$SEED" "$STEPS"  # the loss curve, steps and seconds
  # a checkpoint's optimizer state is only for resuming (diffusion's: 2.1 GB of its 3.2): keep the last's (KEEP_STATES=1: all)
  [ "${KEEP_STATES:-0}" = 1 ] || "$PY" "$(dirname "$0")/record.py" prune-states "$RUN"
fi
[ "${EVAL:-1}" = 1 ] || exit 0  # EVAL=0: train only
if [ "$POLICY" = diffusion ]; then  # evaluation-time denoising steps (see above)
  "$PY" - "$CKPT/config.json" "${DIFFUSION_INFER_STEPS:-10}" <<'PY'
import json, sys
p, n = sys.argv[1], int(sys.argv[2])
c = json.load(open(p)); c["num_inference_steps"] = n; json.dump(c, open(p, "w"), indent=4)
PY
fi
EV="$RUN/eval-$(printf '%06d' "$STEPS")"  # one evaluation per checkpoint scored (a longer run keeps the earlier ones)
if [ ! -f "$EV/eval.json" ]; then
  PYTHONPATH=$SRC "$LV/bin/python" -m lerobot_policy_vidman.vidman_eval --policy "$CKPT" --data "$Q/data/target" \
    --out "$EV" --seed "$SEED" --episodes-per-task "$EPISODES" --videos-per-task 1 > "$EV.log" 2>&1
fi
tail -1 "$EV.log"
