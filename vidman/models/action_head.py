"""Diffusion action head: denoises an action chunk conditioned on VidMan's action tokens.

VidMan (Wen et al., NeurIPS 2024), Stage 2 "Dynamics-modulated Action Stage": the layer-wise
adapters turn h learnable action queries into ``V_action`` (B, h, C_tok); a small
Diffusion-Policy-style head (Chi et al., RSS 2023) then denoises a chunk of h actions with
``L = 100`` diffusion steps, trained with ``|| eps' - pi(noisy_actions, l | V_action) ||^2``.

Facts taken from the authors' released (evaluation) code, see ``docs/METHOD.md`` section 3:
noisy actions are embedded by a zero-initialised linear layer, the diffusion step is embedded
sinusoidally, the head predicts the clean chunk (``prediction_type="sample"``) and samples with
DDIM on a ``squaredcos_cap_v2`` schedule. Both choices are config fields here, so the ablation can
compare epsilon against sample prediction and DDIM against DDPM.

Layout (STYLE.md 5): ``ActionDenoiser`` is the pure network ``(x_k, k, cond) -> (B, h, A)``; the
noise process and the sampler are diffusers' ``DDPMScheduler`` / ``DDIMScheduler`` (same betas);
``DiffusionActionHead`` composes them into ``loss`` and a short numbered ``sample`` loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from vidman.errors import InvalidInput
from vidman.models.init import init_linears_

PREDICTION_TYPES = ("epsilon", "sample")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")
SAMPLERS = ("ddim", "ddpm")


@dataclass
class ActionHeadConfig:
    """Shape, network size and noise process of the diffusion action head."""

    action_dim: int = 4  # A: Meta-World xyz delta + gripper (paper OXE/CALVIN: 7)
    chunk: int = 10  # h: actions per chunk, one per action token (CALVIN: 10)
    cond_dim: int = 256  # C_tok: width of the adapters' action tokens V_action
    hidden: int = 256  # width of the denoiser's per-step tokens (the head is meant to be small)
    depth: int = 2  # transformer layers; self-attention lets the h steps stay mutually consistent
    heads: int = 4  # attention heads per layer; must divide hidden
    train_steps: int = 100  # L: diffusion steps of the noise process (paper: L = 100)
    inference_steps: int = 10  # DDIM steps at inference (released code: 5; 10 is still cheap)
    prediction_type: str = "sample"  # "sample" (released code: predict x0) or "epsilon" (paper's loss)
    beta_schedule: str = "squaredcos_cap_v2"  # the released code's schedule (Diffusion Policy's too)
    clip_sample: bool = True  # actions are normalised to ~[-1, 1], so clipping x0 there is safe
    timestep_spacing: str = "trailing"  # DDIM starts at k = L-1, where the input really is pure noise
    dropout: float = 0.1  # paper stage-2 dropout
    state_dim: int = 0  # proprioception width fed to the head as one extra token (released code); 0 = none

    def __post_init__(self) -> None:
        for name in ("action_dim", "chunk", "cond_dim", "hidden", "depth", "heads", "train_steps"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"ActionHeadConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.state_dim < 0:
            raise InvalidInput(f"ActionHeadConfig.state_dim must be >= 0, got {self.state_dim}")
        if self.hidden % self.heads:
            raise InvalidInput(f"ActionHeadConfig.hidden={self.hidden} is not divisible by heads={self.heads}")
        if not 1 <= self.inference_steps <= self.train_steps:
            raise InvalidInput(
                f"ActionHeadConfig.inference_steps must be in [1, train_steps={self.train_steps}], "
                f"got {self.inference_steps}"
            )
        if self.prediction_type not in PREDICTION_TYPES:
            raise InvalidInput(f"ActionHeadConfig.prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise InvalidInput(f"ActionHeadConfig.beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise InvalidInput(
                f"ActionHeadConfig.timestep_spacing must be one of {TIMESTEP_SPACINGS}, got {self.timestep_spacing!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise InvalidInput(f"ActionHeadConfig.dropout must be in [0, 1), got {self.dropout}")


def timestep_embedding(k: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of integer diffusion steps (DiT / ADM form): (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=k.device) / half)
    args = k.float()[:, None] * freqs[None]  # (B, half)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (B, 2*half)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb  # (B, dim)


class ActionDenoiser(nn.Module):
    """Pure denoiser ``(noisy_actions, k, cond) -> prediction``: a tiny pre-norm transformer over h steps.

    Each of the h tokens is ``zero_linear(x_k[i]) + proj(cond[i]) + pos[i] + mlp(sinusoid(k))``.
    With ``state_dim > 0`` one more token, ``linear(state) + mlp(sinusoid(k))``, goes first: the
    proprioception reaches the head directly, as in the released code, instead of only as one key
    among ~90 in each adapter. Its output is dropped.
    """

    def __init__(self, cfg: ActionHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_embed = nn.Linear(cfg.action_dim, cfg.hidden)
        self.cond_embed = nn.Linear(cfg.cond_dim, cfg.hidden)
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.chunk, cfg.hidden))
        self.step_embed = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden), nn.SiLU(), nn.Linear(cfg.hidden, cfg.hidden))
        self.state_embed = nn.Linear(cfg.state_dim, cfg.hidden) if cfg.state_dim else None
        layer = nn.TransformerEncoderLayer(
            cfg.hidden, cfg.heads, dim_feedforward=4 * cfg.hidden, dropout=cfg.dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm_out = nn.LayerNorm(cfg.hidden)
        self.out = nn.Linear(cfg.hidden, cfg.action_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        # Linear layers: Xavier-uniform weights, zero biases (DiT's basic init).
        init_linears_(self)
        # Step positions: small random values so identical tokens at different steps differ.
        nn.init.normal_(self.pos_embed, std=0.02)
        # Noisy-action embedding: zero (released code), so at init the head reads only V_action and
        # k, and gradients grow the dependence on x_k from nothing instead of from random features.
        nn.init.zeros_(self.action_embed.weight)
        nn.init.zeros_(self.action_embed.bias)

    def forward(
        self,
        noisy_actions: torch.Tensor,  # (B, h, A)
        k: torch.Tensor,  # (B,) integer diffusion steps in [0, L)
        cond: torch.Tensor,  # (B, h, C_tok) V_action
        mask: torch.Tensor | None = None,  # (B, h) bool, True = valid step; padded steps are not attended to
        state: torch.Tensor | None = None,  # (B, state_dim) normalised proprioception, when cfg.state_dim > 0
    ) -> torch.Tensor:
        cfg = self.cfg
        B, h, A = noisy_actions.shape
        if (h, A) != (cfg.chunk, cfg.action_dim):
            raise ValueError(f"noisy_actions has shape {tuple(noisy_actions.shape)}, expected (B, {cfg.chunk}, {cfg.action_dim})")
        if cond.shape != (B, h, cfg.cond_dim):
            raise ValueError(f"cond has shape {tuple(cond.shape)}, expected ({B}, {h}, {cfg.cond_dim})")
        if k.shape != (B,):
            raise ValueError(f"k has shape {tuple(k.shape)}, expected ({B},)")
        t = self.step_embed(timestep_embedding(k, cfg.hidden).to(cond.dtype))  # (B, D)
        x = self.action_embed(noisy_actions) + self.cond_embed(cond) + self.pos_embed + t[:, None]  # (B, h, D)
        pad = None
        if mask is not None:
            # A row with no valid step would attend to nothing (NaN); its outputs are unused, so let it see all.
            pad = ~mask & mask.any(dim=1, keepdim=True)  # (B, h) True = ignore as key
        if self.state_embed is not None:
            if state is None or state.shape != (B, cfg.state_dim):
                got = None if state is None else tuple(state.shape)
                raise ValueError(f"the action head takes proprioception of shape ({B}, {cfg.state_dim}), got {got}")
            x = torch.cat([(self.state_embed(state.to(x.dtype)) + t)[:, None], x], dim=1)  # (B, 1+h, D)
            if pad is not None:
                pad = F.pad(pad, (1, 0), value=False)  # the state token is always attended to
        x = self.blocks(x, src_key_padding_mask=pad)[:, -h:]  # (B, h, D)
        return self.out(self.norm_out(x))  # (B, h, A)


class DiffusionActionHead(nn.Module):
    """Denoiser + noise process (DDPM, for training and 100-step sampling) + DDIM sampler."""

    def __init__(self, cfg: ActionHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.denoiser = ActionDenoiser(cfg)
        kw = dict(
            num_train_timesteps=cfg.train_steps, beta_schedule=cfg.beta_schedule,
            prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample,
        )
        self.noise_scheduler = DDPMScheduler(**kw, variance_type="fixed_small")
        self.ddim = DDIMScheduler(**kw, set_alpha_to_one=True, timestep_spacing=cfg.timestep_spacing)

    def loss(
        self,
        actions: torch.Tensor,  # (B, h, A) normalised to ~[-1, 1]
        cond: torch.Tensor,  # (B, h, C_tok)
        mask: torch.Tensor | None = None,  # (B, h) bool, True = valid step (not episode padding)
        generator: torch.Generator | None = None,  # fixes k and noise, for tests
        state: torch.Tensor | None = None,  # (B, state_dim) proprioception, when cfg.state_dim > 0
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The denoising loss and its metrics, as detached 0-d tensors (no host sync inside the step:
        ``torch.compile`` traces it in one graph; the trainer turns them into floats when it logs)."""
        B, h, A = actions.shape
        if mask is not None and mask.shape != (B, h):
            raise ValueError(f"mask has shape {tuple(mask.shape)}, expected ({B}, {h})")
        noise = randn_tensor(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        k = torch.randint(0, self.cfg.train_steps, (B,), generator=generator, device=generator.device if generator else None)
        k = k.to(actions.device)
        noisy = self.noise_scheduler.add_noise(actions, noise, k)  # (B, h, A)
        pred = self.denoiser(noisy, k, cond, mask, state)  # (B, h, A)
        target = noise if self.cfg.prediction_type == "epsilon" else actions
        err = (pred - target).pow(2)  # (B, h, A)
        if mask is None:
            loss = err.mean()
            valid = err.new_tensor(float(B * h))  # on the loss's device and dtype, like the masked count
        else:
            w = mask.to(err.dtype)[..., None]  # (B, h, 1)
            valid = w.sum().detach()
            loss = (err * w).sum() / (w.sum() * A).clamp_min(1.0)
        return loss, {"action_loss": loss.detach(), "valid_steps": valid}

    def sample(
        self,
        cond: torch.Tensor,  # (B, h, C_tok)
        generator: torch.Generator | None = None,
        steps: int | None = None,  # default: cfg.inference_steps for DDIM, cfg.train_steps for DDPM
        scheduler: str = "ddim",  # "ddim" (deterministic, few steps) or "ddpm" (ancestral, L steps)
        state: torch.Tensor | None = None,  # (B, state_dim) proprioception, when cfg.state_dim > 0
    ) -> torch.Tensor:
        """Denoise a chunk from pure noise. Run under the caller's no_grad / inference_mode."""
        if scheduler not in SAMPLERS:
            raise ValueError(f"scheduler must be one of {SAMPLERS}, got {scheduler!r}")
        sched = self.ddim if scheduler == "ddim" else self.noise_scheduler
        steps = steps if steps is not None else (self.cfg.inference_steps if scheduler == "ddim" else self.cfg.train_steps)
        if not 1 <= steps <= self.cfg.train_steps:
            raise ValueError(f"steps must be in [1, {self.cfg.train_steps}], got {steps}")
        B = cond.shape[0]
        # 1. pure noise at the chunk's shape
        x = randn_tensor((B, self.cfg.chunk, self.cfg.action_dim), generator=generator, device=cond.device, dtype=cond.dtype)
        # 2. the sampler's timesteps, largest first
        sched.set_timesteps(steps)
        for t in sched.timesteps.tolist():
            # 3. predict (x0 or eps) at step t, 4. step to the previous noise level
            k = torch.full((B,), t, device=cond.device, dtype=torch.long)
            out = self.denoiser(x, k, cond, state=state)  # (B, h, A)
            x = sched.step(out, t, x, generator=generator).prev_sample  # (B, h, A)
        return x  # (B, h, A) normalised actions
