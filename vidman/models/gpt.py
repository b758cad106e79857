"""VidMan-GPT: the paper's own GPT-style baseline world model (VidMan, NeurIPS 2024, Sec. 4.1).

The paper: "we implemented a GPT-style (VidMan-GPT) policy, as a baseline [...]. This allows us to
compare, in a fair manner, the benefits of simultaneously predicting multiple frames in a
diffusion-like manner versus predicting only the next frame in a GPT-like fashion for modeling
dynamics priors and state representations." Its table puts VidMan-GPT between Octo-base and VidMan
on all four OXE datasets (Bridge MSE 1.5 against VidMan's 0.8).

What is shared with VidMan, so that only the dynamics objective differs:
  * the same VAE latents, window (m + n frames per camera, cameras stacked along time), token grid
    (``STDiTConfig.patch_size``: the GPT takes the STDiT config as its shape), width, depth, heads,
    sin-cos positions, caption path (``CaptionEmbedder`` with its learned null caption, and
    Open-Sora's un-normalised cross-attention in every block) and dropout;
  * the parameter count: a GPT block has no temporal attention and no adaLN table, and the model no
    timestep embedder, so the MLP is widened until the parameters match the STDiT's
    (``matched_mlp_ratio``; tests/models/test_gpt.py prints the ratio for every preset);
  * stage 2 (``models/vidman.py``): the same layer-wise gated adapters, action tokens, proprioception
    and wrist tokens and diffusion action head read this backbone's per-block tokens.

What differs:
  * attention is frame-causal: a token of frame time tau attends to every token (of every camera)
    whose frame time is <= tau, and to all tokens of its own frame; one full attention over the
    window's tokens replaces STDiT's spatial + temporal factorisation;
  * stage 1 predicts the next frame of each camera from the frames up to it (teacher forcing over
    the window) and regresses its latents with an MSE, instead of denoising all n future frames at
    once; with ``WorldModelConfig.residual`` the target is the change from the current frame, times
    ``residual_scale`` (a fresh, zero-initialised output then predicts "no change");
  * stage 2 runs the backbone once on the m history frames alone: no future stand-in (noise or
    zeros) and no diffusion step, since a causal backbone's history tokens are the same whatever
    follows them. ``PolicyConfig`` therefore refuses another ``future_input`` and the
    ``no_adapter`` variant (whose extra tokens are defined on STDiT's block) on this backbone;
  * video prediction (``sample``) rolls out the n future frames one frame time after another; it is
    deterministic, so the DDIM step count and generator are not used.

Where it departs from the paper's VidMan-GPT (Sec. 4.1: "autoregressively predicts the next images and
actions in the first stage [...] We only predict a single frame and the corresponding action. We
discarded the diffusion scheduler and used random masking to reconstruct images to calculate the video
loss"): stage 1 here is video only, like VidMan's own stage 1 (it predicts no action, so it can train on
action-free video, and the two backbones see the same supervision), and it regresses the next frame's
latents without random masking. Actions come from stage 2 alone, as for STDiT.

``WorldModelConfig.prediction_type``, ``num_train_timesteps`` and ``beta_schedule`` are diffusion
settings and do not apply to this backbone.

Shapes: B batch, C latent channels, T stacked frames (cameras x (m + n)), S = H'W' tokens per frame,
D hidden size, L caption tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.utils.checkpoint
from einops import rearrange
from torch import nn

from vidman.errors import InvalidInput
from vidman.models.init import init_caption_mlp_, init_linears_, init_null_caption_, init_patch_embed_, zero_linears_
from vidman.models.stdit import (STDiT, CaptionEmbedder, Mlp, MultiHeadCrossAttention, PatchEmbed3D, STDiTConfig, _heads,
                                 attention, spatial_pos_embed, temporal_pos_embed)

# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass
class GPTConfig:
    """What a FrameGPT has beyond the shape it shares with the STDiT (``WorldModelConfig.stdit``)."""

    mlp_ratio: float  # MLP width / hidden size: ``matched_mlp_ratio`` gives the STDiT's parameter count

    def __post_init__(self) -> None:
        if not self.mlp_ratio > 0:
            raise InvalidInput(f"GPTConfig.mlp_ratio must be > 0, got {self.mlp_ratio!r}")


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _count_on_meta(build) -> int:
    """Parameters of ``build()`` built on the meta device: no memory, even for the paper's size."""
    with torch.device("meta"):
        return parameter_count(build())


def matched_mlp_ratio(shape: STDiTConfig, frames_per_camera: int = 1) -> float:
    """The MLP ratio that gives a FrameGPT of ``shape`` the STDiT's parameter count (to one MLP unit
    per block). The parameters are affine in the MLP width W: depth * (2D + 1) per unit of W."""
    target = _count_on_meta(lambda: STDiT(shape))
    d = shape.hidden_size
    base = _count_on_meta(lambda: FrameGPT(shape, GPTConfig(mlp_ratio=1 / d), frames_per_camera))  # W = 1
    width = 1 + round((target - base) / (shape.depth * (2 * d + 1)))
    if width < 1:
        raise InvalidInput(f"a FrameGPT of {shape} has more parameters than its STDiT even with a 1-wide MLP")
    return width / d


def gpt_config_for(shape: STDiTConfig) -> GPTConfig:
    """The VidMan-GPT settings of a backbone shape: the STDiT's parameter count."""
    return GPTConfig(mlp_ratio=matched_mlp_ratio(shape))


# ---------------------------------------------------------------------------------------------
# Attention mask, block
# ---------------------------------------------------------------------------------------------


def frame_causal_mask(frames: torch.Tensor, frames_per_camera: int, tokens_per_frame: int) -> torch.Tensor:
    """(T,) stacked frame indices -> (T*S, T*S) bool, True = may attend: query frame time >= key frame
    time, the time of stacked frame t being t mod (m + n) (cameras are stacked along time)."""
    time = (frames % frames_per_camera).repeat_interleave(tokens_per_frame)  # (T*S,)
    return time[None, :] <= time[:, None]


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention under a boolean mask (``qkv``, ``proj``, as STDiT's ``Attention``)."""

    def __init__(self, dim: int, num_heads: int, attn_drop: float = 0.0) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.attn_drop = attn_drop
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        q, k, v = (_heads(z, self.num_heads) for z in self.qkv(x).chunk(3, dim=-1))  # (B, h, N, d)
        out = attention(q, k, v, attn_mask=mask, dropout_p=self.attn_drop if self.training else 0.0)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))  # (B, N, D)


class GPTBlock(nn.Module):
    """Pre-norm block: frame-causal self-attention, then STDiT's cross-attention to the caption (no
    norm, no gate, as Open-Sora), then the MLP."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_hidden: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, eps=1e-6)
        self.attn = CausalSelfAttention(hidden_size, num_heads, attn_drop=dropout)
        self.cross_attn = MultiHeadCrossAttention(hidden_size, num_heads, attn_drop=dropout)
        self.norm2 = nn.LayerNorm(hidden_size, eps=1e-6)
        self.mlp = Mlp(hidden_size, mlp_hidden, hidden_size, drop=dropout)

    def forward(self, x: torch.Tensor, y: torch.Tensor, y_mask: torch.Tensor | None, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask)  # (B, T*S, D)
        x = x + self.cross_attn(x, y, y_mask)
        return x + self.mlp(self.norm2(x))


# ---------------------------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------------------------


@dataclass
class GPTState:
    """Everything the blocks need besides the token stream (built once by ``FrameGPT.prepare``)."""

    tokens: torch.Tensor  # (B, T*S, D) patch embeddings + spatial and temporal positions
    y: torch.Tensor  # (B, L, D) projected caption
    y_mask: torch.Tensor | None  # (B, L) bool, True = real token
    mask: torch.Tensor  # (T*S, T*S) bool frame-causal attention mask
    grid: tuple[int, int, int]  # (T, H', W') of the frames given, for unpatchify


class FrameGPT(nn.Module):
    """Frame-causal transformer over VAE latent patches; ``forward = prepare -> blocks -> final``,
    the interface stage 2 reads STDiT through (``prepare``, ``block``, ``blocks``, ``checkpointed``)."""

    def __init__(self, shape: STDiTConfig, gpt: GPTConfig, frames_per_camera: int) -> None:
        super().__init__()
        if shape.patch_size[0] != 1:
            raise InvalidInput(f"VidMan-GPT needs a temporal patch of 1 (one frame per token row), got patch "
                               f"{shape.patch_size}")
        self.config, self.gpt, self.frames_per_camera = shape, gpt, frames_per_camera
        d = shape.hidden_size
        self.x_embedder = PatchEmbed3D(shape.patch_size, shape.in_channels, d)  # clean latents only: C, not 2C
        self.y_embedder = CaptionEmbedder(shape.caption_channels, d, shape.model_max_length, drop=shape.dropout)
        hidden = round(d * gpt.mlp_ratio)
        self.blocks = nn.ModuleList([GPTBlock(d, shape.num_heads, hidden, shape.dropout) for _ in range(shape.depth)])
        self.norm_final = nn.LayerNorm(d, eps=1e-6)
        self.final_linear = nn.Linear(d, math.prod(shape.patch_size) * shape.in_channels)
        gt, gh, gw = shape.grid
        self.register_buffer("pos_embed", spatial_pos_embed(d, gh, gw, shape.space_scale), persistent=False)
        self.register_buffer("pos_embed_temporal", temporal_pos_embed(d, gt, shape.time_scale), persistent=False)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """STDiT's initialisation where the parts are the same; a fresh model outputs exactly zero."""
        # every linear: xavier-uniform weights, zero bias; the patch embedder like a linear layer
        init_linears_(self)
        init_patch_embed_(self.x_embedder.proj)  # like a linear layer over the flattened patch
        init_caption_mlp_(self.y_embedder)  # normal std 0.02
        init_null_caption_(self.y_embedder)  # randn / sqrt(dim), as STDiT's
        # cross-attention outputs start at zero (as STDiT's), and so does the output layer
        zero_linears_(*[b.cross_attn.proj for b in self.blocks], self.final_linear)

    def prepare(self, x: torch.Tensor, y: torch.Tensor, y_mask: torch.Tensor | None = None,
                drop_caption: torch.Tensor | None = None, frames: torch.Tensor | None = None) -> GPTState:
        """Embed latents x (B, C, T, H, W), which are the window's stacked frames ``frames`` ((T,) indices;
        None: all of them, in order). ``drop_caption`` (B,) replaces those captions by the null one."""
        cfg = self.config
        B, T = x.shape[0], x.shape[2]
        if x.ndim != 5 or x.shape[1] != cfg.in_channels:
            raise ValueError(f"FrameGPT input x must be (B, {cfg.in_channels}, T, H, W), got {tuple(x.shape)}")
        L, Dy = self.y_embedder.y_embedding.shape
        if y.ndim != 3 or y.shape[0] != B or tuple(y.shape[1:]) != (L, Dy):
            raise ValueError(f"FrameGPT caption y must be ({B}, {L}, {Dy}), got {tuple(y.shape)}")
        if y_mask is not None:
            y_mask = y_mask.bool()
            if y_mask.shape != (B, L) or not bool(y_mask.any(dim=1).all()):
                raise ValueError(f"FrameGPT y_mask must be ({B}, {L}) with a True in every row, got {tuple(y_mask.shape)}")
        frames = torch.arange(T, device=x.device) if frames is None else frames.to(x.device)
        if frames.shape != (T,) or int(frames.max()) >= self.pos_embed_temporal.shape[0]:
            raise ValueError(f"FrameGPT frames must be {T} indices below {self.pos_embed_temporal.shape[0]}, got {frames.tolist()}")
        _, gh, gw = (n // p for n, p in zip(x.shape[2:], cfg.patch_size))
        if (gh, gw) != cfg.grid[1:]:
            raise ValueError(f"FrameGPT token grid {(gh, gw)} differs from the configured {cfg.grid[1:]}")
        tokens = rearrange(self.x_embedder(x), "b (t s) d -> b t s d", t=T)  # (B, T, S, D)
        tokens = tokens + self.pos_embed[None, None] + self.pos_embed_temporal[frames][None, :, None]
        y = self.y_embedder(y.to(tokens.dtype), None if drop_caption is None else drop_caption.bool())  # (B, L, D)
        return GPTState(tokens=rearrange(tokens, "b t s d -> b (t s) d"), y=y, y_mask=y_mask,
                        mask=frame_causal_mask(frames, self.frames_per_camera, gh * gw), grid=(T, gh, gw))

    def checkpointed(self, fn, *args):
        """``fn(*args)``, under activation checkpointing when the config asks for it in training."""
        if self.config.grad_checkpointing and self.training and torch.is_grad_enabled():
            return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def block(self, i: int, tokens: torch.Tensor, state: GPTState) -> torch.Tensor:
        """Run block i on (B, T*S, D) tokens."""
        return self.checkpointed(self.blocks[i], tokens, state.y, state.y_mask, state.mask)

    def final(self, tokens: torch.Tensor, state: GPTState) -> torch.Tensor:
        """(B, T*S, D) -> (B, C, T, H, W): at frame t, the prediction of the camera's next frame."""
        pt, ph, pw = self.config.patch_size
        gt, gh, gw = state.grid
        out = self.final_linear(self.norm_final(tokens))  # (B, T*S, ph*pw*C)
        return rearrange(out, "b (nt nh nw) (pt ph pw c) -> b c (nt pt) (nh ph) (nw pw)",
                         nt=gt, nh=gh, nw=gw, pt=pt, ph=ph, pw=pw)

    def forward(self, x: torch.Tensor, y: torch.Tensor, y_mask: torch.Tensor | None = None,
                drop_caption: torch.Tensor | None = None, frames: torch.Tensor | None = None) -> torch.Tensor:
        state = self.prepare(x, y, y_mask, drop_caption, frames)
        tokens = state.tokens
        for i in range(len(self.blocks)):
            tokens = self.block(i, tokens, state)
        return self.final(tokens, state)  # (B, C, T, H, W)


# ---------------------------------------------------------------------------------------------
# The stage-1 world model
# ---------------------------------------------------------------------------------------------


class GPTWorldModel(nn.Module):
    """FrameGPT + next-frame regression; ``forward(batch) -> (loss, metrics)`` for the trainer, the
    interface of ``VideoWorldModel`` (``net``, ``hist_mask``, ``sample``) for stage 2 and evaluation."""

    def __init__(self, cfg) -> None:  # cfg: WorldModelConfig with cfg.gpt set
        super().__init__()
        if cfg.gpt is None:
            raise InvalidInput("GPTWorldModel needs WorldModelConfig.gpt (a GPTConfig); None is the STDiT backbone")
        self.cfg = cfg
        per = cfg.window.num_frames
        self.net = FrameGPT(cfg.stdit, cfg.gpt, per)
        self.register_buffer("hist_mask", cfg.history_mask(), persistent=False)
        src = [t for t in range(cfg.frames_per_sample) if t % per < per - 1]  # frames that have a next one
        self.register_buffer("src", torch.tensor(src), persistent=False)  # (cameras * (m+n-1),)

    def next_frames(self, video: torch.Tensor, text, text_mask, drop_caption=None) -> torch.Tensor:
        """(B, C, T, H, W) -> (B, C, T, H, W): at frame t, the predicted latents of frame t + 1 (of the same
        camera; meaningless at each camera's last frame), from frames <= t."""
        out = self.net(video, text, text_mask, drop_caption).float()
        return video + out / self.cfg.residual_scale if self.cfg.residual else out

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        video = batch["video"]  # (B, C, T, H, W) clean latents; teacher forcing over the window
        b = video.shape[0]
        drop = torch.rand(b, device=video.device) < self.cfg.caption_dropout if self.training else None
        out = self.net(video, batch["text"], batch.get("text_mask"), drop)[:, :, self.src].float()  # (B, C, T', H, W)
        src, tgt = video[:, :, self.src].float(), video[:, :, self.src + 1].float()
        target = (tgt - src) * self.cfg.residual_scale if self.cfg.residual else tgt
        err = ((out - target) ** 2).mean(dim=(1, 3, 4))  # (B, T')
        weight = ~batch["video_is_pad"][:, self.src + 1]  # a padded (clamped) target carries no signal
        if self.cfg.loss_frames == "future":
            weight = weight & ~self.hist_mask[self.src + 1].view(1, -1)
        weight = weight.float()
        return (err * weight).sum() / weight.sum().clamp_min(1.0), {}

    def history_state(self, video: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor | None) -> GPTState:
        """The stage-2 pass's input: the history frames of ``video`` (B, C, T, H, W) alone, at their window
        positions, caption kept."""
        idx = self.hist_mask.nonzero().squeeze(1)  # (cameras * m,) stacked indices
        keep = torch.zeros(video.shape[0], dtype=torch.bool, device=video.device)
        return self.net.prepare(video[:, :, idx], text, text_mask, drop_caption=keep, frames=idx)

    @torch.no_grad()
    def sample(self, video: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor | None = None, steps: int = 50,
               guidance: float = 1.0, generator: torch.Generator | None = None) -> torch.Tensor:
        """Predict the future frames of ``video`` (B, C, T, H, W) from its history frames, one frame time
        after another (``VideoWorldModel.sample``'s interface: history copied, future predicted).
        Deterministic: ``steps`` and ``generator`` are not used. ``guidance`` != 1 mixes the conditional and
        null-caption predictions (classifier-free guidance)."""
        del steps, generator
        w, b = self.cfg.window, video.shape[0]
        x = torch.where(self.hist_mask.view(1, 1, -1, 1, 1), video, torch.zeros_like(video))
        for j in range(w.history, w.num_frames):  # 1. each future frame time, every camera at once
            if guidance == 1.0:
                nxt = self.next_frames(x, text, text_mask)
            else:  # 2. classifier-free guidance: conditional and null-caption passes in one batch
                drop = torch.cat([torch.zeros(b, dtype=torch.bool), torch.ones(b, dtype=torch.bool)]).to(video.device)
                tm = None if text_mask is None else text_mask.repeat(2, 1)
                e = self.next_frames(x.repeat(2, 1, 1, 1, 1), text.repeat(2, 1, 1), tm, drop)
                nxt = e[b:] + guidance * (e[:b] - e[b:])
            cols = torch.arange(len(w.cameras), device=video.device) * w.num_frames + j  # frame time j of each camera
            x[:, :, cols] = nxt[:, :, cols - 1].to(x.dtype)  # 3. predicted from frame time j - 1
        return x


__all__ = ["GPTConfig", "FrameGPT", "GPTState", "GPTWorldModel", "frame_causal_mask", "matched_mlp_ratio",
           "gpt_config_for", "parameter_count"]
