"""Stage 1, the dynamics-aware visionary stage (VidMan, NeurIPS 2024, Sec. 3.2).

Video latents ``V_s = [V_h, V_f]`` (m history + n future frames per camera, cameras stacked along
time) are noised to ``V_s^k``; the history latents, zero-padded to all frames, are concatenated on
the channel axis, and the STDiT predicts the noise: ``|| eps - eps_theta([V_s^k ; V_h], y, k) ||^2``
(the paper's loss; ``prediction_type`` also offers v- and x0-prediction).
The network (``STDiT``), the noise process (diffusers' ``DDPMScheduler``) and the sampler
(``sample``: numbered DDIM steps with classifier-free guidance) are kept apart.
``build_world_model`` builds the paper's GPT-style baseline instead (``WorldModelConfig.gpt``,
models/gpt.py), and ``save_world_model`` / ``load_world_model`` store either.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from safetensors.torch import save_file
from torch import nn

from vidman.config import WindowConfig, from_dict, to_dict
from vidman.errors import InvalidInput
from vidman.io import atomic_dir, load_safetensors, read_model_config
from vidman.models.gpt import GPTConfig
from vidman.models.stdit import STDiT, STDiTConfig

WORLD_FORMAT = "vidman-world-model/1"


PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")


@dataclass
class WorldModelConfig:
    stdit: STDiTConfig  # the denoiser (with ``gpt``: the GPT's shape); input_size[0] must equal frames_per_sample
    window: WindowConfig = field(default_factory=WindowConfig)  # which frames a sample holds
    loss_frames: str = "future"  # "future": loss on future frames only; "all": history frames too (paper: all of V_s)
    num_train_timesteps: int = 1000  # K (paper: 1000)
    beta_schedule: str = "linear"  # Open-Sora v1.0: linear betas 1e-4..2e-2
    caption_dropout: float = 0.1  # replace the caption by the learned null embedding (CFG)
    # what the STDiT predicts: "epsilon" (the paper's loss), "v_prediction" (Salimans & Ho 2022) or
    # "sample" (x0). With history conditioning the future is nearly determined, and an epsilon network
    # must then be exact at high noise, where an error e becomes an x0 error e*sqrt((1-a)/a) (61x at
    # k=900): short CPU runs sample much better with "v_prediction" (README, stage 1). The stage-2 policy
    # only reads the backbone's features, so any of the three fine-tunes the same way.
    prediction_type: str = "epsilon"
    # residual diffusion (after Yang et al. 2022, "Diffusion probabilistic modeling for video
    # generation"): diffuse the change of every frame from its camera's last history frame, times
    # ``residual_scale`` (``pretrain`` sets it to 1/std of the training residuals), instead of the
    # latents themselves. The freshly zero-initialised STDiT then predicts "no change", i.e. starts
    # at the copy-last-frame baseline. Off = the paper.
    residual: bool = False
    residual_scale: float = 1.0
    # the backbone: None = the STDiT video diffusion (VidMan); a GPTConfig = VidMan-GPT, the paper's
    # next-frame baseline (models/gpt.py), which takes ``stdit`` as its shape (token grid, width, depth,
    # heads, caption). None rather than a name, so that runs recorded before the field resume unchanged.
    gpt: GPTConfig | None = None

    def __post_init__(self) -> None:
        if self.loss_frames not in ("future", "all"):
            raise InvalidInput(f"WorldModelConfig.loss_frames must be 'future' or 'all', got {self.loss_frames!r}")
        if not self.residual_scale > 0:
            raise InvalidInput(f"WorldModelConfig.residual_scale must be > 0, got {self.residual_scale}")
        if self.prediction_type not in PREDICTION_TYPES:
            raise InvalidInput(f"WorldModelConfig.prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        if self.stdit.input_size[0] != self.frames_per_sample:
            raise InvalidInput(
                f"STDiT input_size[0]={self.stdit.input_size[0]} but the window gives "
                f"{self.frames_per_sample} frames ({len(self.window.cameras)} cameras x {self.window.num_frames})"
            )

    @property
    def backbone(self) -> str:
        return "stdit" if self.gpt is None else "gpt"

    @property
    def frames_per_sample(self) -> int:
        return len(self.window.cameras) * self.window.num_frames

    def history_mask(self) -> torch.Tensor:
        """(T,) bool: which of the stacked frames are history frames (first m of each camera block)."""
        m, per = self.window.history, self.window.num_frames
        return torch.tensor([(t % per) < m for t in range(self.frames_per_sample)])


def history_condition(video: torch.Tensor, hist_mask: torch.Tensor) -> torch.Tensor:
    """Zero-padded history latents: video (B, C, T, H, W), hist_mask (T,) -> (B, C, T, H, W)."""
    return video * hist_mask.to(video.device, video.dtype).view(1, 1, -1, 1, 1)


def history_anchor(video: torch.Tensor, window: WindowConfig) -> torch.Tensor:
    """Each frame's camera's last history frame (cameras stacked along time), (B, C, T, H, W) -> same shape."""
    m, per = window.history, window.num_frames
    cams = video.unflatten(2, (-1, per))  # (B, C, cams, per, H, W)
    return cams[:, :, :, m - 1:m].expand_as(cams).flatten(2, 3)


class VideoWorldModel(nn.Module):
    """STDiT + DDPM noise process; ``forward(batch) -> (loss, metrics)`` for the trainer."""

    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        self.cfg = cfg
        self.net = STDiT(cfg.stdit)
        # latents are scaled to unit variance, so x0 must not be clipped to [-1, 1] while sampling
        # (diffusers' default clip_sample=True silently destroys ~30% of the values)
        self.scheduler = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                                       clip_sample=False, prediction_type=cfg.prediction_type)
        self.register_buffer("hist_mask", cfg.history_mask(), persistent=False)

    def denoise(self, noisy: torch.Tensor, cond: torch.Tensor, k: torch.Tensor, text, text_mask, drop_caption=None):
        """The network's prediction (eps, v or x0, per ``prediction_type``) for noisy (B, C, T, H, W) given
        the history condition (B, C, T, H, W)."""
        out = self.net(torch.cat([noisy, cond], dim=1), k, text, text_mask, drop_caption=drop_caption)
        return out[:, : noisy.shape[1]]  # drop the learned-sigma half when present

    def anchor(self, video: torch.Tensor) -> torch.Tensor:
        return history_anchor(video, self.cfg.window)

    def to_diffused(self, video: torch.Tensor) -> torch.Tensor:
        """What the noise process runs on: the latents, or their scaled residual when ``residual``."""
        if not self.cfg.residual:
            return video
        return (video - self.anchor(video)) * self.cfg.residual_scale

    def from_diffused(self, x: torch.Tensor, video: torch.Tensor) -> torch.Tensor:
        """Inverse of ``to_diffused``, anchored on ``video``'s history frames."""
        if not self.cfg.residual:
            return x
        return x / self.cfg.residual_scale + self.anchor(video)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        video = batch["video"]  # (B, C, T, H, W) clean latents
        b = video.shape[0]
        cond = history_condition(video, self.hist_mask)
        x0 = self.to_diffused(video)
        noise = torch.randn_like(x0)
        k = torch.randint(0, self.cfg.num_train_timesteps, (b,), device=video.device)
        noisy = self.scheduler.add_noise(x0, noise, k)
        drop = torch.rand(b, device=video.device) < self.cfg.caption_dropout if self.training else None
        pred = self.denoise(noisy, cond, k, batch["text"], batch.get("text_mask"), drop)
        err = ((pred.float() - self.target(x0, noise, k).float()) ** 2).mean(dim=(1, 3, 4))  # (B, T)
        weight = ~batch["video_is_pad"]  # (B, T) padded (clamped) frames carry no signal
        if self.cfg.loss_frames == "future":
            weight = weight & ~self.hist_mask.view(1, -1)
        weight = weight.float()
        loss = (err * weight).sum() / weight.sum().clamp_min(1.0)
        return loss, {}

    def target(self, video: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """The regression target of ``prediction_type``: the noise, the velocity or the clean latents."""
        if self.cfg.prediction_type == "epsilon":
            return noise
        if self.cfg.prediction_type == "v_prediction":
            return self.scheduler.get_velocity(video, noise, k)
        return video

    @torch.no_grad()
    def sample(
        self,
        video: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor | None = None,
        steps: int = 50,
        guidance: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Predict the future frames of ``video`` (B, C, T, H, W) from its history frames.

        Only the history frames of ``video`` are read. DDIM with ``steps`` steps (1 = the one-shot
        posterior-mean estimate, the best in PSNR; 50 = a sample); classifier-free
        guidance with scale ``guidance`` (1.0 = conditional only). Returns (B, C, T, H, W) with the
        history frames copied from the input and the future frames predicted.
        """
        # "trailing" spacing starts at k = K-1 for any step count (diffusers' default "leading" starts at
        # K - K/steps: k = 0 for one step), so steps=1 returns the network's estimate of the
        # posterior-mean future, E[V_f | V_h, y], and more steps draw a sharper sample (Lin et al. 2024)
        sched = DDIMScheduler.from_config(self.scheduler.config, timestep_spacing="trailing")
        sched.set_timesteps(steps, device=video.device)
        cond = history_condition(video, self.hist_mask)
        x = torch.randn(video.shape, generator=generator, device=video.device, dtype=video.dtype)
        b = video.shape[0]
        for k in sched.timesteps:  # 1. denoise from pure noise, newest step first
            kk = k.expand(b).to(video.device)
            if guidance == 1.0:
                pred = self.denoise(x, cond, kk, text, text_mask)
            else:  # 2. classifier-free guidance: conditional and null-caption passes in one batch
                drop = torch.cat([torch.zeros(b, dtype=torch.bool), torch.ones(b, dtype=torch.bool)]).to(video.device)
                tm = None if text_mask is None else text_mask.repeat(2, 1)
                e = self.denoise(x.repeat(2, 1, 1, 1, 1), cond.repeat(2, 1, 1, 1, 1), kk.repeat(2), text.repeat(2, 1, 1), tm, drop)
                pred = e[b:] + guidance * (e[:b] - e[b:])
            x = sched.step(pred, k, x).prev_sample
        hist = self.hist_mask.view(1, 1, -1, 1, 1)
        return torch.where(hist, video, self.from_diffused(x, video))  # 3. keep the true history


def build_world_model(cfg: WorldModelConfig) -> nn.Module:
    """The stage-1 model of ``cfg``: ``VideoWorldModel`` (STDiT), or ``GPTWorldModel`` when ``cfg.gpt`` is set."""
    if cfg.gpt is None:
        return VideoWorldModel(cfg)
    from vidman.models.gpt import GPTWorldModel

    return GPTWorldModel(cfg)


def mse_per_frame(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, C, T, H, W) pair -> (T,) mean squared error per frame (diagnostics)."""
    return F.mse_loss(a.float(), b.float(), reduction="none").mean(dim=(0, 1, 3, 4))


# -- the stage-1 model directory -------------------------------------------------------------------

def save_world_model(model: VideoWorldModel, path: Path, tokenizer, text_cfg, image_size: int) -> None:
    """RUN_DIR/model of a stage-1 run, written atomically: config.json, model.safetensors, vae/."""
    with atomic_dir(path) as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
        tokenizer.save_pretrained(tmp / "vae")
        (tmp / "config.json").write_text(json.dumps({"format": WORLD_FORMAT, "world": to_dict(model.cfg),
                                                     "text": to_dict(text_cfg), "image_size": image_size}, indent=2))


def world_model_meta(run_or_model_dir: str | Path) -> tuple[Path, dict]:
    """(the model directory, its config.json) of a stage-1 run or model directory, format checked."""
    path = Path(run_or_model_dir)
    path = path / "model" if (path / "model" / "config.json").exists() else path
    return path, read_model_config(path, WORLD_FORMAT, "vidman stage-1 model (did `vidman pretrain` finish?)")


def load_world_model(run_or_model_dir: str | Path):
    """(VideoWorldModel or GPTWorldModel with EMA weights, FrameTokenizer, TextConfig, image_size) from a stage-1 run."""
    from vidman.models.text import TextConfig
    from vidman.models.vae import FrameTokenizer

    path, meta = world_model_meta(run_or_model_dir)
    model = build_world_model(from_dict(WorldModelConfig, meta["world"]))
    model.load_state_dict(load_safetensors(path / "model.safetensors"))
    return model.eval(), FrameTokenizer.from_pretrained(path / "vae"), from_dict(TextConfig, meta["text"]), meta["image_size"]
