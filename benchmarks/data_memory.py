"""Peak memory of encoding and of training's data side as a dataset grows 10x; encode vs decode-only frames/s.

For each size (episodes x frames of 128 px video, one camera) it builds a synthetic v3.0 dataset and
runs three phases, each in a fresh process whose peak resident memory (``ru_maxrss``) is reported:
  decode   every frame decoded (``iter_frames``), nothing kept: the decoder's own cost
  encode   every frame resized to 64 px and VAE-encoded into the latent cache (quickstart-sized VAE)
  train    the cached latents opened (memory-mapped) and 300 batches of 32 stage-1 windows gathered,
           what a training step asks of the data
  pretrain a real stage-1 run (tiny preset, 30 steps of batch 16) on the cached latents: model,
           optimizer and data together
    python benchmarks/data_memory.py                         # 20 and 200 episodes of 50 frames
    python benchmarks/data_memory.py --episodes 20,200 --length 50
Run it with another checkout on PYTHONPATH to compare (older code has no iter_frames: the decode
phase then uses decode_video, which returns every frame at once).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic(root: Path, episodes: int, length: int, size: int = 128) -> Path:
    from vidman.data.lerobot import LeRobotWriter

    feats = {"observation.images.corner": {"dtype": "video", "shape": [size, size, 3]},
             "observation.state": {"dtype": "float32", "shape": [4]}, "action": {"dtype": "float32", "shape": [4]}}
    w = LeRobotWriter(root, fps=20, features=feats, robot_type="sawyer", overwrite=True)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        t = np.arange(length)[:, None, None]
        base = (127 + 100 * np.sin((xx[None] + 2 * t + 30 * e) / 11.0) * np.cos(yy[None] / 13.0)).astype(np.uint8)
        w.add_episode({"observation.images.corner": np.stack([base, np.roll(base, 7, 1), np.roll(base, 13, 2)], -1),
                       "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
                       "action": rng.uniform(-1, 1, size=(length, 4)).astype(np.float32)}, f"task {e % 3}")
    w.finalize()
    return root


def phase(name: str, root: str, cache: str) -> dict:
    """One phase in this process; returns its throughput and this process's peak RSS."""
    import torch

    torch.set_num_threads(1)
    os.environ["VIDMAN_CACHE"] = cache
    from vidman.data import lerobot
    from vidman.models.vae import FrameTokenizer, VAEConfig
    from vidman.data.latents import encode_camera, encode_datasets
    from vidman.data.windows import WindowSource
    from vidman.config import WindowConfig

    meta = lerobot.LeRobotMeta.load(root)
    torch.manual_seed(0)
    tok = FrameTokenizer.from_config(VAEConfig(image_size=64))  # train-vae's default architecture
    out: dict = {"frames": meta.total_frames}
    t0 = time.perf_counter()
    if name == "decode":
        if hasattr(lerobot, "iter_frames"):
            n = sum(len(f) for _, f in lerobot.iter_frames(meta, "observation.images.corner"))
        else:
            n = len(lerobot.decode_video(meta, "observation.images.corner"))
        out["frames_per_s"] = n / (time.perf_counter() - t0)
    elif name == "encode":
        z = encode_camera(meta, "corner", tok, 64)
        out["frames_per_s"] = len(z) / (time.perf_counter() - t0)
    elif name == "pretrain":
        from vidman.training.configs import Stage1Config
        from vidman.training.stages import pretrain

        vae = Path(cache) / "vae"
        if not (vae / "vidman_vae.json").exists():
            tok.save_pretrained(vae)
        t0 = time.perf_counter()
        pretrain([root], Path(cache) / "run", Stage1Config.resolve("tiny", steps=30, batch_size=16, val_every=0, ckpt_every=1000),
                 vae=str(vae), progress=False)
        out["steps_per_s"] = 30 / (time.perf_counter() - t0)
    else:
        class Text:
            def encode(self, texts):
                return torch.zeros(len(texts), 1, 8), torch.ones(len(texts), 1, dtype=torch.bool)

        data = encode_datasets([root], ("corner",), tok, Text(), 64, with_actions=False)
        src = WindowSource(data, WindowConfig(), with_actions=False)
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for _ in range(300):
            b = src.batch(rng.integers(0, len(src), 32))
        out["batches_per_s"] = 300 / (time.perf_counter() - t0)
        out["batch_shape"] = list(b["video"].shape)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", default="20,200", help="comma list of dataset sizes in episodes")
    ap.add_argument("--length", type=int, default=50, help="frames per episode")
    ap.add_argument("--work", default=None, help="directory for datasets and caches (default: a temp dir)")
    ap.add_argument("--phase", nargs=3, default=None, help=argparse.SUPPRESS)  # internal: NAME ROOT CACHE
    a = ap.parse_args()
    if a.phase:
        print(json.dumps(phase(*a.phase)))
        return
    work = Path(a.work or tempfile.mkdtemp(prefix="vidman_mem_"))
    rows = []
    for eps in [int(x) for x in a.episodes.split(",")]:
        root = work / f"ds_{eps}x{a.length}"
        if not (root / "meta/info.json").exists():
            synthetic(root, eps, a.length)
        cache = str(work / f"cache_{eps}")
        subprocess.run(["rm", "-rf", cache], check=True)
        row = {"episodes": eps}
        for name in ("decode", "encode", "train", "pretrain"):
            res = subprocess.run([sys.executable, __file__, "--phase", name, str(root), cache], capture_output=True,
                                 text=True, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
            row[name] = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| episodes | frames | decode frames/s | encode frames/s | peak RSS decode / encode / train / pretrain (MB) |")
    print("|---|---|---|---|---|")
    for r in rows:
        d, e, t, p = r["decode"], r["encode"], r["train"], r["pretrain"]
        print(f"| {r['episodes']} | {d['frames']} | {d['frames_per_s']:.0f} | {e['frames_per_s']:.0f} | "
              f"{d['peak_rss_mb']:.0f} / {e['peak_rss_mb']:.0f} / {t['peak_rss_mb']:.0f} / {p['peak_rss_mb']:.0f} |")
    print(f"\n(python {shlex.join(sys.argv)}; PYTHONPATH={os.environ.get('PYTHONPATH', '')})")


if __name__ == "__main__":
    main()
