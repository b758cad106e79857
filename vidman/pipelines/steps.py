"""Single pipeline steps the CLI and the quickstart share: VAE training on a dataset, and a run's
checkpoint as a run directory of its own (evaluation of a run directory: ``vidman.evaluation.runs``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vidman.data.frames import resize_frames
from vidman.data.lerobot import LeRobotMeta, iter_frames
from vidman.errors import InvalidInput, MissingInput
from vidman.evaluation.runs import read_run
from vidman.io import save_json
from vidman.training.configs import VAETrainConfig


def checkpoint_run(run_dir: str | Path, step: int) -> Path:
    """A run directory whose policy is the run's checkpoint at ``step`` (its EMA weights, as the final
    export uses): RUN/curve/step-XXXXXXX with run.json and model/ (the final export's VAE,
    normaliser and text cache, the checkpoint's weights). Every evaluation of a run then works on it
    unchanged; learning curves evaluate one per kept checkpoint."""
    from safetensors.torch import save_file

    from vidman.io import atomic_dir, load_safetensors
    from vidman.training.trainer import checkpoints

    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoints" / f"step-{int(step):07d}"
    if not (ckpt / "state.json").exists():
        kept = [int(c.name.split("-")[1]) for c in checkpoints(run_dir)]
        raise MissingInput(f"{ckpt}: no such checkpoint; kept steps: {kept or 'none'} "
                                "(train with --keep-checkpoints N to keep more)")
    out = run_dir / "curve" / ckpt.name
    if (out / "model" / "model.safetensors").exists():
        return out
    export = load_safetensors(run_dir / "model" / "model.safetensors")
    weights = load_safetensors(ckpt / "model.safetensors")
    if (ckpt / "ema.safetensors").exists():
        weights.update(load_safetensors(ckpt / "ema.safetensors"))
    # the trainer saw the network itself (VidMan) or a wrapper around it (BC's objective: "net." keys)
    prefix = next((p for p in ("", "net.") if all(p + k in weights for k in export)), None)
    if prefix is None:
        missing = sorted(k for k in export if k not in weights and "net." + k not in weights)[:5]
        raise InvalidInput(f"{ckpt}: its weights do not match the export in {run_dir / 'model'} (missing {missing})")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out / "model") as tmp:
        for f in (run_dir / "model").iterdir():
            if f.name != "model.safetensors":
                (tmp / f.name).symlink_to(f.resolve())
        save_file({k: weights[prefix + k].contiguous() for k in export}, tmp / "model.safetensors")
    info = read_run(run_dir)
    save_json(out / "run.json", {**info, "checkpoint": int(step), "of_run": str(run_dir.resolve())})
    for f in ("train_result.json", "metrics.jsonl"):
        if (run_dir / f).exists() and not (out / f).exists():
            (out / f).symlink_to((run_dir / f).resolve())
    return out


def train_vae_on_dataset(data: str, out: str, cfg: VAETrainConfig | None = None, *, progress: bool = True) -> dict:
    """Train the small offline VAE (``cfg``: ``VAETrainConfig.resolve(...)``, default the quickstart's)
    on (a subsample of) a dataset's camera frames.

    ``latent_channels`` and ``block_out_channels`` (encoder widths; their count sets the downsampling)
    shape the VAE: more latent channels keep the 8x8 latent grid (so the STDiT's token count), and
    wider blocks cost more per step."""
    from vidman.models.vae import VAEConfig
    from vidman.training.vae import train_vae

    cfg = cfg or VAETrainConfig()
    meta = LeRobotMeta.load(data)
    keys = [meta.camera_key(c) for c in cfg.cameras] if cfg.cameras else meta.rgb_camera_keys
    if not keys:
        raise InvalidInput(f"{data}: no camera features (video or image) to train a VAE on")
    frames = []
    rng = np.random.default_rng(cfg.seed)
    for key in keys:
        n = meta.total_frames
        take = np.sort(rng.choice(n, size=min(n, cfg.max_frames // len(keys)), replace=False))
        start = 0
        for _, f in iter_frames(meta, key):  # one episode at a time; keep only the sampled frames
            sel = take[(take >= start) & (take < start + len(f))] - start
            start += len(f)
            if len(sel):
                x = resize_frames(torch.from_numpy(f[sel]), cfg.image_size)  # (n, 3, S, S) in [0, 1]
                frames.append((x.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy())
    vae = VAEConfig(image_size=cfg.image_size, latent_channels=cfg.latent_channels,
                    **({"block_out_channels": cfg.block_out_channels} if cfg.block_out_channels else {}))
    return train_vae(np.concatenate(frames), vae, out, steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr,
                     seed=cfg.seed, progress=progress)
