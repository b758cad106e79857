"""train_vae: a short real training run on synthetic frames, saved atomically and reloadable."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vidman.models.vae import FrameTokenizer, VAEConfig
from vidman.training.configs import VAETrainConfig
from vidman.training.vae import psnr, train_vae


def _blob_frames(n=48, size=16, seed=0):
    """Smooth coloured blobs on coloured backgrounds (8 numbers per frame)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    frames = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        cx, cy = rng.uniform(0.2, 0.8, 2)
        col, bg = rng.uniform(0, 1, 3), rng.uniform(0.2, 0.8, 3)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.05)[..., None]
        frames[i] = ((bg * (1 - blob) + col * blob) * 255).astype(np.uint8)
    return frames


def test_psnr():
    a = torch.zeros(2, 3, 4, 4)
    assert psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-4)


def test_train_vae_learns_and_saves(tmp_path):
    torch.set_num_threads(1)
    frames = _blob_frames()
    cfg = VAEConfig(image_size=16, block_out_channels=(8, 16), norm_num_groups=8)
    out = tmp_path / "vae"
    out.mkdir()
    (out / "stale.txt").write_text("replaced atomically")
    x = torch.from_numpy(frames).permute(0, 3, 1, 2) / 255
    baseline = psnr(x.mean(0, keepdim=True).expand_as(x), x)  # predict the mean frame: ~14.9 dB
    m = train_vae(frames, cfg, out, VAETrainConfig(steps=150, batch_size=8, lr=3e-3, seed=0), progress=False)
    assert m["psnr_val"] > baseline + 0.7 and m["psnr"] > baseline + 1.0, (m, baseline)
    assert m["scaling_factor"] > 0 and m["latent_shape"] == [4, 8, 8]
    assert not (out / "stale.txt").exists() and not list(tmp_path.glob(".vae.*"))
    assert json.loads((out / "train_vae.json").read_text())["psnr_val"] == m["psnr_val"]
    tok = FrameTokenizer.from_pretrained(out)
    assert tok.scaling_factor == pytest.approx(m["scaling_factor"]) and tok.identity == m["identity"]
    z = tok.encode(frames)
    assert z.std().item() == pytest.approx(1.0, abs=0.1)  # 1/std scaling: unit-variance latents
    assert psnr(tok.decode(z), x) > baseline + 0.7


def test_train_vae_rejects_bad_input(tmp_path):
    cfg = VAEConfig(image_size=16, block_out_channels=(8, 16), norm_num_groups=8)
    with pytest.raises(ValueError, match="uint8"):
        train_vae(np.zeros((4, 16, 16, 3), np.float32), cfg, tmp_path / "v", VAETrainConfig(steps=1))
    with pytest.raises(ValueError, match="pretrained"):
        train_vae(_blob_frames(4), VAEConfig(pretrained="x"), tmp_path / "v", VAETrainConfig(steps=1))
