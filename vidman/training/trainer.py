"""One short training loop for every stage, on accelerate.

The model is any ``nn.Module`` whose ``forward(batch) -> (loss, metrics)``; the data is a
``BatchSource`` whose ``batch(indices)`` gathers a batch from in-memory (pre-encoded) arrays. Each
step's sample indices and torch RNG are derived from ``(seed, step, rank)``, so a resumed run draws
exactly the batches and noise the uninterrupted run would have drawn: resume is bit-identical.

Checkpoints (``vidman.runs``: ``checkpoints/step-XXXXXXX``, pickle-free, written atomically) hold
the model, its EMA (``training.ema``), the optimizer, LR scheduler and RNG states; a checkpoint that
does not load (truncated, corrupt, or an old pickle) is skipped for the newest one that does, saying
so. Metrics go to metrics.jsonl, TensorBoard and wandb (``training.monitor``). Ctrl-C (and SIGTERM,
as torchrun and SLURM send it) is deferred to the end of the step in progress, which is
checkpointed, so an interrupted run resumes bit-identically. Resuming with other training settings
is refused, except a longer ``steps`` that keeps the learning rate of the steps already taken.

Multi-GPU / multi-node runs go through ``accelerate launch`` or ``torchrun`` unchanged:
``batch_size`` is the global batch, each process trains on its own shard of it (``step_indices``),
and only the main process logs and saves (docs/DESIGN.md, "Multi-process training").
``TrainConfig.fsdp`` shards the weights, gradients, optimizer state and EMA over the processes
instead of copying them (``training.fsdp``: PyTorch's FSDP2 ``fully_shard``, one unit per STDiT block
and adapter); checkpoints gather them, so they are the same files a 1-process run writes.
"""

from __future__ import annotations

import contextlib
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vidman.errors import InvalidInput
from vidman.training.ema import EMA
from vidman.training.interrupt import DeferredInterrupt
from vidman.training.fsdp import full_state, load_optimizer_state, shard_model, unshard_into
from vidman.training.monitor import MetricsLog, progress_bar
from vidman.training.sampling import BatchSource, _step_seed, sample_weights_of, shard_of, step_indices
from vidman.runs import jsonable, resume_checkpoint, save_checkpoint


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
    """Write ``state`` ({"model", "ema" (or None), "optimizer"}: whole-tensor state dicts, ``full_state``)."""
    trainer_state = {"optimizer": state["optimizer"], "scheduler": scheduler.state_dict(), "rng": _rng_states()}
    return save_checkpoint(run_dir, step, state["model"], state["ema"], trainer_state,
                           {"config": jsonable(cfg.__dict__), **extra}, cfg.keep_checkpoints)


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
    before, now = {**jsonable(TrainConfig().__dict__), **jsonable(before)}, jsonable(cfg.__dict__)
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


def train_conflicts(before: dict, now: dict, taken: int) -> list[str]:
    """``schedule_conflicts`` of two run.json ``config.train`` records: the rule by which
    ``vidman.runs.refuse_other_settings`` lets a run continue."""
    try:
        cfg = TrainConfig(**now)
    except (TypeError, ValueError) as e:
        return [f"train: the new settings are not a TrainConfig ({e})"]
    return schedule_conflicts(before, cfg, taken)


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
    Returns {"step", "loss" (mean of the last logged window), "seconds"}: the training seconds of every
    segment of a resumed run (checkpoints carry them), so a resumed run reports what it cost in all.
    """
    # One function on purpose: the order of set-up (precision, resume, sharding, optimizer, EMA, prepare)
    # and of each step's operations is what makes resume and multi-process runs bit-identical, and it is
    # checked by reading it in one place; its pieces (checkpoints, FSDP, EMA, logging) live in their modules.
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
    weights = sample_weights_of(data)
    named = params if params is not None else [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("train(): the model has no trainable parameters")
    start, before = 0, 0.0
    ckpt, loaded = resume_checkpoint(run_dir)
    if ckpt is not None:
        start, before = loaded["state"]["step"], float(loaded["state"].get("seconds", 0.0))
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
        model, named = shard_model(model, named, acc.device)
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
        load_optimizer_state(model, optimizer, loaded["optimizer"], fsdp)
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

    log = MetricsLog(run_dir, cfg, acc.is_main_process, start)
    bar = progress_bar(cfg, start, desc, acc.is_main_process)
    t0, window, step = time.time() - before, [], start  # time.time() - t0: training seconds so far, all segments
    with DeferredInterrupt() as interrupt:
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
                extra = {"processes": processes, "mixed_precision": mp, "seconds": time.time() - t0,
                         **({"fsdp": True} if fsdp else {})}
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
        unshard_into(plain, model)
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
    state = full_state(model if fsdp else acc.unwrap_model(model), ema, optimizer, fsdp, acc.is_main_process)
    if state is not None:
        _save_checkpoint(run_dir, step, state, scheduler, cfg, extra)


def _mean_over_processes(acc, metrics: dict[str, float]) -> dict[str, float]:
    """Each metric averaged over the processes (one all-reduce for all of them): equal shards, so
    the mean of the shard means is the global batch's mean."""
    keys = sorted(metrics)
    t = torch.tensor([metrics[k] for k in keys], dtype=torch.float64, device=acc.device)
    return dict(zip(keys, acc.reduce(t, reduction="mean").tolist()))


def _to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


