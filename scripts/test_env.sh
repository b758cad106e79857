#!/usr/bin/env bash
# The test suite in one of scripts/setup_env.sh's environments: the default suite plus the tests
# marked `lerobot` (LeRobot's own tools on vidman's plugin; they skip where lerobot is absent).
#   bash scripts/test_env.sh lerobot|lerobot-0.6.1|py3.13 [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
name="${1:?usage: scripts/test_env.sh lerobot|lerobot-0.6.1|py3.13 [pytest args]}"; shift
bash scripts/setup_env.sh "$name"
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
export VIDMAN_CACHE="${VIDMAN_CACHE:-$(mktemp -d)}"
export PATH="$PWD/.venv-$name/bin:$PATH"  # lerobot-train, lerobot-eval, vidman of this environment
exec ".venv-$name/bin/python" -m pytest -q -m "not slow or lerobot" "$@"
