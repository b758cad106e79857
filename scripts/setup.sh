#!/usr/bin/env bash
# One-time set-up on a fresh Debian machine: system libraries for headless MuJoCo rendering (EGL),
# a virtual environment in .venv with vidman and its pinned dependencies. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
want_test="${1:-}"
pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libglvnd0"
[ "$want_test" = "--test" ] && pkgs="$pkgs chromium"
missing=""
for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
fi
PY="${PYTHON:-python3.11}"; command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
if [ ! -f .venv/.vidman-installed ] || [ pyproject.toml -nt .venv/.vidman-installed ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first and pinned, so nothing below can pull a CUDA build
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test]"
  # openpi's client pins numpy<2; it works with numpy 2 when installed without its deps (docs/METHOD.md section 8)
  .venv/bin/python -m pip install -q --no-deps "openpi-client==0.1.2" dm-tree
  touch .venv/.vidman-installed
fi
