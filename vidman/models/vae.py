"""Frame tokenizer: a frozen diffusers ``AutoencoderKL`` turning RGB frames into scaled latents.

References: VidMan section 3.1 (frames -> Stability's ``sd-vae-ft-ema``: 8x spatial downsampling,
4 latent channels, scaling factor 0.18215); latent diffusion (Rombach et al. 2022) for the scaling
factor ``1 / std(latents)``. No pretrained VAE can be downloaded on the CI machine, so a small VAE
trained on the dataset's own frames (:func:`vidman.training.vae.train_vae`) is the offline
default; any diffusers-format AutoencoderKL (local dir or cached hub id) loads with ``load_vae``.

Images are mapped to [-1, 1], which is what an SD VAE was trained on. (The authors' released
VidMan code ImageNet-normalises frames before the VAE, an oddity we do not copy.)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers import AutoencoderKL
from torch import nn

from vidman.errors import InvalidInput, MissingInput
from vidman.io import read_json

CONFIG_NAME = "vidman_vae.json"
SD_VAE_SCALING = 0.18215


@dataclass
class VAEConfig:
    """Either a pretrained AutoencoderKL (``pretrained``) or the shape of a small one to train."""

    pretrained: str | None = None  # local dir or hub id ("stabilityai/sd-vae-ft-ema"); None = build
    subfolder: str | None = None  # e.g. "vae" inside a full diffusers pipeline repo
    allow_download: bool = False  # hub access; off so runs never touch the network by accident
    image_size: int = 64  # frame side the VAE is trained/used at (square)
    latent_channels: int = 4  # C of the latents (SD: 4)
    block_out_channels: tuple[int, ...] = (8, 16, 32, 64)  # encoder widths; len-1 halvings (64 px -> 8x8)
    layers_per_block: int = 1  # resnets per resolution (SD: 2); 1 keeps CPU training quick
    norm_num_groups: int = 8  # GroupNorm groups; must divide every block width
    mid_block_attention: bool = False  # SD uses attention in the mid block; costly and unneeded at 8x8
    scaling_factor: float | None = None  # latent scale: 0.18215 for SD, 1/std(latents) for trained ones

    def __post_init__(self) -> None:
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if self.pretrained is None:
            if not self.block_out_channels:
                raise InvalidInput("VAEConfig.block_out_channels must not be empty")
            bad = [c for c in self.block_out_channels if c % self.norm_num_groups]
            if bad:
                raise InvalidInput(
                    f"VAEConfig.norm_num_groups={self.norm_num_groups} does not divide block_out_channels {bad}"
                )
            if self.image_size % self.downsample:
                raise InvalidInput(
                    f"VAEConfig.image_size={self.image_size} is not divisible by the downsample factor {self.downsample}"
                )
        if self.latent_channels < 1 or self.layers_per_block < 1 or self.image_size < 1:
            raise InvalidInput(
                f"VAEConfig latent_channels/layers_per_block/image_size must be >= 1, got "
                f"{self.latent_channels}/{self.layers_per_block}/{self.image_size}"
            )
        if self.scaling_factor is not None and not self.scaling_factor > 0:
            raise InvalidInput(f"VAEConfig.scaling_factor must be > 0, got {self.scaling_factor}")

    @property
    def downsample(self) -> int:
        """Spatial downsampling factor 2**(len(block_out_channels) - 1)."""
        return 2 ** (len(self.block_out_channels) - 1)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.downsample


def build_vae(cfg: VAEConfig) -> AutoencoderKL:
    """A fresh AutoencoderKL of the configured shape, or the pretrained one."""
    if cfg.pretrained is not None:
        return load_vae(cfg.pretrained, allow_download=cfg.allow_download, subfolder=cfg.subfolder)[0]
    n = len(cfg.block_out_channels)
    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * n,
        up_block_types=("UpDecoderBlock2D",) * n,
        block_out_channels=cfg.block_out_channels,
        layers_per_block=cfg.layers_per_block,
        latent_channels=cfg.latent_channels,
        norm_num_groups=cfg.norm_num_groups,
        sample_size=cfg.image_size,
        scaling_factor=cfg.scaling_factor or 1.0,
        mid_block_add_attention=cfg.mid_block_attention,
    )


def load_vae(
    path_or_id: str | Path, allow_download: bool = False, subfolder: str | None = None
) -> tuple[AutoencoderKL, float]:
    """Load a diffusers-format AutoencoderKL (local dir or hub id) and its scaling factor."""
    path = Path(path_or_id)
    if subfolder is None and path.is_dir() and not (path / "config.json").exists() and (path / "vae").is_dir():
        subfolder = "vae"  # a whole diffusers pipeline dir
    try:
        vae = AutoencoderKL.from_pretrained(
            str(path_or_id), subfolder=subfolder, local_files_only=not allow_download
        )
    except (OSError, ValueError) as e:
        hint = "" if allow_download else " (downloads are off: pass allow_download=True or a local dir)"
        raise MissingInput(f"no diffusers AutoencoderKL at {path_or_id!s}{hint}: {e}") from e
    return vae, float(vae.config.scaling_factor)


def _as_images(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 (N, H, W, 3) or float [0, 1] (N, 3, H, W) -> float [0, 1] (N, 3, H, W)."""
    x = torch.as_tensor(frames)
    if x.dtype == torch.uint8:
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"uint8 frames must be (N, H, W, 3), got {tuple(x.shape)}")
        return x.permute(0, 3, 1, 2).float() / 255.0
    if x.ndim != 4 or x.shape[1] != 3 or not x.is_floating_point():
        raise ValueError(f"float frames must be (N, 3, H, W) in [0, 1], got {tuple(x.shape)} {x.dtype}")
    return x.float()


class FrameTokenizer(nn.Module):
    """Frozen VAE: frames <-> latents scaled by ``scaling_factor``."""

    def __init__(self, vae: AutoencoderKL, scaling_factor: float, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.vae = vae.eval().requires_grad_(False)
        self.scaling_factor = float(scaling_factor)
        self.config = config or VAEConfig(pretrained="<in-memory>", scaling_factor=self.scaling_factor)
        self._identity: str | None = None

    @classmethod
    def from_config(cls, cfg: VAEConfig) -> FrameTokenizer:
        vae = build_vae(cfg)
        scale = cfg.scaling_factor or (float(vae.config.scaling_factor) if cfg.pretrained else 1.0)
        return cls(vae, scale, dataclasses.replace(cfg, scaling_factor=scale))

    def train(self, mode: bool = True) -> FrameTokenizer:  # the VAE stays in eval mode
        super().train(mode)
        self.vae.eval()
        return self

    @property
    def latent_channels(self) -> int:
        return int(self.vae.config.latent_channels)

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    def _param(self) -> torch.Tensor:
        return next(self.vae.parameters())

    @torch.no_grad()
    def encode(
        self, frames: np.ndarray | torch.Tensor, sample: bool = False, batch_size: int = 64,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Frames -> (N, C, h, w) scaled latents (posterior mean unless ``sample``)."""
        x = _as_images(frames)
        p = self._param()
        out = []
        for chunk in x.split(batch_size):
            dist = self.vae.encode(chunk.to(p.device, p.dtype) * 2 - 1).latent_dist  # [-1, 1] in
            z = dist.sample(generator) if sample else dist.mean
            out.append(z.float() * self.scaling_factor)
        return torch.cat(out)  # (N, C, h, w)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor, batch_size: int = 64) -> torch.Tensor:
        """(N, C, h, w) scaled latents -> float [0, 1] frames (N, 3, H, W)."""
        if latents.ndim != 4 or latents.shape[1] != self.latent_channels:
            raise ValueError(f"latents must be (N, {self.latent_channels}, h, w), got {tuple(latents.shape)}")
        p = self._param()
        out = [
            self.vae.decode(z.to(p.device, p.dtype) / self.scaling_factor).sample.float()
            for z in latents.split(batch_size)
        ]
        return ((torch.cat(out) + 1) / 2).clamp(0, 1)

    @property
    def identity(self) -> str:
        """Stable hash of the architecture, scaling factor and weights (the latent-cache key)."""
        if self._identity is None:
            h = hashlib.sha256()
            arch = {k: v for k, v in dict(self.vae.config).items() if not k.startswith("_")}
            arch.pop("scaling_factor", None)  # our scaling factor is the one that counts
            h.update(json.dumps({"arch": arch, "scale": round(self.scaling_factor, 8)}, sort_keys=True, default=str).encode())
            for k, v in sorted(self.vae.state_dict().items()):
                h.update(k.encode())
                h.update(v.detach().cpu().contiguous().float().numpy().tobytes())
            self._identity = "vae-" + h.hexdigest()[:16]
        return self._identity

    def save_pretrained(self, directory: str | Path, extra: dict[str, Any] | None = None) -> Path:
        """Diffusers-format VAE files plus ``vidman_vae.json`` (config, scaling factor, identity)."""
        directory = Path(directory)
        self.vae.save_pretrained(str(directory))
        cfg = dataclasses.replace(self.config, scaling_factor=self.scaling_factor)
        meta = {"config": dataclasses.asdict(cfg), "scaling_factor": self.scaling_factor, "identity": self.identity}
        meta.update(extra or {})
        (directory / CONFIG_NAME).write_text(json.dumps(meta, indent=2))
        return directory

    @classmethod
    def from_pretrained(
        cls, path_or_id: str | Path, allow_download: bool = False, subfolder: str | None = None
    ) -> FrameTokenizer:
        """Our saved tokenizer, or any diffusers AutoencoderKL (its own scaling factor)."""
        meta_path = Path(path_or_id) / CONFIG_NAME
        if meta_path.is_file():
            meta = read_json(meta_path)
            try:
                cfg = VAEConfig(**{**meta["config"], "block_out_channels": tuple(meta["config"]["block_out_channels"])})
                scale = float(meta["scaling_factor"])
            except (KeyError, TypeError) as e:
                raise InvalidInput(f"{meta_path}: malformed tokenizer metadata ({e})") from e
            vae, _ = load_vae(path_or_id)
            return cls(vae, scale, cfg)
        vae, scale = load_vae(path_or_id, allow_download=allow_download, subfolder=subfolder)
        cfg = VAEConfig(
            pretrained=str(path_or_id), subfolder=subfolder, allow_download=allow_download,
            image_size=int(vae.config.sample_size), latent_channels=int(vae.config.latent_channels),
            block_out_channels=tuple(vae.config.block_out_channels),
            layers_per_block=int(vae.config.layers_per_block), norm_num_groups=int(vae.config.norm_num_groups),
            scaling_factor=scale,
        )
        return cls(vae, scale, cfg)


__all__ = ["VAEConfig", "build_vae", "load_vae", "FrameTokenizer", "SD_VAE_SCALING"]
