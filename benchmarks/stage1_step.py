"""Stage-1 training throughput: samples/s of the video diffusion step, and the share spent gathering data.

CPU: the tiny and small presets (and any others given). GPU (when CUDA is present): the paper preset
in bf16 with its samples/s and model FLOPs utilisation (MFU, from 6 * params * tokens + attention).

    .venv/bin/python benchmarks/stage1_step.py [--presets tiny,small] [--steps 20] [--batch-size 32]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.models.world_model import VideoWorldModel
from vidman.data.latents import EncodedData
from vidman.data.windows import WindowSource
from vidman.training.presets import run_preset
from vidman.training.stages import world_config_for
from vidman.training.trainer import resolve_mixed_precision

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}  # dense bf16 FLOP/s


def synthetic_data(latent: tuple[int, int, int], frames: int = 4000, episode: int = 100, text=(1, 384)) -> EncodedData:
    n_ep = frames // episode
    lengths = np.full(n_ep, episode)
    ends = np.cumsum(lengths)
    ep = np.repeat(np.arange(n_ep), episode)
    return EncodedData(latents={"corner": torch.randn(frames, *latent)}, state=None, action=None,
                       task=torch.zeros(frames, dtype=torch.long), episode=ep, ep_from=(ends - lengths)[ep], ep_to=ends[ep],
                       tasks=["t"], text=torch.randn(1, *text), text_mask=torch.ones(1, text[0], dtype=torch.bool), fps=20.0)


def measure(preset: str, steps: int, batch_size: int, device: str, compile: bool = False,
            mixed_precision: str = "auto") -> dict:
    """Samples/s of the preset's stage-1 training step (fwd + bwd + AdamW) on synthetic latents.

    mixed_precision: "auto" is the trainer's choice (bf16 on CUDA and on AMX CPUs), "bf16" or "no"."""
    p = run_preset(preset)
    window = WindowConfig()
    lat = (4, p.image_size // 8, p.image_size // 8)  # an 8x VAE (sd-vae-ft-ema)
    text = text_shape(preset)
    wcfg = world_config_for(window, p, lat, text, prediction_type=p.prediction_type)
    s = wcfg.stdit
    model = VideoWorldModel(wcfg).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, foreach=True)
    forward = torch.compile(model) if compile else model
    source = WindowSource(synthetic_data(lat, text=text), window, with_actions=False)
    rng = np.random.default_rng(0)
    t_total, t_data, amp = time_steps(forward, opt, source, rng, steps, batch_size, device, mixed_precision)
    params = sum(q.numel() for q in model.net.parameters())
    tokens = int(np.prod(s.grid))
    attn = 4 * s.depth * s.hidden_size * (tokens * s.grid[1] * s.grid[2] + tokens * s.grid[0])  # spatial + temporal QK/AV
    flops = 3 * (2 * params * tokens + attn) * batch_size * steps  # forward + backward = 3 x forward
    out = {"preset": preset, "device": device, "batch": batch_size, "params_M": params / 1e6, "tokens": tokens,
           "precision": amp, "compile": compile, "grad_checkpointing": s.grad_checkpointing,
           "samples_per_s": batch_size * steps / t_total, "data_share": t_data / t_total, "mfu": None}
    if device == "cuda":
        name = torch.cuda.get_device_name()
        peak = next((v for k, v in PEAK_BF16.items() if k in name), None)
        out["gpu"] = name
        out["mfu"] = flops / t_total / peak if peak else None
        out["peak_memory_GB"] = torch.cuda.max_memory_allocated() / 1e9
    return out


def text_shape(preset: str) -> tuple[int, int]:
    """(tokens, width) of the preset's caption embeddings: T5 v1.1 XXL 120 x 4096, pooled MiniLM 1 x 384."""
    return (120, 4096) if run_preset(preset).text_encoder == "t5" else (1, 384)


def time_steps(forward, opt, source, rng, steps: int, batch_size: int, device: str, mixed_precision: str = "auto",
               warmup: int = 3) -> tuple[float, float, str]:
    """(seconds of ``steps`` training steps, of which gathering data, precision used); ``warmup``
    steps first (allocation, compilation) are not counted."""
    mp = resolve_mixed_precision(mixed_precision) if device == "cpu" or mixed_precision != "auto" else "bf16"
    amp = torch.autocast(device, dtype=torch.bfloat16, enabled=mp == "bf16")
    t_data = t_total = 0.0
    for i in range(steps + warmup):
        sync(device)
        t0 = time.perf_counter()
        batch = {k: v.to(device, non_blocking=True) for k, v in source.batch(rng.integers(0, len(source), batch_size)).items()}
        sync(device)
        t1 = time.perf_counter()
        with amp:
            loss, _ = forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        sync(device)
        if i >= warmup:
            t_data += t1 - t0
            t_total += time.perf_counter() - t0
    return t_total, t_data, mp


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="tiny,small")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--gpu-batch-size", type=int, default=32)
    a = ap.parse_args()
    rows = [measure(p, a.steps, a.batch_size, "cpu", mixed_precision="no") for p in a.presets.split(",")]
    if torch.cuda.is_available():
        rows.append(measure("paper", a.steps, a.gpu_batch_size, "cuda"))
    print(f"{'preset':8} {'device':6} {'batch':>5} {'params(M)':>9} {'tokens':>6} {'samples/s':>10} {'data share':>10} {'MFU':>6}")
    for r in rows:
        mfu = f"{r['mfu']:.1%}" if r.get("mfu") else "-"
        print(f"{r['preset']:8} {r['device']:6} {r['batch']:5d} {r['params_M']:9.2f} {r['tokens']:6d} "
              f"{r['samples_per_s']:10.1f} {r['data_share']:10.1%} {mfu:>6}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    print("reproduce: .venv/bin/python benchmarks/stage1_step.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
