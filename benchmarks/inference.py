"""Latency of one action chunk (batch 1, p50/p90 over N calls), measured side by side:

  vidman      the policy as deployed: one backbone pass at k = K, DDIM action head (default steps)
  ddpm-100    the same model sampling its head with DDPM at 100 steps
  video+act   the explicit alternative the paper argues against: denoise the future video with the
              stage-1 model (50 DDIM steps) first, then one pass to predict the actions

CPU: tiny and small presets with a freshly initialised model (latency does not depend on training).
GPU (when CUDA is present): the paper preset as well. A trained run can be timed with --run RUN_DIR.

    .venv/bin/python benchmarks/inference.py [--presets tiny,small] [--calls 100] [--run RUN_DIR]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.data.normalize import Normalizer
from vidman.models.vae import FrameTokenizer, VAEConfig
from vidman.models.vidman import VidManPolicy, VidManPolicyConfig
from vidman.training.presets import run_preset
from vidman.training.configs import Stage2Config
from vidman.training.stages import stage2_policy_config, world_config_for


def build_policy(preset: str, device: str) -> VidManPolicy:
    """A freshly initialised stage-2 policy as ``finetune`` builds it for ``preset`` (corner + wrist camera)."""
    p = run_preset(preset)
    window = WindowConfig(wrist_cameras=("gripperPOV",))
    vae_cfg = VAEConfig(image_size=p.image_size)
    tok = FrameTokenizer.from_config(vae_cfg)
    lat = p.image_size // vae_cfg.downsample
    text = (120, 4096) if p.text_encoder == "t5" else (1, 384)
    wcfg = world_config_for(window, p, (vae_cfg.latent_channels, lat, lat), text)
    cfg = stage2_policy_config(p, Stage2Config.resolve(preset), wcfg, 4, 4, p.image_size)
    stats = {"action": {"min": -np.ones(4), "max": np.ones(4)}, "observation.state": {"mean": np.zeros(4), "std": np.ones(4)}}
    norm = Normalizer(stats, {"action": "min_max", "observation.state": "mean_std"})
    emb, mask = torch.randn(1, *text), torch.ones(1, text[0], dtype=torch.bool)  # drawn before the network, as ever
    policy = VidManPolicy(VidManPolicyConfig(policy=cfg, instructions=["push the puck to the goal"]), norm, tokenizer=tok,
                          device=device)
    policy.load_text(emb, mask)
    return policy


def explicit_video_then_action(policy: VidManPolicy, obs: dict, history, video_steps: int = 50) -> np.ndarray:
    """Denoise the future latents with the stage-1 model, then predict actions from clean latents."""
    with torch.inference_mode():
        batch = policy.observation_batch(obs, history)
        world = policy.net.world
        batch["video"] = world.sample(batch["video"], batch["text"], batch["text_mask"], steps=video_steps,
                                      generator=history.generator)
        return policy.net.sample_actions(batch, generator=history.generator).cpu().numpy()


def time_calls(fn, calls: int, device: str) -> tuple[float, float]:
    for _ in range(3):
        fn()
    out = []
    for _ in range(calls):
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        out.append((time.perf_counter() - t) * 1000)
    return float(np.percentile(out, 50)), float(np.percentile(out, 90))


def bench(policy: VidManPolicy, label: str, calls: int, device: str,
          methods: tuple[str, ...] = ("vidman", "ddpm-100", "video+act")) -> list[tuple]:
    """(label, device, method, calls, p50 ms, p90 ms) per method: "vidman" (the head's default
    sampler), "ddim-N" / "ddpm-N" (the head with N steps), "video+act" (denoise the video first)."""
    size = policy.input_image_size or policy.cfg.image_size
    rng = np.random.default_rng(0)
    cams = (*policy.cfg.world.window.cameras, *policy.cfg.world.window.wrist_cameras)
    obs = {"images": {c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in cams},
           "state": np.zeros(policy.cfg.state_dim, np.float32), "instruction": policy.known_instructions[0]}
    hist = policy.new_history()
    rows = []
    for name in methods:
        if name == "vidman":
            fn, n = (lambda: policy.predict_action_chunk(obs, hist)), calls
        elif name == "video+act":
            fn, n = (lambda: explicit_video_then_action(policy, obs, hist)), max(calls // 10, 5)
        else:
            kind, steps = name.split("-")
            fn = (lambda k=kind, s=int(steps): policy.predict_action_chunk(obs, hist, steps=s, scheduler=k))
            n = calls if int(steps) <= 10 else max(calls // 4, 5)
        rows.append((label, device, name, n, *time_calls(fn, n, device)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="tiny,small")
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--run", default=None, help="a stage-2 RUN_DIR to time instead of fresh models")
    a = ap.parse_args()
    rows = []
    if a.run:
        rows += bench(VidManPolicy.from_pretrained(f"{a.run}/model"), a.run, a.calls, "cpu")
    else:
        for preset in a.presets.split(","):
            rows += bench(build_policy(preset, "cpu"), preset, a.calls, "cpu")
    if torch.cuda.is_available():
        rows += bench(build_policy("paper", "cuda"), "paper", a.calls, "cuda")
    print(f"{'model':10} {'device':6} {'method':10} {'calls':>5} {'p50 ms':>9} {'p90 ms':>9} {'p50 ratio':>9}")
    base = {}
    for label, dev, name, n, p50, p90 in rows:
        base.setdefault((label, dev), p50)
        print(f"{label[-10:]:10} {dev:6} {name:10} {n:5d} {p50:9.2f} {p90:9.2f} {p50 / base[(label, dev)]:8.1f}x")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    print("reproduce: .venv/bin/python benchmarks/inference.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
