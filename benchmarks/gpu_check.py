"""One command that checks the paper preset on a GPU: training throughput, MFU and action latency.

With CUDA (under 8 minutes on one H100, by construction: a few timed steps per row):
  1. stage-1 training samples/s and MFU of the paper preset in bf16 autocast, eager and torch.compile'd
  2. stage-2 training samples/s (adapters + action head on the stage-1 backbone), bf16
  3. action-chunk latency at batch 1: DDIM 5 and DDIM 10 action heads, against denoising the future
     video first (50 DDIM steps of the stage-1 model) and then acting
  4. the single-pass policy's advantage (video+act / ddim-5 latency) for tiny, small and paper
Without CUDA it runs the same rows on the tiny preset (and the ratio on tiny and small) on this CPU,
labels every row with its device and preset, and exits 0. The table is written as JSON too.

    .venv/bin/python benchmarks/gpu_check.py [--out gpu_check.json] [--steps 10] [--batch-size N] [--calls 20]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

import inference  # the sibling benchmark scripts: this folder is sys.path[0] when a script of it runs
import stage1_step
import stage2_step


def stage2_samples_per_s(preset: str, steps: int, batch_size: int, device: str, mixed_precision: str) -> dict:
    """Samples/s of the preset's stage-2 training step (fwd + bwd + AdamW on the trainable parameters)."""
    from vidman.config import WindowConfig
    from vidman.models.vidman import VidManNet
    from vidman.data.windows import WindowSource
    window = WindowConfig(wrist_cameras=("gripperPOV",))
    pcfg, data, normalizer = stage2_step.synthetic_stage2(preset, window)
    net = VidManNet(pcfg).to(device).train()
    opt = torch.optim.AdamW([p for _, p in net.trainable_parameters()], lr=1e-4, foreach=True)
    source = WindowSource(data, window, normalizer=normalizer)
    t_total, t_data, mp = stage1_step.time_steps(net, opt, source, np.random.default_rng(0), steps, batch_size,
                                                 device, mixed_precision)
    out = {"preset": preset, "device": device, "batch": batch_size, "precision": mp,
           "params_M": sum(p.numel() for p in net.parameters()) / 1e6,
           "samples_per_s": batch_size * steps / t_total, "data_share": t_data / t_total}
    if device == "cuda":
        out["peak_memory_GB"] = torch.cuda.max_memory_allocated() / 1e9
    return out


def latency(preset: str, device: str, calls: int) -> list[dict]:
    policy = inference.build_policy(preset, device)
    rows = inference.bench(policy, preset, calls, device, methods=("ddim-5", "ddim-10", "video+act"))
    return [{"preset": r[0], "device": r[1], "method": r[2], "calls": r[3], "p50_ms": r[4], "p90_ms": r[5]} for r in rows]


def section(report: dict, name: str, fn):
    """Run one part of the check; a failure is recorded (and reported) instead of losing the others."""
    t = time.perf_counter()
    try:
        report[name] = fn()
    except Exception as e:  # noqa: BLE001 - the check reports every failure it meets
        report[name] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=5)}
        print(f"[{name}] FAILED: {type(e).__name__}: {e}", file=sys.stderr)
    report.setdefault("seconds", {})[name] = round(time.perf_counter() - t, 1)
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="gpu_check.json")
    ap.add_argument("--steps", type=int, default=10, help="timed training steps per row (3 more warm up)")
    ap.add_argument("--batch-size", type=int, default=None, help="training batch (default: 32 on a GPU, 8 on a CPU)")
    ap.add_argument("--calls", type=int, default=20, help="timed action-chunk calls per row")
    a = ap.parse_args()
    gpu = torch.cuda.is_available()
    device, preset = ("cuda", "paper") if gpu else ("cpu", "tiny")
    batch = a.batch_size or (32 if gpu else 8)
    precision = "bf16" if gpu else "auto"  # the CPU uses the trainer's choice: bf16 only with AMX
    report = {"device": torch.cuda.get_device_name() if gpu else f"CPU ({platform.processor() or platform.machine()}, "
                                                                 f"{torch.get_num_threads()} threads)",
              "preset": preset, "label": "GPU check, paper preset" if gpu else
              "CPU ONLY: tiny preset (no CUDA device); these are not GPU figures", "torch": torch.__version__}
    t0 = time.perf_counter()
    for compiled in (False, True):
        section(report, f"stage1{'_compiled' if compiled else ''}",
                lambda c=compiled: stage1_step.measure(preset, a.steps, batch, device, compile=c, mixed_precision=precision))
    section(report, "stage2", lambda: stage2_samples_per_s(preset, a.steps, batch, device, precision))
    section(report, "latency", lambda: latency(preset, device, a.calls))
    ratio_presets = ("tiny", "small", "paper") if gpu else ("tiny", "small")
    section(report, "ratio", lambda: [{"preset": r["preset"], "device": r["device"], **_ratio(r)} for r in
                                      _pairs(ratio_presets, device, a.calls, report)])
    report["seconds"]["total"] = round(time.perf_counter() - t0, 1)
    Path(a.out).write_text(json.dumps(report, indent=2))
    print_table(report)
    print(f"JSON: {a.out}\nreproduce: .venv/bin/python benchmarks/gpu_check.py " + " ".join(sys.argv[1:]))
    failed = [k for k, v in report.items() if isinstance(v, dict) and "error" in v]
    return 1 if failed else 0


def _pairs(presets, device: str, calls: int, report: dict) -> list[dict]:
    """ddim-5 and video+act latency per preset (the main preset's rows are reused, not re-timed)."""
    out = []
    for p in presets:
        rows = report["latency"] if isinstance(report.get("latency"), list) and p == report["preset"] else None
        if rows is None:
            policy = inference.build_policy(p, device)
            rows = [{"method": r[2], "p50_ms": r[4]} for r in
                    inference.bench(policy, p, max(calls // 2, 5), device, methods=("ddim-5", "video+act"))]
        out.append({"preset": p, "device": device, "rows": {r["method"]: r["p50_ms"] for r in rows}})
    return out


def _ratio(r: dict) -> dict:
    act, video = r["rows"]["ddim-5"], r["rows"]["video+act"]
    return {"ddim5_ms": act, "video_then_act_ms": video, "ratio": video / act}


def print_table(r: dict) -> None:
    print(f"\n{r['label']}  |  {r['device']}  |  torch {r['torch']}")
    print(f"{'what':34} {'precision':>9} {'batch':>5} {'samples/s':>10} {'MFU':>6} {'peak GB':>8}")
    for key, what in (("stage1", "stage-1 train, eager"), ("stage1_compiled", "stage-1 train, torch.compile"),
                      ("stage2", "stage-2 train, eager")):
        row = r.get(key, {})
        if "error" in row:
            print(f"{what + ' (' + r['preset'] + ')':34} FAILED: {row['error'][:60]}")
            continue
        mfu = f"{row['mfu']:.1%}" if row.get("mfu") else "-"
        mem = f"{row['peak_memory_GB']:.1f}" if row.get("peak_memory_GB") else "-"
        print(f"{what + ' (' + r['preset'] + ')':34} {row['precision']:>9} {row['batch']:5d} {row['samples_per_s']:10.1f} "
              f"{mfu:>6} {mem:>8}")
    print(f"\n{'action chunk, batch 1':34} {'p50 ms':>9} {'p90 ms':>9}")
    if isinstance(r.get("latency"), list):
        for row in r["latency"]:
            print(f"{row['method'] + ' (' + row['preset'] + ', ' + row['device'] + ')':34} {row['p50_ms']:9.2f} {row['p90_ms']:9.2f}")
    else:
        print(f"FAILED: {r.get('latency', {}).get('error')}")
    print(f"\n{'single pass vs video first':34} {'ddim-5 ms':>9} {'video+act':>9} {'ratio':>7}")
    if isinstance(r.get("ratio"), list):
        for row in r["ratio"]:
            print(f"{row['preset'] + ' (' + row['device'] + ')':34} {row['ddim5_ms']:9.2f} {row['video_then_act_ms']:9.1f} "
                  f"{row['ratio']:6.1f}x")
    else:
        print(f"FAILED: {r.get('ratio', {}).get('error')}")
    print("seconds per part: " + ", ".join(f"{k} {v}" for k, v in r["seconds"].items()))


if __name__ == "__main__":
    sys.exit(main())
