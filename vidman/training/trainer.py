"""One short training loop for every stage, on accelerate.

The model is any ``nn.Module`` whose ``forward(batch) -> (loss, metrics)``; the data is a
``BatchSource`` whose ``batch(indices)`` gathers a batch from in-memory (pre-encoded) arrays. Each
step's sample indices and torch RNG are derived from ``(seed, step, rank)``, so a resumed run draws
exactly the batches and noise the uninterrupted run would have drawn: resume is bit-identical.

Checkpoints are directories ``checkpoints/step-XXXXXXX`` holding ``model.safetensors``,
``ema.safetensors``, ``optimizer.pt`` (optimizer, LR scheduler, RNG states) and ``state.json``;
they are written to a temporary directory and renamed, so a kill never leaves a half checkpoint.
Only the main process logs and saves. Multi-GPU / multi-node runs go through ``accelerate launch``
or ``torchrun`` unchanged.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from vidman.io import atomic_dir


@dataclass
class TrainConfig:
    steps: int = 1000  # optimizer steps
    batch_size: int = 32  # per-process batch (global = batch_size * processes * grad_accum)
    lr: float = 2e-5  # peak learning rate (paper: 2e-5 stage 1, 1e-4 stage 2)
    weight_decay: float = 0.1  # AdamW weight decay (paper: 0.1)
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    schedule: str = "constant"  # "constant" (paper stage 1), "inverse_sqrt" (paper stage 2) or "cosine"
    warmup_steps: int = 0  # linear warm-up before the schedule
    grad_accum: int = 1  # micro-batches per optimizer step
    grad_clip: float = 1.0  # max global grad norm (0 disables)
    ema_decay: float = 0.999  # EMA of trainable weights (0 disables)
    seed: int = 0  # data order, noise and dropout all derive from it
    log_every: int = 10  # steps between metrics.jsonl / TensorBoard rows
    ckpt_every: int = 500  # steps between checkpoints (a final one is always written)
    keep_checkpoints: int = 2  # older checkpoints are deleted
    mixed_precision: str = "auto"  # "auto" (bf16 on CUDA and on CPUs with AMX, else fp32), "no", "bf16"
    wandb: bool = False  # also log to Weights & Biases when installed
    progress: bool = True  # show a progress bar with loss and ETA

    def __post_init__(self) -> None:
        if self.schedule not in ("constant", "inverse_sqrt", "cosine"):
            raise ValueError(f"TrainConfig.schedule must be constant|inverse_sqrt|cosine, got {self.schedule!r}")
        if self.mixed_precision not in ("auto", "no", "bf16"):
            raise ValueError(f"TrainConfig.mixed_precision must be auto|no|bf16, got {self.mixed_precision!r}")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "ckpt_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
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
    """In-memory data: ``len`` sampleable positions and a vectorised gather."""

    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray) -> dict: ...


def step_indices(n: int, batch_size: int, seed: int, step: int, micro: int = 0, rank: int = 0) -> np.ndarray:
    """Sample positions of one micro-batch, a pure function of (seed, step, micro, rank)."""
    rng = np.random.default_rng([seed, step, micro, rank])
    return rng.integers(0, n, size=batch_size)


def _step_seed(seed: int, step: int, micro: int, rank: int) -> int:
    return int(np.random.default_rng([seed, step, micro, rank, 7]).integers(0, 2**62))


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


def latest_checkpoint(run_dir: Path) -> Path | None:
    ckpts = sorted((Path(run_dir) / "checkpoints").glob("step-[0-9]*"))
    ckpts = [c for c in ckpts if (c / "state.json").exists() and not c.name.endswith(".tmp")]
    return ckpts[-1] if ckpts else None


def _save_checkpoint(run_dir: Path, step: int, model, ema, optimizer, scheduler, cfg: TrainConfig, extra: dict) -> Path:
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:07d}"
    with atomic_dir(final) as tmp:  # written as step-XXXXXXX.tmp, renamed when complete
        save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
        if ema is not None:
            save_file({k: v.contiguous() for k, v in ema.shadow.items()}, tmp / "ema.safetensors")
        torch.save(
            {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()},
            tmp / "optimizer.pt",
        )
        (tmp / "state.json").write_text(json.dumps({"step": step, "config": _jsonable(cfg.__dict__), **extra}, indent=2))
    for old in sorted(root.glob("step-[0-9]*"))[: -cfg.keep_checkpoints]:
        if old != final and not old.name.endswith(".tmp"):
            shutil.rmtree(old, ignore_errors=True)
    return final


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

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    mp = resolve_mixed_precision(cfg.mixed_precision)
    acc = Accelerator(cpu=not torch.cuda.is_available(), mixed_precision=mp)
    named = params if params is not None else [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("train(): the model has no trainable parameters")
    decay = [p for n, p in named if p.ndim >= 2 and "embedding" not in n and "gate" not in n]
    no_decay = [p for n, p in named if not (p.ndim >= 2 and "embedding" not in n and "gate" not in n)]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr, betas=cfg.betas, foreach=True,  # fused per-group updates (on CPU the default is a Python loop per tensor)
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_at(s, cfg) / cfg.lr)
    start = 0
    ckpt = latest_checkpoint(run_dir)
    if ckpt is not None:
        model.load_state_dict(load_file(ckpt / "model.safetensors"))
        state = torch.load(ckpt / "optimizer.pt", weights_only=False)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start = json.loads((ckpt / "state.json").read_text())["step"]
    ema = None
    if cfg.ema_decay > 0:
        ema = EMA({n: p for n, p in named}, cfg.ema_decay)
        if ckpt is not None and (ckpt / "ema.safetensors").exists():
            ema.shadow = load_file(ckpt / "ema.safetensors")
    model, optimizer, scheduler = acc.prepare(model, optimizer, scheduler)
    named_live = dict(named)

    log = _Logger(run_dir, cfg, acc.is_main_process, start)
    bar = _progress(cfg, start, desc, acc.is_main_process)
    t0, window, step = time.time(), [], start
    try:
        for step in range(start, cfg.steps):
            model.train()
            metrics_sum: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                torch.manual_seed(_step_seed(cfg.seed, step, micro, acc.process_index))
                idx = step_indices(len(data), cfg.batch_size, cfg.seed, step, micro, acc.process_index)
                batch = _to_device(data.batch(idx), acc.device)
                with acc.autocast():
                    loss, metrics = model(batch)
                acc.backward(loss / cfg.grad_accum)
                for k, v in {"loss": loss, **metrics}.items():
                    metrics_sum[k] = metrics_sum.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / cfg.grad_accum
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
            if acc.is_main_process and (done % cfg.ckpt_every == 0 or done == cfg.steps):
                _save_checkpoint(run_dir, done, acc.unwrap_model(model), ema, optimizer, scheduler, cfg, {})
            acc.wait_for_everyone()
    except KeyboardInterrupt:
        # Keep the work: checkpoint the last completed step, then let the interrupt propagate.
        if acc.is_main_process and step > start:
            _save_checkpoint(run_dir, step, acc.unwrap_model(model), ema, optimizer, scheduler, cfg, {"interrupted": True})
        raise
    finally:
        if bar is not None:
            bar.close()
        log.close()
    tail = window[-max(cfg.log_every, 1):]
    return {"step": cfg.steps, "loss": float(np.mean(tail)) if tail else float("nan"), "seconds": time.time() - t0}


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
            self.path.write_text("".join(r + "\n" for r in rows))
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
