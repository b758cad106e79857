"""Train a small AutoencoderKL on dataset frames (the offline stand-in for sd-vae-ft-ema).

One short loop: MSE (or L1) reconstruction + a small KL term (latent-diffusion's KL-regularised
autoencoder, without the GAN/LPIPS terms, which need downloaded weights). After training, the
latent scaling factor is set to 1 / std of the training latents (Rombach et al. 2022, as SD's
0.18215 was obtained), held-out PSNR is measured, and the :class:`FrameTokenizer` is written to
``out_dir`` atomically (a temporary sibling dir renamed into place). ``train_vae_on_dataset`` samples
the frames from a LeRobot dataset (``vidman train-vae``, the quickstart's and ablate's VAE phase).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vidman.data.frames import resize_frames
from vidman.data.video_folder import load_source, source_frames
from vidman.errors import InvalidInput
from vidman.io import atomic_dir
from vidman.models.vae import FrameTokenizer, VAEConfig, build_vae
from vidman.training.configs import VAETrainConfig


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0, 1] (mean over the whole batch)."""
    mse = F.mse_loss(a.float(), b.float()).item()
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


def _resize(frames: torch.Tensor, size: int) -> torch.Tensor:
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    return F.interpolate(frames, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def train_vae(frames: np.ndarray, cfg: VAEConfig, out_dir: str | Path, train: VAETrainConfig | None = None, *,
              kl_weight: float = 1e-6, val_fraction: float = 0.1, sample_posterior: bool = False,
              recon_loss: str = "mse", progress: bool = True) -> dict:
    """Train the VAE ``cfg`` on uint8 (N, H, W, 3) frames with ``train``'s steps, batch, LR and seed
    (``VAETrainConfig``: the quickstart's by default, as for every entry point); returns {psnr,
    psnr_val, scaling_factor, ...} and writes the tokenizer to ``out_dir``."""
    train = train or VAETrainConfig()
    if cfg.pretrained is not None:
        raise ValueError(f"train_vae builds a VAE from scratch; VAEConfig.pretrained={cfg.pretrained!r} must be None")
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"train_vae frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    if len(frames) < 2:
        raise ValueError(f"train_vae needs at least 2 frames (train + held-out), got {len(frames)}")
    if recon_loss not in ("mse", "l1"):
        raise ValueError(f"train_vae recon_loss must be 'mse' or 'l1', got {recon_loss!r}")

    g = torch.Generator().manual_seed(train.seed)
    torch.manual_seed(train.seed)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0  # (N, 3, H, W) in [0, 1]
    x = _resize(x, cfg.image_size)
    perm = torch.randperm(len(x), generator=g)
    n_val = max(1, int(round(len(x) * val_fraction)))
    val, fit = x[perm[:n_val]], x[perm[n_val:]]

    vae = build_vae(cfg).train()
    start = time.time()
    _fit(vae, fit, train, g, kl_weight, sample_posterior, recon_loss, progress)
    vae.eval()
    with torch.no_grad():
        tok = FrameTokenizer(vae, 1.0, cfg)
        lat = tok.encode(fit)  # unscaled posterior means
        scaling = float(1.0 / lat.std().clamp_min(1e-6))
        tok = FrameTokenizer(vae, scaling, dataclasses.replace(cfg, scaling_factor=scaling))
        metrics = {
            "psnr": psnr(tok.decode(tok.encode(fit[:256])), fit[:256]),
            "psnr_val": psnr(tok.decode(tok.encode(val)), val),
            "scaling_factor": scaling,
            "steps": train.steps,
            "train_frames": len(fit),
            "val_frames": len(val),
            "seconds": time.time() - start,
            "latent_shape": list(lat.shape[1:]),
        }
    vae.config.scaling_factor = scaling  # diffusers config agrees with ours

    with atomic_dir(out_dir) as tmp:
        tok.save_pretrained(tmp, extra={"train": metrics})
        (tmp / "train_vae.json").write_text(json.dumps(metrics, indent=2))
    metrics["identity"] = tok.identity
    return metrics


def _fit(vae, frames: torch.Tensor, train: VAETrainConfig, g: torch.Generator, kl_weight: float,
         sample_posterior: bool, recon_loss: str, progress: bool) -> None:
    """The VAE's optimisation: AdamW, 50-step warm-up, cosine to a tenth of the LR, reconstruction + KL."""
    steps, lr = train.steps, train.lr
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    start = time.time()
    log_every = max(1, steps // 10)
    for step in range(steps):
        lr_now = lr * min(1.0, (step + 1) / 50) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        for group in opt.param_groups:
            group["lr"] = lr_now
        batch = frames[torch.randint(len(frames), (train.batch_size,), generator=g)] * 2 - 1  # [-1, 1]
        post = vae.encode(batch).latent_dist
        # decoding the posterior mean (KL still bounds the latents) learns far faster on CPU than
        # decoding samples, and the tokenizer encodes with the mean anyway
        recon = vae.decode(post.sample() if sample_posterior else post.mean).sample
        rec = F.mse_loss(recon, batch) if recon_loss == "mse" else F.l1_loss(recon, batch)
        kl = post.kl().mean()  # summed over latent dims, mean over the batch
        loss = rec + kl_weight * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 5.0)
        opt.step()
        if progress and (step % log_every == 0 or step == steps - 1):
            print(f"vae step {step:5d}  {recon_loss} {rec.item():.4f}  kl {kl.item():.4f}  {time.time() - start:.0f}s", flush=True)


__all__ = ["train_vae", "psnr"]


def train_vae_on_dataset(data: str, out: str, cfg: VAETrainConfig | None = None, *, progress: bool = True) -> dict:
    """Train the small offline VAE (``cfg``: ``VAETrainConfig.resolve(...)``, default the quickstart's)
    on (a subsample of) a dataset's camera frames.

    ``latent_channels`` and ``block_out_channels`` (encoder widths; their count sets the downsampling)
    shape the VAE: more latent channels keep the 8x8 latent grid (so the STDiT's token count), and
    wider blocks cost more per step."""
    cfg = cfg or VAETrainConfig()
    meta = load_source(data)  # a LeRobot dataset or a video index
    keys = [meta.camera_key(c) for c in cfg.cameras] if cfg.cameras else meta.rgb_camera_keys
    if not keys:
        raise InvalidInput(f"{data}: no camera features (video or image) to train a VAE on")
    frames = []
    rng = np.random.default_rng(cfg.seed)
    for key in keys:
        n = meta.total_frames
        take = np.sort(rng.choice(n, size=min(n, cfg.max_frames // len(keys)), replace=False))
        start = 0
        for _, f in source_frames(meta, key):  # one episode (or block) at a time; keep only the sampled frames
            sel = take[(take >= start) & (take < start + len(f))] - start
            start += len(f)
            if len(sel):
                x = resize_frames(torch.from_numpy(f[sel]), cfg.image_size)  # (n, 3, S, S) in [0, 1]
                frames.append((x.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy())
    vae = VAEConfig(image_size=cfg.image_size, latent_channels=cfg.latent_channels,
                    **({"block_out_channels": cfg.block_out_channels} if cfg.block_out_channels else {}))
    return train_vae(np.concatenate(frames), vae, out, cfg, progress=progress)
