"""Stage-2 training step time of the tiny preset, this checkout against another commit, in one run.

Each side builds the tiny preset's stage-2 network the way its own ``finetune`` does (at the old
commit: dropout 0.1 everywhere, closed gates, no proprio token in the head), then runs the real
training loop (``vidman.training.trainer.train``: data gather, fwd+bwd, clipping, AdamW, EMA) on
synthetic pre-encoded data. The two sides alternate ``--repeats`` times so that load on the machine
hits both alike; the figure is the ratio of median seconds per step. The loss of both at equal
steps is printed too (the models differ, so it shows the change did not slow learning, not
bit-equality).

    .venv/bin/python benchmarks/stage2_step.py --baseline-rev e2af298 [--steps 40] [--batch-size 32] [--threads 2] [--compile]

``--gelu erf`` makes this checkout's side compute the exact GELU instead of the presets' tanh form
(a change of the network's function, measured, not made). ``--compile`` trains this checkout's side under ``torch.compile`` (``TrainConfig.compile``; the
baseline side as its commit defaults). The one-off compile falls in the untimed first steps.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _synthetic_data(latent: tuple[int, int, int], text: tuple[int, int], frames: int = 4000, episode: int = 100):
    """Pre-encoded random data (EncodedData of 100-frame episodes, corner + gripperPOV latents) and its Normalizer."""
    import numpy as np
    import torch

    from vidman.data.normalize import Normalizer
    try:
        from vidman.data.latents import EncodedData
    except ImportError:  # a baseline commit from before the data path moved to vidman/data
        from vidman.training.data import EncodedData
    ends = np.cumsum(np.full(frames // episode, episode))
    ep = np.repeat(np.arange(frames // episode), episode)
    g = torch.Generator().manual_seed(0)
    data = EncodedData(latents={c: torch.randn(frames, *latent, generator=g) for c in ("corner", "gripperPOV")},
                       state=torch.randn(frames, 4, generator=g), action=torch.rand(frames, 4, generator=g) * 2 - 1,
                       task=torch.zeros(frames, dtype=torch.long), episode=ep, ep_from=(ends - episode)[ep], ep_to=ends[ep],
                       tasks=["t"], text=torch.randn(1, *text, generator=g), text_mask=torch.ones(1, text[0], dtype=torch.bool),
                       fps=20.0)
    stats = {"action": {"min": -np.ones(4), "max": np.ones(4)}, "observation.state": {"mean": np.zeros(4), "std": np.ones(4)}}
    return data, Normalizer(stats, {"action": "min_max", "observation.state": "mean_std"})


def synthetic_stage2(preset: str, window):
    """(PolicyConfig as ``finetune`` builds it for ``preset``, synthetic EncodedData, Normalizer): an 8x
    VAE's latents at the preset's image size, the preset's caption shape (T5 120 x 4096 or pooled MiniLM)."""
    from vidman.training import stages
    from vidman.training.presets import run_preset

    p = run_preset(preset)
    latent = (4, p.image_size // 8, p.image_size // 8)
    text = (120, 4096) if p.text_encoder == "t5" else (1, 384)
    wcfg = stages.world_config_for(window, p, latent, text)
    data, normalizer = _synthetic_data(latent, text, frames=4000 if preset != "paper" else 400)
    if "cfg" in inspect.signature(stages.stage2_policy_config).parameters:  # this checkout: the resolved Stage2Config
        from vidman.training.configs import Stage2Config

        pcfg = stages.stage2_policy_config(p, Stage2Config.resolve(preset), wcfg, 4, 4, p.image_size)
    else:  # a baseline commit: the preset's gate init was the function's default
        pcfg = stages.stage2_policy_config(p, wcfg, 4, 4, p.image_size)
    return pcfg, data, normalizer


def setup(steps: int, batch_size: int, compile: bool = False):
    """(network, WindowSource, TrainConfig) of the tiny preset's stage 2 on synthetic data, as the
    checkout on the path builds them (its own ``finetune``'s construction, at old commits too)."""
    import torch

    from vidman.config import WindowConfig
    from vidman.models.vidman import VidManNet
    from vidman.training import stages
    try:
        from vidman.data.windows import WindowSource
    except ImportError:  # a baseline commit from before the data path moved to vidman/data
        from vidman.training.data import WindowSource
    from vidman.training.presets import run_preset
    from vidman.training.trainer import TrainConfig

    p = run_preset("tiny")
    window = WindowConfig(cameras=("corner",), wrist_cameras=("gripperPOV",))
    if hasattr(stages, "stage2_policy_config"):  # this checkout
        pcfg, data, normalizer = synthetic_stage2("tiny", window)
        schedule = p.stage2_schedule
    else:  # the commits before it: finetune's construction of that time
        data, normalizer = _synthetic_data((4, 8, 8), (1, 384))
        from vidman.models.action_head import ActionHeadConfig
        from vidman.models.adapter import AdapterConfig
        from vidman.models.stdit import stdit_config
        from vidman.models.vidman import PolicyConfig
        from vidman.models.world_model import WorldModelConfig

        s = stdit_config(p.stdit, in_channels=4, input_size=(window.num_frames, 8, 8), caption_channels=384,
                         model_max_length=1, patch_size=(1, 2, 2), **p.stdit_overrides)
        wcfg = WorldModelConfig(stdit=s, window=window, prediction_type=p.prediction_type)
        pcfg = PolicyConfig(world=wcfg, state_dim=4, action_dim=4, image_size=p.image_size,
                            head=ActionHeadConfig(action_dim=4, chunk=window.chunk, cond_dim=s.hidden_size, hidden=p.head_hidden),
                            adapter=AdapterConfig(hidden_size=s.hidden_size, num_heads=s.num_heads, gate_init=0.0))
        schedule = "inverse_sqrt"
    torch.manual_seed(0)
    net = VidManNet(pcfg)
    cfg = TrainConfig(steps=steps, batch_size=batch_size, lr=p.stage2_lr, schedule=schedule, warmup_steps=max(steps // 10, 1),
                      seed=0, log_every=1, ckpt_every=10**9, ema_decay=p.ema_decay, progress=False,
                      **({"compile": True} if compile else {}))
    return net, WindowSource(data, window, normalizer=normalizer), cfg


def worker(steps: int, batch_size: int, out: str, compile: bool = False, gelu: str = "tanh") -> None:
    """Train the tiny preset's stage 2 for ``steps`` steps on synthetic data; write timings as JSON.
    ``gelu="erf"``: every ``nn.GELU`` computes the exact (erf) form instead of its own (the presets'
    tanh form): what that one change of the network's function would buy."""
    import torch
    import torch.nn.functional as F

    from vidman.training.trainer import train

    if gelu == "erf":
        torch.nn.GELU.forward = lambda self, x: F.gelu(x)

    net, source, cfg = setup(steps, batch_size, compile)
    with tempfile.TemporaryDirectory() as run:
        train(net, source, cfg, run, params=net.trainable_parameters())
        rows = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    warm = 5  # the first steps allocate; time the rest
    per_step = (rows[-1]["time"] - rows[warm - 1]["time"]) / (len(rows) - warm)
    Path(out).write_text(json.dumps({"seconds_per_step": per_step, "loss": [r["loss"] for r in rows],
                                     "params": sum(p.numel() for p in net.parameters())}))


def run_side(src: Path, steps: int, batch_size: int, threads: int, compile: bool = False, gelu: str = "tanh") -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        job = json.dumps({"steps": steps, "batch_size": batch_size, "out": f.name, "compile": compile, "gelu": gelu})
        # this script, run by path: its folder is sys.path[0], vidman comes from PYTHONPATH (src's)
        subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", job], env=env, check=True, cwd=src)
        return json.loads(Path(f.name).read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", default="e2af298", help="commit to compare against (default: before issue #15)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="train this checkout's side under torch.compile")
    ap.add_argument("--gelu", choices=["tanh", "erf"], default="tanh",
                    help="erf: this checkout's side computes the exact GELU, not the presets' tanh form (a measurement "
                         "of that change of the network's function; the presets keep tanh)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), a.baseline_rev], check=True)
        try:
            res = {"baseline": [], "this": []}
            for _ in range(a.repeats):
                res["baseline"].append(run_side(base, a.steps, a.batch_size, a.threads))
                res["this"].append(run_side(ROOT, a.steps, a.batch_size, a.threads, a.compile, a.gelu))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    med = {k: statistics.median(r["seconds_per_step"] for r in v) for k, v in res.items()}
    print(f"stage-2 step, tiny preset, batch {a.batch_size}, {a.threads} threads, {a.steps} steps x {a.repeats} alternating runs")
    print(f"{'side':<28} {'params':>9} {'s/step (median)':>16} {'all runs':>22} {'loss @10':>9} {'@' + str(a.steps):>8}")
    for k, label in (("baseline", f"baseline {a.baseline_rev}"), ("this", f"this checkout {head}" + (" compiled" if a.compile else "")
                                                                      + (" erf GELU" if a.gelu == "erf" else ""))):
        r = res[k][0]
        runs = ", ".join(f"{x['seconds_per_step']:.3f}" for x in res[k])
        print(f"{label:<28} {r['params']:>9,} {med[k]:>16.3f} {runs:>22} {r['loss'][9]:>9.4f} {r['loss'][-1]:>8.4f}")
    print(f"speed-up: {med['baseline'] / med['this']:.2f}x")
    print(f"reproduce: .venv/bin/python benchmarks/stage2_step.py --baseline-rev {a.baseline_rev} --steps {a.steps} "
          f"--batch-size {a.batch_size} --threads {a.threads} --repeats {a.repeats}" + (" --compile" if a.compile else "")
          + (" --gelu erf" if a.gelu == "erf" else ""))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:  # one timed side (run_side)
        worker(**json.loads(sys.argv[2]))
    else:
        main()
