#!/usr/bin/env bash
# Build (once; safe to re-run) one of the environments that test vidman's declared version ranges
# beside the default .venv (Python 3.11, scripts/setup.sh). Each is a plain pip install of vidman and
# the LeRobot plugin (no --no-deps), checked with `pip check`:
#   lerobot        .venv-lerobot        Python 3.12, lerobot[dataset,diffusion,metaworld,remote]==0.7.1 (torch 2.14 or 2.15, diffusers 0.39, PyAV 15.1, metaworld 3.0.0)
#   lerobot-0.6.1  .venv-lerobot-0.6.1  Python 3.12, lerobot[dataset,diffusion,metaworld]==0.6.1 with vidman's lower bounds:
#                                       torch 2.7.1, diffusers 0.38.0, transformers 5.22.0, accelerate 1.14.0, PyAV 15.0.0
#   py3.13         .venv-py3.13         Python 3.13, torch 2.15.0 and the newest release of everything else
# No CPU build of torch is served here for Python 3.12/3.13: each gets the CUDA build (about 6 GB) once.
#   bash scripts/setup_env.sh lerobot|lerobot-0.6.1|py3.13
# Then run the suite there: bash scripts/test_env.sh NAME [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
name="${1:?usage: scripts/setup_env.sh lerobot|lerobot-0.6.1|py3.13}"
pyenv_python() {  # the newest installed CPython X.Y (pyenv's, else one on PATH)
  local v; v=$(ls -d "$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")/versions/$1".* 2>/dev/null | sort -V | tail -1)
  if [ -n "$v" ]; then echo "$v/bin/python"; else command -v "python$1"; fi
}
case "$name" in
  lerobot)       py=3.12; first=("lerobot[dataset,diffusion,metaworld,remote]==0.7.1") ;;  # remote: lerobot-policy-server's transport (zenoh)
  lerobot-0.6.1) py=3.12; first=("lerobot[dataset,diffusion,metaworld]==0.6.1" "torch==2.7.1" "torchvision==0.22.1"
                                 "diffusers==0.38.0" "transformers==5.22.0" "accelerate==1.14.0" "av==15.0.0") ;;
  py3.13)        py=3.13; first=("torch==2.15.0") ;;
  *) echo "unknown environment '$name' (lerobot, lerobot-0.6.1, py3.13)" >&2; exit 2 ;;
esac
venv=".venv-$name"
stamp="$venv/.vidman-installed"
if [ -f "$stamp" ] && [ ! pyproject.toml -nt "$stamp" ] && [ ! lerobot_plugin/pyproject.toml -nt "$stamp" ]; then
  echo "$venv is up to date"; exit 0
fi
[ -x "$venv/bin/python" ] || "$(pyenv_python "$py")" -m venv "$venv"
pip=("$venv/bin/python" -m pip)
# this machine caps torch at the releases on its disk (/etc/xdg/pip); torch 2.15 is above the cap
[ "$name" = py3.13 ] && export PIP_CONFIG_FILE=/dev/null
"${pip[@]}" install -q --upgrade pip
"${pip[@]}" install -q "${first[@]}"
if [ "$name" = py3.13 ]; then
  "${pip[@]}" install -q -e ".[test]"
else
  "${pip[@]}" install -q "${first[@]}" -e ".[test]" -e lerobot_plugin  # the pins above hold: pip must not move them
fi
"${pip[@]}" check
touch "$stamp"
"$venv/bin/python" -c "import torch, vidman; print('$venv: torch', torch.__version__)"
