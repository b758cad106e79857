"""The run directory: the one owner of what a training run writes and every reader reads.

Layout (docs/DESIGN.md, "Run directory layout")::

    RUN_DIR/run.json                 what the run is: stage, resolved config, data, init, code version
    RUN_DIR/checkpoints/step-XXXXXXX/  model.safetensors, ema.safetensors, optimizer.safetensors + .json, state.json
    RUN_DIR/model/                   the exported policy or world model (EMA weights)
    RUN_DIR/train_result.json, metrics.jsonl, tb/, eval/, offline.json, video_pred/, report/

Training writes through ``write_run`` and ``save_checkpoint``; evaluation, serving, learning curves
and the LeRobot plugin read through ``read_run``, ``checkpoints`` and ``checkpoint_run``. Nothing
here imports training: the one training rule the settings refusal needs (may a longer ``steps``
continue this run?) is passed in by the trainer as ``train_conflicts``.

Checkpoints hold tensors in safetensors and the structure around them (optimizer state, scheduler,
RNG) in JSON: nothing is ever unpickled, so a checkpoint from someone else cannot run code. Each is
written to a temporary directory and renamed, so a kill never leaves half of one.
"""

from __future__ import annotations

import datetime as _dt
import json
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_dir, load_safetensors, read_json, save_json

RUN_FILE = "run.json"
MODEL_DIR = "model"
CHECKPOINTS = "checkpoints"
RESULT_FILE = "train_result.json"
_CKPT_NAME = re.compile(r"step-\d+")  # step-XXXXXXX; not the .tmp / .old siblings of a write in progress

# TrainConfig fields (run.json's config.train) -> their conflicts with a resumed run: the trainer's rule
TrainConflicts = Callable[[dict, dict, int], list[str]]


# -- run.json ------------------------------------------------------------------------------------

def code_version() -> str:
    """The git commit of this source tree ("+dirty" with uncommitted changes), or "unknown"."""
    try:
        root = Path(__file__).resolve().parents[1]
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "") if sha.returncode == 0 else "unknown"
    except Exception:
        return "unknown"


def run_record(stage: str, config: dict, data, init=None, **extra) -> dict:
    """The content of RUN_DIR/run.json: {"stage", "config", "data" (absolute roots), "init",
    "code_version", "created", **extra}."""
    return {"stage": stage, "config": config, "data": [str(Path(d).resolve()) for d in data],
            "init": str(Path(init).resolve()) if init else None, "code_version": code_version(),
            "created": _dt.datetime.now().isoformat(timespec="seconds"), **extra}


def read_run(run_dir: str | Path) -> dict:
    """RUN_DIR/run.json; a directory without one is not a run."""
    path = Path(run_dir) / RUN_FILE
    if not path.exists():
        raise MissingInput(f"{path}: not a vidman run directory (no {RUN_FILE})")
    return read_json(path)


def write_run(run_dir: str | Path, record: dict, *, main: bool = True,
              train_conflicts: TrainConflicts | None = None) -> None:
    """RUN_DIR/run.json; refused (naming each differing field) over a run made with other settings.
    Every process of a multi-process run refuses alike; only the ``main`` one writes."""
    refuse_other_settings(run_dir, record, train_conflicts=train_conflicts)
    if main:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        save_json(Path(run_dir) / RUN_FILE, record)


def refuse_other_settings(run_dir: str | Path, record: dict, ignore: tuple[str, ...] = ("created", "code_version"),
                          only: tuple[str, ...] | None = None, train_conflicts: TrainConflicts | None = None) -> None:
    """Refuse to write ``record`` as RUN_DIR/run.json over one made with other settings.

    Raises InvalidInput naming each differing field (dotted keys). ``record["config"]["train"]`` is
    compared by ``train_conflicts`` (the trainer's rule: a longer ``--steps`` that keeps the past is
    allowed), exactly otherwise. ``only``: compare just the fields under these dotted keys (an early
    check of part of a record)."""
    path = Path(run_dir) / RUN_FILE
    if not path.exists():
        return
    before, now = read_json(path), jsonable(record)
    lines = [ln for ln in _differing(before, now, "") if not ln.startswith(tuple(ignore) + ("config.train",))
             and (only is None or ln.startswith(only))]
    train_before = (before.get("config") or {}).get("train")
    train_now = (now.get("config") or {}).get("train")
    if isinstance(train_before, dict) and isinstance(train_now, dict):
        ckpt = latest_checkpoint(run_dir)
        taken = checkpoint_step(ckpt) if ckpt else 0
        if train_conflicts is not None:
            lines += train_conflicts(train_before, train_now, taken)
        else:
            lines += [ln for ln in _differing(train_before, train_now, "config.train")]
    if lines:
        raise InvalidInput(f"{run_dir} holds a run with other settings ({path}): " + "; ".join(lines)
                           + "; use a new --out directory (or delete that one)")


def _differing(before, now, key: str) -> list[str]:
    if isinstance(before, dict) and isinstance(now, dict):
        return [ln for k in sorted(set(before) | set(now), key=str)
                for ln in _differing(before.get(k), now.get(k), f"{key}.{k}" if key else str(k))]
    return [] if before == now else [f"{key}={before!r} there, {now!r} now"]


def jsonable(d):
    """``d`` as plain JSON values (tuples as lists, other objects as their str), as run.json stores it."""
    return json.loads(json.dumps(d, default=str))


def model_dir(run_dir: str | Path) -> Path:
    """RUN_DIR/model, the run's exported model."""
    return Path(run_dir) / MODEL_DIR


# -- checkpoints ---------------------------------------------------------------------------------

def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    """RUN_DIR/checkpoints/step-XXXXXXX: the one spelling of a checkpoint's directory."""
    return Path(run_dir) / CHECKPOINTS / f"step-{int(step):07d}"


def checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint directories of a run, oldest first."""
    root = Path(run_dir) / CHECKPOINTS
    found = [c for c in root.glob("step-*") if _CKPT_NAME.fullmatch(c.name)] if root.is_dir() else []
    return sorted(c for c in found if (c / "state.json").exists())


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    ckpts = checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def checkpoint_step(ckpt: str | Path) -> int:
    """The optimizer steps a checkpoint has taken (its state.json)."""
    return int(read_json(Path(ckpt) / "state.json").get("step", 0))


def save_checkpoint(run_dir: str | Path, step: int, model: dict, ema: dict | None, trainer_state: dict, state: dict,
                    keep: int) -> Path:
    """Write checkpoint ``step``: ``model`` / ``ema`` state dicts (whole tensors), ``trainer_state``
    (optimizer, scheduler, RNG: any nesting of tensors, arrays and JSON values) and ``state``
    (state.json, "step" added); then delete all but the newest ``keep`` checkpoints."""
    final = checkpoint_dir(run_dir, step)
    final.parent.mkdir(parents=True, exist_ok=True)
    from safetensors.torch import save_file

    with atomic_dir(final) as tmp:  # written as step-XXXXXXX.tmp, renamed when complete
        save_file({k: v.detach().contiguous().cpu() for k, v in model.items()}, tmp / "model.safetensors")
        if ema is not None:
            save_file({k: v.contiguous().cpu() for k, v in ema.items()}, tmp / "ema.safetensors")
        tensors: dict[str, torch.Tensor] = {}
        structure = _split(trainer_state, tensors, "state")
        save_file(tensors, tmp / "optimizer.safetensors")
        (tmp / "optimizer.json").write_text(json.dumps(structure))
        (tmp / "state.json").write_text(json.dumps({"step": step, **jsonable(state)}, indent=2))
    for old in checkpoints(run_dir)[:-keep]:
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(ckpt: str | Path) -> dict:
    """Everything a checkpoint holds, read without unpickling anything.

    Returns {"state" (state.json), "model", "ema" (or None), **trainer_state ("optimizer",
    "scheduler", "rng")}; raises InvalidInput naming the file at fault."""
    ckpt = Path(ckpt)
    state = read_json(ckpt / "state.json")
    if not isinstance(state.get("step"), int):
        raise InvalidInput(f"{ckpt / 'state.json'}: no integer 'step'")
    if not (ckpt / "optimizer.safetensors").exists():
        why = (" (it has an optimizer.pt pickle from an older vidman, which is never loaded: unpickling a file can "
               "run code)") if (ckpt / "optimizer.pt").exists() else ""
        raise InvalidInput(f"{ckpt}: no optimizer.safetensors{why}")
    structure = read_json(ckpt / "optimizer.json")
    try:
        trainer_state = _join(structure, load_safetensors(ckpt / "optimizer.safetensors"))
        trainer_state["optimizer"], trainer_state["scheduler"], trainer_state["rng"]
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InvalidInput(f"{ckpt / 'optimizer.json'} does not match {ckpt / 'optimizer.safetensors'} "
                           f"({type(e).__name__}: {e})") from None
    ema = load_safetensors(ckpt / "ema.safetensors") if (ckpt / "ema.safetensors").exists() else None
    return {"state": state, "model": load_safetensors(ckpt / "model.safetensors"), "ema": ema, **trainer_state}


def resume_checkpoint(run_dir: str | Path) -> tuple[Path | None, dict | None]:
    """The newest checkpoint of ``run_dir`` that loads, and its contents; (None, None) if it has none.

    Checkpoints that do not load are reported on stderr and skipped; if there are some and none loads,
    InvalidInput lists why (starting over silently would discard the run)."""
    failures = []
    for ckpt in reversed(checkpoints(run_dir)):
        try:
            loaded = load_checkpoint(ckpt)
        except (ValueError, OSError) as e:
            failures.append(str(e))
            print(f"warning: checkpoint {ckpt} does not load: {e}", file=sys.stderr)
            continue
        if failures:
            print(f"resuming from {ckpt}, the newest checkpoint that loads", file=sys.stderr)
        return ckpt, loaded
    if failures:
        raise InvalidInput(f"no checkpoint under {Path(run_dir) / CHECKPOINTS} loads: " + "; ".join(failures)
                           + ". Delete them to start this run over, or use a new --out directory")
    return None, None


def ema_weights(run_dir: str | Path) -> dict[str, torch.Tensor]:
    """The EMA of the trainable weights in a run's newest checkpoint ({} without a checkpoint or an EMA):
    what a run exports over the weights it trained."""
    ckpt = latest_checkpoint(run_dir)
    return load_safetensors(ckpt / "ema.safetensors") if ckpt and (ckpt / "ema.safetensors").exists() else {}


def checkpoint_weights(ckpt: str | Path) -> dict[str, torch.Tensor]:
    """A checkpoint's weights as its export would hold them: its EMA over its trained weights."""
    weights = load_safetensors(Path(ckpt) / "model.safetensors")
    if (Path(ckpt) / "ema.safetensors").exists():
        weights.update(load_safetensors(Path(ckpt) / "ema.safetensors"))
    return weights


def checkpoint_run(run_dir: str | Path, step: int) -> Path:
    """A run directory whose policy is the run's checkpoint at ``step`` (its EMA weights, as the final
    export uses): RUN/curve/step-XXXXXXX with run.json and model/ (the final export's VAE,
    normaliser and text cache, the checkpoint's weights). Every evaluation of a run then works on it
    unchanged; learning curves evaluate one per kept checkpoint."""
    from safetensors.torch import save_file

    run_dir = Path(run_dir)
    ckpt = checkpoint_dir(run_dir, step)
    if not (ckpt / "state.json").exists():
        kept = [int(c.name.split("-")[1]) for c in checkpoints(run_dir)]
        raise MissingInput(f"{ckpt}: no such checkpoint; kept steps: {kept or 'none'} "
                           "(train with --keep-checkpoints N to keep more)")
    out = run_dir / "curve" / ckpt.name
    if (out / MODEL_DIR / "model.safetensors").exists():
        return out
    export = load_safetensors(model_dir(run_dir) / "model.safetensors")
    state = _checkpoint_state(export, checkpoint_weights(ckpt), ckpt, model_dir(run_dir))
    out.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out / MODEL_DIR) as tmp:
        for f in model_dir(run_dir).iterdir():
            if f.name != "model.safetensors":
                (tmp / f.name).symlink_to(f.resolve())
        save_file({k: v.contiguous() for k, v in state.items()}, tmp / "model.safetensors")
    save_json(out / RUN_FILE, {**read_run(run_dir), "checkpoint": int(step), "of_run": str(run_dir.resolve())})
    for f in (RESULT_FILE, "metrics.jsonl"):
        if (run_dir / f).exists() and not (out / f).exists():
            (out / f).symlink_to((run_dir / f).resolve())
    return out


# a policy's exported state (models/policy.py): its network under "net." (a checkpoint holds the network's own
# keys: the trainer trains the network itself) beside its text state, which no checkpoint holds
POLICY_NET_PREFIX, POLICY_TEXT_KEYS = "net.", ("text.emb", "text.mask")


def _checkpoint_state(export: dict, weights: dict, ckpt: Path, model: Path) -> dict:
    """The export's state with a checkpoint's weights in place of the exported ones: every key the
    checkpoint holds as it is (a world model's export, a policy's of the older layout) or under a
    policy's "net." prefix; a policy's text state is the export's."""
    state, missing = {}, []
    for k, v in export.items():
        net_key = k[len(POLICY_NET_PREFIX):] if k.startswith(POLICY_NET_PREFIX) else None
        if k in weights or net_key in weights:
            state[k] = weights[k] if k in weights else weights[net_key]
        elif k in POLICY_TEXT_KEYS:
            state[k] = v
        else:
            missing.append(k)
    if missing:
        raise InvalidInput(f"{ckpt}: its weights do not match the export in {model} (missing "
                           f"{sorted(missing)[:5]}); a run trained by a vidman before the BC objective wrapper went "
                           "(\"net.\" keys) is evaluated at its final model only")
    return state


# -- pickle-free state: tensors in safetensors, the structure around them in JSON ------------------

def _split(obj, tensors: dict, key: str):
    """``obj`` as JSON, with each tensor / array moved to ``tensors[key...]`` and left as a reference."""
    if torch.is_tensor(obj):
        tensors[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        tensors[key] = torch.from_numpy(np.ascontiguousarray(obj))
        return {"__ndarray__": key}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):  # keys kept with their types (optimizer state is keyed by int)
        return {"__dict__": [[k, _split(v, tensors, f"{key}/{k}")] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        items = [_split(v, tensors, f"{key}/{i}") for i, v in enumerate(obj)]
        return {"__tuple__": items} if isinstance(obj, tuple) else items
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint state at {key!r}: cannot store a {type(obj).__name__} without pickling it")


def _join(obj, tensors: dict):
    """Inverse of ``_split``."""
    if isinstance(obj, list):
        return [_join(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensors[obj["__tensor__"]]
    if "__ndarray__" in obj:
        return tensors[obj["__ndarray__"]].numpy()
    if "__tuple__" in obj:
        return tuple(_join(v, tensors) for v in obj["__tuple__"])
    return {k: _join(v, tensors) for k, v in obj["__dict__"]}
