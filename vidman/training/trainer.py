"""One short training loop for every stage, on accelerate.

The model is any ``nn.Module`` whose ``forward(batch) -> (loss, metrics)``; the data is a
``BatchSource`` whose ``batch(indices)`` gathers a batch from in-memory (pre-encoded) arrays. Each
step's sample indices and torch RNG are derived from ``(seed, step, rank)``, so a resumed run draws
exactly the batches and noise the uninterrupted run would have drawn: resume is bit-identical.

Checkpoints are directories ``checkpoints/step-XXXXXXX`` holding ``model.safetensors``,
``ema.safetensors``, ``optimizer.safetensors`` + ``optimizer.json`` (optimizer, LR scheduler and RNG
states: tensors, and the JSON structure around them) and ``state.json``. Nothing is ever unpickled,
so a checkpoint from someone else cannot run code. Checkpoints are written to a temporary directory
and renamed, so a kill never leaves a half checkpoint; a checkpoint that does not load (truncated,
corrupt, or an old pickle) is skipped for the newest one that does, saying so. Ctrl-C (and SIGTERM,
as torchrun and SLURM send it) is deferred to the end of the step in progress, which is
checkpointed, so an interrupted run resumes bit-identically. Resuming with other training settings
is refused, except a longer ``steps`` that keeps the learning rate of the steps already taken.

Multi-GPU / multi-node runs go through ``accelerate launch`` or ``torchrun`` unchanged:
``batch_size`` is the global batch, each process trains on its own shard of it (``step_indices``),
and only the main process logs and saves (docs/DESIGN.md, "Multi-process training").
``TrainConfig.fsdp`` shards the weights, gradients, optimizer state and EMA over the processes
instead of copying them (PyTorch's FSDP2 ``fully_shard``, one unit per STDiT block and adapter);
checkpoints gather them, so they are the same files a 1-process run writes.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import random
import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from vidman.errors import InvalidInput
from vidman.io import atomic_dir, atomic_write_text, load_safetensors, read_json


@dataclass
class TrainConfig:
    steps: int = 1000  # optimizer steps
    batch_size: int = 32  # global batch of one optimizer step, split over processes and micro-batches
    lr: float = 2e-5  # peak learning rate (paper: 2e-5 stage 1, 1e-4 stage 2)
    weight_decay: float = 0.1  # AdamW weight decay (paper: 0.1)
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    schedule: str = "constant"  # "constant" (paper stage 1), "inverse_sqrt" (paper stage 2) or "cosine"
    warmup_steps: int = 0  # linear warm-up before the schedule
    grad_accum: int = 1  # micro-batches per optimizer step (each process runs batch_size / (processes * grad_accum))
    grad_clip: float = 1.0  # max global grad norm (0 disables)
    ema_decay: float = 0.999  # EMA of trainable weights (0 disables)
    seed: int = 0  # data order, noise and dropout all derive from it
    log_every: int = 10  # steps between metrics.jsonl / TensorBoard rows
    ckpt_every: int = 500  # steps between checkpoints (a final one is always written)
    keep_checkpoints: int = 2  # older checkpoints are deleted
    mixed_precision: str = "auto"  # "auto" (bf16 on CUDA and on CPUs with AMX, else fp32), "no", "bf16"
    compile: bool = False  # torch.compile the model (GPUs: faster steps after a one-off compile)
    fsdp: bool = False  # shard weights, gradients, AdamW state and EMA over the processes (FSDP2) instead of copying them
    wandb: bool = False  # also log to Weights & Biases when installed
    progress: bool = True  # show a progress bar with loss and ETA

    def __post_init__(self) -> None:
        if self.schedule not in ("constant", "inverse_sqrt", "cosine"):
            raise InvalidInput(f"TrainConfig.schedule must be constant|inverse_sqrt|cosine, got {self.schedule!r}")
        if self.mixed_precision not in ("auto", "no", "bf16"):
            raise InvalidInput(f"TrainConfig.mixed_precision must be auto|no|bf16, got {self.mixed_precision!r}")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "ckpt_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_size % self.grad_accum:
            raise InvalidInput(f"TrainConfig.batch_size {self.batch_size} is not a multiple of grad_accum {self.grad_accum}")
        self.betas = tuple(self.betas)


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate at a (0-based) optimizer step: linear warm-up, then the schedule."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return cfg.lr
    if cfg.schedule == "inverse_sqrt":
        return cfg.lr * math.sqrt(max(cfg.warmup_steps, 1) / max(step + 1, 1))
    progress = (step - cfg.warmup_steps) / max(cfg.steps - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


class BatchSource(Protocol):
    """In-memory data: ``len`` sampleable positions and a vectorised gather.

    A source may also have ``sample_weights``: (len,) relative sampling weights of its positions
    (a weighted mixture: ``data.windows.WindowSource(weights=...)``); without it positions are uniform."""

    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray) -> dict: ...


def step_indices(n: int, batch_size: int, seed: int, step: int, micro: int = 0, rank: int = 0,
                 processes: int = 1, grad_accum: int = 1, weights: np.ndarray | None = None) -> np.ndarray:
    """Sample positions of one process's micro-batch, a pure function of the arguments.

    A step's global batch (``batch_size`` positions in [0, n), drawn with replacement) is one draw
    keyed by (seed, step) whatever the number of processes and micro-batches. It is cut into
    ``processes * grad_accum`` equal shards; micro-batch ``micro`` of process ``rank`` is shard
    ``micro * processes + rank`` (``shard_of``). So the shards of a step are disjoint slices that
    together are the global batch, and 2 processes see exactly the samples that 1 process with twice
    the micro-batches sees (and, with ``_step_seed`` keyed by the shard, the same noise).
    ``weights`` (n,) probabilities: the global batch is a weighted draw, cut into the same shards."""
    shards = processes * grad_accum
    if batch_size % shards:
        raise InvalidInput(f"batch_size {batch_size} (the global batch) does not split into {processes} processes x "
                         f"{grad_accum} micro-batches; pick a multiple of {shards}")
    rng = np.random.default_rng([seed, step, 0, 0])
    everything = rng.integers(0, n, size=batch_size) if weights is None else rng.choice(n, size=batch_size, p=weights)
    size, k = batch_size // shards, shard_of(micro, rank, processes)
    return everything[k * size:(k + 1) * size]


def shard_of(micro: int, rank: int, processes: int) -> int:
    """Which shard of a step's global batch micro-batch ``micro`` of process ``rank`` trains on."""
    return micro * processes + rank


def _step_seed(seed: int, step: int, shard: int) -> int:
    return int(np.random.default_rng([seed, step, shard, 0, 7]).integers(0, 2**62))


class EMA:
    """Exponential moving average of trainable parameters (float32 shadow copies)."""

    def __init__(self, named_params: dict[str, torch.Tensor], decay: float):
        self.decay = decay
        self.shadow = {k: p.detach().float().clone() for k, p in named_params.items()}

    @torch.no_grad()
    def update(self, named_params: dict[str, torch.Tensor], step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))  # warm-up of the decay, as in DiT/Open-Sora
        keys = list(named_params)
        # one fused call instead of one lerp per tensor (the per-tensor loop was ~2% of a tiny step)
        torch._foreach_lerp_([self.shadow[k] for k in keys], [named_params[k].detach().float() for k in keys], 1 - d)

    def full_state(self, keep: bool = True) -> dict[str, torch.Tensor]:
        """The shadow as whole CPU tensors ({} unless ``keep``). A sharded (FSDP) shadow is gathered
        one tensor at a time, a collective: every process must call it."""
        from torch.distributed.tensor import DTensor

        out = {}
        for k, v in self.shadow.items():
            whole = v.full_tensor() if isinstance(v, DTensor) else v
            if keep:
                out[k] = whole.cpu()
        return out

    def load_full_state(self, full: dict[str, torch.Tensor]) -> None:
        """Inverse of ``full_state``: each whole tensor cut into this process's shard where the shadow is sharded."""
        from torch.distributed.tensor import DTensor, distribute_tensor

        def like(k: str, v: torch.Tensor) -> torch.Tensor:
            own = self.shadow.get(k)
            if isinstance(own, DTensor):  # every process holds the whole tensor: each keeps its shard
                return distribute_tensor(v.to(own.device, own.dtype), own.device_mesh, own.placements, src_data_rank=None)
            return v if own is None else v.to(own.device)

        self.shadow = {k: like(k, v) for k, v in full.items()}

    def copy_to(self, model: nn.Module) -> None:
        own = dict(model.named_parameters())
        with torch.no_grad():
            for k, v in self.shadow.items():
                own[k].copy_(v.to(own[k].dtype))


def resolve_mixed_precision(mode: str) -> str:
    """"auto": bf16 autocast on CUDA, and on CPUs whose AMX tiles run bf16 matmuls (~3.5x an fp32
    matmul of a tiny-preset layer on one core: benchmarks/stage2_step.py); fp32 elsewhere, where
    bf16 would be emulated. Master weights, gradients, optimizer state and EMA stay fp32 either way."""
    if mode != "auto":
        return mode
    if torch.cuda.is_available():
        return "bf16"
    try:
        amx = bool(torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without the probe
        amx = False
    return "bf16" if amx else "no"


def is_main_process() -> bool:
    """True in the process that writes files (global rank 0 of a torchrun / accelerate launch / MPI
    run), and in a plain 1-process run."""
    return _state().is_main_process


@contextlib.contextmanager
def main_process_first():
    """The main process runs the block first (e.g. filling a cache), the others after it."""
    with _state().main_process_first():
        yield


def wait_for_everyone() -> None:
    """A barrier across the processes of a multi-process run; nothing in a 1-process run."""
    _state().wait_for_everyone()


def _state():
    """accelerate's process state, made as ``train``'s Accelerator makes it (it is a singleton that
    the first maker configures: without ``cpu=True`` on a CPU machine it would be 1-process)."""
    from accelerate import PartialState

    return PartialState(cpu=not torch.cuda.is_available())


_CKPT_NAME = re.compile(r"step-\d+")  # step-XXXXXXX; not the .tmp / .old siblings of a write in progress


def checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoint directories of a run, oldest first."""
    root = Path(run_dir) / "checkpoints"
    found = [c for c in root.glob("step-*") if _CKPT_NAME.fullmatch(c.name)] if root.is_dir() else []
    return sorted(c for c in found if (c / "state.json").exists())


def latest_checkpoint(run_dir: Path) -> Path | None:
    ckpts = checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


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


def _rng_states() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_states(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng["cuda"] and torch.cuda.is_available() and len(rng["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(rng["cuda"])


def _save_checkpoint(run_dir: Path, step: int, state: dict, scheduler, cfg: TrainConfig, extra: dict) -> Path:
    """Write ``state`` ({"model", "ema" (or None), "optimizer"}: whole-tensor state dicts, ``_full_state``)."""
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:07d}"
    with atomic_dir(final) as tmp:  # written as step-XXXXXXX.tmp, renamed when complete
        save_file({k: v.detach().contiguous().cpu() for k, v in state["model"].items()}, tmp / "model.safetensors")
        if state["ema"] is not None:
            save_file({k: v.contiguous().cpu() for k, v in state["ema"].items()}, tmp / "ema.safetensors")
        tensors: dict[str, torch.Tensor] = {}
        structure = _split({"optimizer": state["optimizer"], "scheduler": scheduler.state_dict(),
                            "rng": _rng_states()}, tensors, "state")
        save_file(tensors, tmp / "optimizer.safetensors")
        (tmp / "optimizer.json").write_text(json.dumps(structure))
        (tmp / "state.json").write_text(json.dumps({"step": step, "config": _jsonable(cfg.__dict__), **extra}, indent=2))
    for old in checkpoints(run_dir)[: -cfg.keep_checkpoints]:
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


# -- FSDP: sharded training, checkpoints in the 1-process format -------------------------------------

def fsdp_units(model: nn.Module) -> list[nn.Module]:
    """The modules FSDP shards as units of their own (wrap policy): every STDiT (or VidMan-GPT) block and every
    stage-2 adapter, each all-gathered just before it runs and freed after; the rest of the model
    (embedders, final layer, action head) is the root unit."""
    from vidman.models.adapter import GatedSelfAttentionAdapter
    from vidman.models.gpt import GPTBlock
    from vidman.models.stdit import STDiTBlock

    return [m for m in model.modules() if isinstance(m, (STDiTBlock, GPTBlock, GatedSelfAttentionAdapter))]


def _shard(model: nn.Module, named: list[tuple[str, nn.Parameter]], device: torch.device):
    """A copy of ``model`` sharded over the processes with FSDP2 (``fully_shard`` per ``fsdp_units``
    and the root), and ``named``'s parameters in it. The caller's model stays whole (``_unshard_into``
    gives it the trained weights): sharding replaces a module's parameters, so an optimizer, EMA or
    export holding the originals would see stale ones."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    sharded = copy.deepcopy(model)
    mesh = init_device_mesh(device.type, (torch.distributed.get_world_size(),))  # gloo on CPUs, NCCL on GPUs
    for unit in fsdp_units(sharded):
        fully_shard(unit, mesh=mesh)
    fully_shard(sharded, mesh=mesh)
    live = dict(sharded.named_parameters())
    missing = [n for n, _ in named if n not in live]
    if missing:
        raise ValueError(f"train(fsdp): params {missing[:5]} are not names of the model's parameters "
                         "(pass (name, parameter) pairs from model.named_parameters())")
    return sharded, [(n, live[n]) for n, _ in named]


def _full_state(model: nn.Module, ema: EMA | None, optimizer, fsdp: bool, main: bool) -> dict | None:
    """{"model", "ema", "optimizer"} state dicts as one process holds them (whole tensors; the
    optimizer's state keyed by parameter index, ``Optimizer.state_dict``'s format), on the main
    process; None on the others. Under FSDP the shards are gathered, so every process must call it."""
    if not fsdp:
        return {"model": model.state_dict(), "ema": None if ema is None else ema.shadow,
                "optimizer": optimizer.state_dict()} if main else None
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    whole = StateDictOptions(full_state_dict=True, cpu_offload=True)  # gathered onto rank 0's CPU; {} elsewhere
    out = {"model": get_model_state_dict(model, options=whole),
           "optimizer": _optimizer_by_index(get_optimizer_state_dict(model, optimizer, options=whole)),
           "ema": None if ema is None else ema.full_state(keep=main)}
    return out if main else None


def _optimizer_by_index(named_state: dict) -> dict:
    """torch.distributed.checkpoint's optimizer state (keyed by parameter name) keyed as
    ``Optimizer.state_dict()`` keys it: parameters numbered through the param groups in order."""
    if not named_state:  # not the main process
        return {}
    index: dict[str, int] = {}
    groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [index.setdefault(n, len(index)) for n in g["params"]]}
              for g in named_state["param_groups"]]
    state = {index[n]: v for n, v in named_state["state"].items()}
    return {"state": dict(sorted(state.items())), "param_groups": groups}


def _load_optimizer_state(model: nn.Module, optimizer, state: dict, fsdp: bool) -> None:
    """``optimizer.load_state_dict(state)``; under FSDP the whole tensors (every process holds them)
    are cut into each process's shards."""
    if not fsdp:
        optimizer.load_state_dict(state)
        return
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    name_of = {id(p): n for n, p in model.named_parameters()}
    names = [name_of[id(p)] for g in optimizer.param_groups for p in g["params"]]
    if len(names) != sum(len(g["params"]) for g in state["param_groups"]):
        raise ValueError(f"the checkpoint's optimizer has {sum(len(g['params']) for g in state['param_groups'])} "
                         f"parameters, this model trains {len(names)}")
    named_state = {"state": {names[i]: v for i, v in state["state"].items()},
                   "param_groups": [{**g, "params": [names[i] for i in g["params"]]} for g in state["param_groups"]]}
    # strict=False: a parameter that never had a gradient (STDiT's cross-attention q_linear with a
    # one-token caption) has no AdamW state, as Optimizer.load_state_dict allows; the count is checked above
    set_optimizer_state_dict(model, optimizer, named_state, options=StateDictOptions(full_state_dict=True, strict=False))
    # set_optimizer_state_dict first makes every parameter's state (a step at lr 0): drop the ones the
    # checkpoint has none for, so that AdamW starts their step count where an unsharded resume would
    params = {name_of[id(p)]: p for g in optimizer.param_groups for p in g["params"]}
    for name in set(names) - set(named_state["state"]):
        optimizer.state.pop(params[name], None)


def _unshard_into(plain: nn.Module, sharded: nn.Module) -> None:
    """The sharded model's trained weights gathered into the caller's whole ``plain`` model, on every process."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    plain.load_state_dict(get_model_state_dict(sharded, options=StateDictOptions(full_state_dict=True)))


def load_checkpoint(ckpt: Path) -> dict:
    """Everything a checkpoint holds, read without unpickling anything.

    Returns {"state" (state.json), "model", "ema" (or None), "optimizer", "scheduler", "rng"};
    raises ValueError naming the file at fault."""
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


def resume_checkpoint(run_dir: Path) -> tuple[Path | None, dict | None]:
    """The newest checkpoint of ``run_dir`` that loads, and its contents; (None, None) if it has none.

    Checkpoints that do not load are reported on stderr and skipped; if there are some and none loads,
    ValueError lists why (starting over silently would discard the run)."""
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
        raise InvalidInput(f"no checkpoint under {Path(run_dir) / 'checkpoints'} loads: " + "; ".join(failures)
                         + ". Delete them to start this run over, or use a new --out directory")
    return None, None


# TrainConfig fields that do not change what is trained (steps is checked apart: it may grow; fsdp
# changes only where the state lives, and a resume across it warns, as across a process count)
_BOOKKEEPING = ("steps", "log_every", "ckpt_every", "keep_checkpoints", "wandb", "progress", "fsdp")


def schedule_conflicts(before: dict, cfg: TrainConfig, taken: int) -> list[str]:
    """Why ``cfg`` cannot continue a run trained ``taken`` steps with the TrainConfig fields ``before``
    (a list of "field=old there, new now" lines; empty when it can).

    Every field that changes training must match, except ``steps`` (and so a warm-up or cosine length
    derived from it), which may differ when the learning rate of each step already taken is unchanged
    and ``steps >= taken``."""
    # a field recorded before it existed (e.g. ``compile``) ran as its default
    before, now = {**_jsonable(TrainConfig().__dict__), **_jsonable(before)}, _jsonable(cfg.__dict__)
    out = [f"train.{k}={before.get(k)!r} there, {now.get(k)!r} now" for k in sorted(set(before) | set(now))
           if k not in (*_BOOKKEEPING, "warmup_steps") and before.get(k) != now.get(k)]
    if out:
        return out
    if cfg.steps < taken:
        return [f"train.steps={before.get('steps')!r} there, {cfg.steps} now, but the run has already taken {taken} "
                f"steps (pass --steps >= {taken})"]
    try:
        old = TrainConfig(**{k: v for k, v in before.items() if k in TrainConfig.__dataclass_fields__})
    except (TypeError, ValueError) as e:
        return [f"train: the recorded settings are not a TrainConfig ({e})"]
    changed = [s for s in range(taken) if lr_at(s, old) != lr_at(s, cfg)]
    if changed:
        return [f"train.steps={old.steps} there, {cfg.steps} now (warmup_steps {old.warmup_steps} there, "
                f"{cfg.warmup_steps} now; schedule {cfg.schedule}) changes the learning rate of "
                f"{len(changed)} of the {taken} steps already taken, from step {changed[0]}"]
    return []


def refuse_other_settings(run_dir: Path, record: dict, ignore: tuple[str, ...] = ("created", "code_version"),
                          only: tuple[str, ...] | None = None) -> None:
    """Refuse to write ``record`` as RUN_DIR/run.json over one made with other settings.

    Raises ValueError naming each differing field (dotted keys). ``record["config"]["train"]`` is
    compared with ``schedule_conflicts``, so a longer ``--steps`` that keeps the past is allowed.
    ``only``: compare just the fields under these dotted keys (an early check of part of a record)."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        return
    before, now = read_json(path), _jsonable(record)
    lines = [ln for ln in _differing(before, now, "") if not ln.startswith(tuple(ignore) + ("config.train",))
             and (only is None or ln.startswith(only))]
    train_before = (before.get("config") or {}).get("train")
    train_now = (now.get("config") or {}).get("train")
    if isinstance(train_before, dict) and isinstance(train_now, dict):
        ckpt = latest_checkpoint(run_dir)
        taken = read_json(ckpt / "state.json").get("step", 0) if ckpt else 0
        lines += schedule_conflicts(train_before, TrainConfig(**train_now), taken)
    if lines:
        raise InvalidInput(f"{run_dir} holds a run with other settings ({path}): " + "; ".join(lines)
                         + "; use a new --out directory (or delete that one)")


def _differing(before, now, key: str) -> list[str]:
    if isinstance(before, dict) and isinstance(now, dict):
        return [ln for k in sorted(set(before) | set(now), key=str)
                for ln in _differing(before.get(k), now.get(k), f"{key}.{k}" if key else str(k))]
    return [] if before == now else [f"{key}={before!r} there, {now!r} now"]


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))


def train(
    model: nn.Module,
    data: BatchSource,
    cfg: TrainConfig,
    run_dir: str | Path,
    params: list[tuple[str, nn.Parameter]] | None = None,
    desc: str = "train",
) -> dict:
    """Train ``model`` for ``cfg.steps`` steps, resuming from ``run_dir``'s latest checkpoint.

    params: the (name, parameter) pairs to optimise (default: all with requires_grad).
    Returns {"step", "loss" (mean of the last logged window), "seconds"}.
    """
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState
    from accelerate.utils import DistributedDataParallelKwargs, DistributedType

    run_dir = Path(run_dir)
    mp = resolve_mixed_precision(cfg.mixed_precision)
    # Each train() sets its own precision: accelerate keeps the first Accelerator's in a process-wide
    # singleton and refuses another (a pipeline may run an fp32 stage after a bf16 one). The process
    # group (PartialState) is kept.
    AcceleratorState._reset_state(reset_partial_state=False)
    # find_unused_parameters: a trainable parameter may sit out a forward (STDiT's cross-attention
    # q_linear with a one-token caption: 2 gloo processes on the tiny preset fail without it)
    acc = Accelerator(cpu=not torch.cuda.is_available(), mixed_precision=mp,
                      kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    if acc.distributed_type == DistributedType.FSDP:
        raise NotImplementedError(
            "train() does not take accelerate's FSDP plugin (an accelerate config with distributed_type FSDP): "
            "it shards with PyTorch's FSDP2 itself, one unit per STDiT block, when TrainConfig.fsdp is set. "
            "Launch with distributed_type MULTI_GPU (configs/paper/accelerate_8gpu.yaml) and pass --fsdp")
    if acc.is_main_process:  # only the main process writes under run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
    processes = acc.num_processes
    fsdp = cfg.fsdp and processes > 1
    if cfg.fsdp and not fsdp and acc.is_main_process:
        print("note: fsdp in a 1-process run: nothing to shard over, training unsharded", file=sys.stderr)
    # a global batch that does not split into processes x micro-batches is refused before any work
    step_indices(1, cfg.batch_size, cfg.seed, 0, processes=processes, grad_accum=cfg.grad_accum)
    weights = _sample_weights(data)
    named = params if params is not None else [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("train(): the model has no trainable parameters")
    start = 0
    ckpt, loaded = resume_checkpoint(run_dir)
    if ckpt is not None:
        start = loaded["state"]["step"]
        conflicts = schedule_conflicts(loaded["state"].get("config", {}), cfg, start)
        if conflicts:
            raise InvalidInput(f"{ckpt} was trained with other settings: " + "; ".join(conflicts)
                             + "; use a new --out directory (or delete that one)")
        if acc.is_main_process:
            for why in _not_bit_identical(loaded["state"], processes, mp, cfg.mixed_precision, fsdp):
                print(f"warning: {ckpt} was trained {why}, so the continuation is not bit-identical", file=sys.stderr)
        model.load_state_dict(loaded["model"])
    plain = model
    if fsdp:  # sharded after the resumed weights are in: fully_shard cuts the current values
        model, named = _shard(model, named, acc.device)
    decay = [p for n, p in named if p.ndim >= 2 and "embedding" not in n and "gate" not in n]
    no_decay = [p for n, p in named if not (p.ndim >= 2 and "embedding" not in n and "gate" not in n)]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        # one fused kernel per parameter (CPU and CUDA): ~5% of a tiny stage-2 step against foreach=True
        # (benchmarks/stage2_step.py); on CPU the default is a Python loop per tensor
        lr=cfg.lr, betas=cfg.betas, fused=True,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_at(s, cfg) / cfg.lr)
    if ckpt is not None:
        _load_optimizer_state(model, optimizer, loaded["optimizer"], fsdp)
        scheduler.load_state_dict(loaded["scheduler"])
        _set_rng_states(loaded["rng"])
    ema = None
    if cfg.ema_decay > 0:  # under FSDP its shadows are sharded as the parameters are
        ema = EMA({n: p for n, p in named}, cfg.ema_decay)
        if ckpt is not None and loaded["ema"] is not None:
            ema.load_full_state(loaded["ema"])
    named_live = dict(named)
    # The scheduler is not prepared: accelerate steps a prepared one once per process at each step,
    # which would run the schedule `processes` times too fast. Ours steps once per optimizer step.
    # An FSDP model is not prepared either: it is sharded already (accelerate would wrap it in DDP).
    if not fsdp:
        model, optimizer = acc.prepare(model, optimizer)
        if ema is not None:  # prepare moved the parameters to the device (a GPU): the shadows follow
            ema.shadow = {k: v.to(named_live[k].device) for k, v in ema.shadow.items()}
    forward = torch.compile(model) if cfg.compile else model

    log = _Logger(run_dir, cfg, acc.is_main_process, start)
    bar = _progress(cfg, start, desc, acc.is_main_process)
    t0, window, step = time.time(), [], start
    with _DeferredInterrupt() as interrupt:
        try:
            for step in range(start, cfg.steps):
                model.train()
                metrics_sum: dict[str, float] = {}
                for micro in range(cfg.grad_accum):
                    shard = shard_of(micro, acc.process_index, processes)
                    torch.manual_seed(_step_seed(cfg.seed, step, shard))
                    idx = step_indices(len(data), cfg.batch_size, cfg.seed, step, micro, acc.process_index,
                                       processes, cfg.grad_accum, weights)
                    batch = _to_device(data.batch(idx), acc.device)
                    # DDP all-reduces gradients once per step, on its last micro-batch. FSDP reduce-scatters
                    # each micro-batch's into the shards: whole accumulated gradients would undo its saving
                    last = micro == cfg.grad_accum - 1
                    with acc.no_sync(model) if not (last or fsdp) else contextlib.nullcontext():
                        with acc.autocast():
                            loss, metrics = forward(batch)
                        acc.backward(loss / cfg.grad_accum)
                    for k, v in {"loss": loss, **metrics}.items():
                        metrics_sum[k] = metrics_sum.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / cfg.grad_accum
                if processes > 1:  # the logged metrics are the global batch's, as a 1-process run logs them
                    metrics_sum = _mean_over_processes(acc, metrics_sum)
                if cfg.grad_clip > 0:
                    metrics_sum["grad_norm"] = float(acc.clip_grad_norm_([p for _, p in named], cfg.grad_clip))
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                if ema is not None:
                    ema.update(named_live, step)
                window.append(metrics_sum["loss"])
                done = step + 1
                if done % cfg.log_every == 0 or done == cfg.steps:
                    log.write(done, {**metrics_sum, "lr": scheduler.get_last_lr()[0], "time": time.time() - t0})
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{metrics_sum['loss']:.4f}", refresh=False)
                saved = done % cfg.ckpt_every == 0 or done == cfg.steps
                extra = {"processes": processes, "mixed_precision": mp, **({"fsdp": True} if fsdp else {})}
                if saved:
                    _checkpoint(acc, run_dir, done, model, ema, optimizer, scheduler, cfg, extra, fsdp)
                acc.wait_for_everyone()
                if interrupt.requested(acc):  # a step boundary: keep the work, then stop
                    if not saved:
                        _checkpoint(acc, run_dir, done, model, ema, optimizer, scheduler, cfg,
                                    {**extra, "interrupted": True}, fsdp)
                    acc.wait_for_everyone()
                    raise KeyboardInterrupt
        finally:
            if bar is not None:
                bar.close()
            log.close()
    if fsdp:  # the caller's model holds the trained weights, as after a DDP run
        _unshard_into(plain, model)
    tail = window[-max(cfg.log_every, 1):]
    return {"step": cfg.steps, "loss": float(np.mean(tail)) if tail else float("nan"), "seconds": time.time() - t0}


def _not_bit_identical(state: dict, processes: int, mp: str, asked_mp: str, fsdp: bool) -> list[str]:
    """Why resuming checkpoint ``state`` (state.json) in this run changes the arithmetic (allowed: the
    batches are the same)."""
    out = []
    before = state.get("processes", 1)
    if before != processes:
        out.append(f"by {before} process(es), this run has {processes}: the batches are the same, the noise of "
                   "each shard is not")
    was = state.get("mixed_precision", mp)
    if was != mp:  # "auto" resolves per machine (CUDA, AMX)
        out.append(f"with mixed_precision={was}, this machine resolves {asked_mp!r} to {mp}")
    if state.get("fsdp", False) != fsdp:
        out.append(f"{'with' if state.get('fsdp') else 'without'} FSDP, this run {'is' if fsdp else 'is not'} "
                   "sharded: gradients are summed in another order")
    return out


def _checkpoint(acc, run_dir: Path, step: int, model, ema, optimizer, scheduler, cfg: TrainConfig, extra: dict,
                fsdp: bool) -> None:
    """The main process writes a checkpoint; under FSDP every process first takes part in gathering it."""
    state = _full_state(model if fsdp else acc.unwrap_model(model), ema, optimizer, fsdp, acc.is_main_process)
    if state is not None:
        _save_checkpoint(run_dir, step, state, scheduler, cfg, extra)


def _sample_weights(data) -> np.ndarray | None:
    """``data.sample_weights`` as probabilities over its positions, or None (uniform)."""
    w = getattr(data, "sample_weights", None)
    if w is None:
        return None
    w = np.asarray(w.detach().cpu().numpy() if torch.is_tensor(w) else w, dtype=np.float64)
    if w.shape != (len(data),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"sample_weights must be {len(data)} finite non-negative weights, not all zero "
                         f"(got shape {w.shape})")
    return w / w.sum()


def _mean_over_processes(acc, metrics: dict[str, float]) -> dict[str, float]:
    """Each metric averaged over the processes (one all-reduce for all of them): equal shards, so
    the mean of the shard means is the global batch's mean."""
    keys = sorted(metrics)
    t = torch.tensor([metrics[k] for k in keys], dtype=torch.float64, device=acc.device)
    return dict(zip(keys, acc.reduce(t, reduction="mean").tolist()))


class _DeferredInterrupt:
    """SIGINT and SIGTERM set a flag that the loop reads between steps (the step in progress
    completes and is checkpointed); a second SIGINT stops at once, saving nothing. SIGTERM never
    stops at once: torchrun sends it to the workers after the Ctrl-C they already got (and waits
    30 s before SIGKILL), and SLURM sends it before preempting. Only in the main thread."""

    def __init__(self) -> None:
        self.flag = False
        self._installed = False
        self._previous: dict = {}

    def __enter__(self) -> "_DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            self._previous = {signal.SIGINT: signal.signal(signal.SIGINT, self._handle),
                              signal.SIGTERM: signal.signal(signal.SIGTERM, self._handle_term)}
            self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        print("\ninterrupt: finishing the current step and checkpointing it (Ctrl-C again: stop now, unsaved)",
              file=sys.stderr, flush=True)

    def _handle_term(self, signum, frame) -> None:
        if not self.flag:
            print("\nSIGTERM: finishing the current step and checkpointing it", file=sys.stderr, flush=True)
        self.flag = True

    def requested(self, acc) -> bool:
        if acc.num_processes == 1:
            return self.flag
        flag = torch.tensor([float(self.flag)], device=acc.device)  # every rank stops at the same step
        return bool(acc.reduce(flag, reduction="sum").item() > 0)

    def __exit__(self, *exc) -> None:
        if self._installed:
            for sig, previous in self._previous.items():
                default = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
                signal.signal(sig, previous if previous is not None else default)


def _to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


def _progress(cfg: TrainConfig, start: int, desc: str, main: bool):
    if not (cfg.progress and main):
        return None
    from tqdm.auto import tqdm

    return tqdm(total=cfg.steps, initial=start, desc=desc, dynamic_ncols=True,
                mininterval=0.5 if sys.stderr.isatty() else 10.0)


class _Logger:
    """metrics.jsonl (truncated to the resumed step), TensorBoard, and wandb when asked."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, main: bool, start: int):
        self.main = main
        self.tb = self.wandb = None
        if not main:
            return
        self.path = run_dir / "metrics.jsonl"
        if self.path.exists():  # drop rows logged after the checkpoint we resume from
            rows = [ln for ln in self.path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start]
            atomic_write_text(self.path, "".join(r + "\n" for r in rows))  # a kill here keeps the old log
        self.file = self.path.open("a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"))
        except Exception:  # tensorboard missing: jsonl is the record
            self.tb = None
        if cfg.wandb:
            try:
                import wandb

                self.wandb = wandb.init(project="vidman", dir=str(run_dir), config=_jsonable(cfg.__dict__), resume="allow")
            except ImportError:
                print("wandb is not installed; logging to TensorBoard and metrics.jsonl only", file=sys.stderr)

    def write(self, step: int, row: dict) -> None:
        if not self.main:
            return
        self.file.write(json.dumps({"step": step, **row}) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in row.items():
                self.tb.add_scalar(f"train/{k}", v, step)
        if self.wandb is not None:
            self.wandb.log(row, step=step)

    def close(self) -> None:
        if not self.main:
            return
        self.file.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
