# Sourced by every experiment record's shell script: which Python and which vidman source it runs, and
# the settings every record ran with. Nothing here names a machine; override any of it from the caller.
#   VIDMAN_PYTHON  a Python with vidman's dependencies (default: this clone's .venv/bin/python,
#                  which `bash scripts/setup.sh` builds)
#   VIDMAN_SRC     the vidman source tree it imports (default: this clone). Each record's README names the
#                  commit it ran at; to run that code: git worktree add --detach W REV, then VIDMAN_SRC=W
EXP=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(dirname "$EXP")
PY=${VIDMAN_PYTHON:-$REPO/.venv/bin/python}
SRC=${VIDMAN_SRC:-$REPO}
V="$PY -m vidman.cli"
export PYTHONPATH=$SRC${PYTHONPATH:+:$PYTHONPATH}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}  # one torch thread a process, as the records ran
export HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1} TRANSFORMERS_OFFLINE=${TRANSFORMERS_OFFLINE:-1}  # the text encoder from the local cache
