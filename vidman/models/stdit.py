"""STDiT: the spatial-temporal diffusion transformer that VidMan uses as its video world model.

References:
- VidMan (Wen et al., NeurIPS 2024), section 3.1: Open-Sora v1.0 STDiT reduced to 12 layers,
  hidden 1152, 16 heads; input = noisy latents channel-concatenated with zero-padded history
  latents (2C channels); language by cross-attention; epsilon-prediction loss.
- Open-Sora v1.0 (hpcaitech), ``opensora/models/stdit/stdit.py`` and ``layers/blocks.py``: the
  block below follows it exactly (adaLN-single, spatial attention, temporal attention on the
  un-normalised residual stream with the temporal position embedding added in block 0 only,
  cross-attention without norm or gate, GELU-tanh MLP), and every parameter carries Open-Sora's
  key name so its checkpoints load by copy (:func:`load_opensora_checkpoint`).
- PixArt-alpha (adaLN-single, caption embedder, T2I final layer), DiT (initialisation).

Shapes: B batch, T latent frames, S = H'W' spatial tokens per frame, C hidden size,
L caption tokens, D caption channels.

The learned null caption ``y_embedder.y_embedding`` (L x D) replaces the caption of samples in
``drop_caption``; this is both caption dropout in training (``class_dropout_prob``, 0.1) and the
unconditional branch of classifier-free guidance at sampling time.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from einops import rearrange
from torch import nn

from vidman.errors import InvalidInput, MissingInput
from vidman.models.init import init_caption_mlp_, init_linears_, init_null_caption_, init_patch_embed_, zero_linears_

# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass
class STDiTConfig:
    """Architecture of one STDiT; ``PRESETS`` holds the named sizes."""

    in_channels: int = 4  # C: VAE latent channels (the network sees 2C: noisy + history latents)
    input_size: tuple[int, int, int] = (4, 8, 8)  # (T, H, W) of the latent video (m + n frames)
    patch_size: tuple[int, int, int] = (1, 2, 2)  # Conv3d kernel = stride (Open-Sora: (1, 2, 2))
    hidden_size: int = 128  # C of the token stream
    depth: int = 4  # number of STDiT blocks (paper: 12, STDiT-XL/2: 28)
    num_heads: int = 4  # attention heads in every attention
    mlp_ratio: float = 4.0  # MLP hidden = ratio * hidden_size (Open-Sora: 4)
    caption_channels: int = 384  # D: text-encoder width (T5-XXL 4096, CLIP 512, MiniLM 384)
    model_max_length: int = 1  # L: caption tokens (T5: 120; pooled encoders: 1)
    class_dropout_prob: float = 0.1  # caption dropout for classifier-free guidance (Open-Sora 0.1)
    dropout: float = 0.1  # attention-probability and MLP dropout (paper: "dropout 0.1")
    learn_sigma: bool = False  # predict the variance too (doubles out channels, as Open-Sora)
    space_scale: float = 1.0  # divides spatial positions in the 2D sin-cos embed (Open-Sora 256px: 0.5)
    time_scale: float = 1.0  # divides frame positions in the 1D sin-cos embed
    grad_checkpointing: bool = False  # recompute blocks in backward to save activation memory

    def __post_init__(self) -> None:
        self.input_size = tuple(int(v) for v in self.input_size)
        self.patch_size = tuple(int(v) for v in self.patch_size)
        if len(self.input_size) != 3 or len(self.patch_size) != 3:
            raise InvalidInput(
                f"STDiTConfig.input_size and patch_size must be (T, H, W), got {self.input_size}, {self.patch_size}"
            )
        for name in ("in_channels", "hidden_size", "depth", "num_heads", "caption_channels", "model_max_length"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"STDiTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_size % self.num_heads:
            raise InvalidInput(
                f"STDiTConfig.hidden_size={self.hidden_size} is not divisible by num_heads={self.num_heads}"
            )
        if self.hidden_size % 4:
            raise InvalidInput(f"STDiTConfig.hidden_size={self.hidden_size} must be divisible by 4 (2D sin-cos)")
        for i, (n, p) in enumerate(zip(self.input_size, self.patch_size)):
            if p < 1 or n % p:
                raise InvalidInput(
                    f"STDiTConfig.input_size={self.input_size} is not divisible by patch_size={self.patch_size} "
                    f"(axis {i})"
                )
        for name in ("class_dropout_prob", "dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise InvalidInput(f"STDiTConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if self.mlp_ratio <= 0 or self.space_scale <= 0 or self.time_scale <= 0:
            raise InvalidInput(
                f"STDiTConfig mlp_ratio/space_scale/time_scale must be > 0, got "
                f"{self.mlp_ratio}/{self.space_scale}/{self.time_scale}"
            )

    @property
    def input_channels(self) -> int:
        """Conv3d input channels: noisy latents concatenated with zero-padded history latents."""
        return self.in_channels * 2

    @property
    def out_channels(self) -> int:
        return self.in_channels * 2 if self.learn_sigma else self.in_channels

    @property
    def grid(self) -> tuple[int, int, int]:
        """Token grid (T', H', W') after patchifying."""
        return tuple(n // p for n, p in zip(self.input_size, self.patch_size))  # type: ignore[return-value]


PRESETS: dict[str, STDiTConfig] = {
    # CPU: 4 frames x 16 tokens (8x8 latents), ~200 samples/s on 2 cores.
    "tiny": STDiTConfig(input_size=(4, 8, 8), hidden_size=128, depth=4, num_heads=4),
    # CPU/small GPU: 4 frames x 64 tokens (16x16 latents).
    "small": STDiTConfig(input_size=(4, 16, 16), hidden_size=256, depth=6, num_heads=8),
    # The paper: Open-Sora STDiT-XL/2 cut to 12 blocks, 256 px -> 32x32 latents, T5-XXL captions.
    "paper": STDiTConfig(
        input_size=(4, 32, 32),
        hidden_size=1152,
        depth=12,
        num_heads=16,
        caption_channels=4096,
        model_max_length=120,
        space_scale=0.5,
    ),
}


def stdit_config(preset: str = "tiny", **overrides: Any) -> STDiTConfig:
    """A named preset with fields overridden (validated again)."""
    if preset not in PRESETS:
        raise InvalidInput(f"unknown STDiT preset {preset!r}; choose one of {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[preset], **overrides)


# ---------------------------------------------------------------------------------------------
# Helpers: sin-cos embeddings (Open-Sora / MAE conventions, reproduced exactly)
# ---------------------------------------------------------------------------------------------


def sincos_1d(dim: int, pos: torch.Tensor) -> torch.Tensor:
    """(M,) positions -> (M, dim) as [sin, cos] with MAE's frequencies (float64 math)."""
    omega = torch.arange(dim // 2, dtype=torch.float64, device=pos.device) / (dim / 2.0)
    omega = 1.0 / 10000**omega  # (dim/2,)
    out = pos.to(torch.float64).reshape(-1)[:, None] * omega[None]  # (M, dim/2)
    return torch.cat([out.sin(), out.cos()], dim=1).float()


def spatial_pos_embed(dim: int, h: int, w: int, scale: float = 1.0) -> torch.Tensor:
    """(h*w, dim) 2D sin-cos; row-major tokens; first half encodes the column, as Open-Sora."""
    gh = torch.arange(h, dtype=torch.float64) / scale
    gw = torch.arange(w, dtype=torch.float64) / scale
    hh, ww = torch.meshgrid(gh, gw, indexing="ij")  # (h, w) each
    return torch.cat([sincos_1d(dim // 2, ww), sincos_1d(dim // 2, hh)], dim=1)  # (h*w, dim)


def temporal_pos_embed(dim: int, t: int, scale: float = 1.0) -> torch.Tensor:
    """(t, dim) 1D sin-cos over frames."""
    return sincos_1d(dim, torch.arange(t, dtype=torch.float64) / scale)


def timestep_embedding(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) int/float diffusion steps -> (B, dim) [cos, sin] (GLIDE/DiT convention)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t[:, None].float() * freqs[None]  # (B, half)
    emb = torch.cat([args.cos(), args.sin()], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, attn_mask: torch.Tensor | None = None,
              dropout_p: float = 0.0) -> torch.Tensor:
    """Scaled dot-product attention (B, heads, N, d). On the CPU in bf16 it is written out: two bf16
    matmuls (the AMX path) around an fp32 softmax. torch's bf16 CPU SDPA kernel is slow (its backward
    took ~8x the fp32 one on tiny-preset shapes), and casting q, k, v to fp32 for the fp32 kernel
    copies them: the written-out form took 0.55x to 0.75x of the fp32 kernel's fwd+bwd time on the
    tiny preset's temporal, spatial and adapter shapes (1 thread), and agrees with it to bf16 rounding.
    Elsewhere (fp32, CUDA) it is F.scaled_dot_product_attention."""
    if q.dtype == torch.bfloat16 and q.device.type == "cpu":
        with torch.autocast("cpu", enabled=False):
            scores = torch.matmul(q, k.transpose(-1, -2)).float() * (q.shape[-1] ** -0.5)
            if attn_mask is not None:
                scores = (scores.masked_fill(~attn_mask, float("-inf")) if attn_mask.dtype == torch.bool
                          else scores + attn_mask)
            probs = scores.softmax(-1)
            if dropout_p > 0:
                probs = F.dropout(probs, dropout_p)
            return torch.matmul(probs.to(v.dtype), v)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    return rearrange(x, "b n (h d) -> b h n d", h=num_heads)


# ---------------------------------------------------------------------------------------------
# Embedders and attention
# ---------------------------------------------------------------------------------------------


class PatchEmbed3D(nn.Module):
    """Conv3d with kernel = stride = patch: (B, Cin, T, H, W) -> (B, T'*S, C)."""

    def __init__(self, patch_size: tuple[int, int, int], in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv3d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return rearrange(self.proj(x), "b c t h w -> b (t h w) c")


class TimestepEmbedder(nn.Module):
    """256-frequency sinusoid -> Linear -> SiLU -> Linear (keys ``mlp.0``, ``mlp.2``)."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int = 256) -> None:
        super().__init__()
        self.frequency_embedding_size = frequency_embedding_size
        self.mlp = nn.Sequential(
            nn.Linear(frequency_embedding_size, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size)
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        freq = timestep_embedding(t, self.frequency_embedding_size).to(self.mlp[0].weight.dtype)
        return self.mlp(freq)  # (B, C)


class Mlp(nn.Module):
    """fc1 -> GELU(tanh) -> dropout -> fc2 -> dropout (timm's Mlp, Open-Sora's key names)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int, drop: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden_features, out_features)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class CaptionEmbedder(nn.Module):
    """Caption tokens (B, L, D) -> (B, L, C) with a learned null caption for dropout / CFG.

    Open-Sora registers ``y_embedding`` as a (never-updated) buffer; here it is a parameter, so the
    null caption is learned as the task asks. The key name and shape are the same either way.
    """

    def __init__(self, in_channels: int, hidden_size: int, token_num: int, drop: float = 0.0) -> None:
        super().__init__()
        self.y_proj = Mlp(in_channels, hidden_size, hidden_size, drop=drop)
        self.y_embedding = nn.Parameter(torch.randn(token_num, in_channels) / in_channels**0.5)

    def forward(self, y: torch.Tensor, drop: torch.Tensor | None) -> torch.Tensor:
        if drop is not None:
            y = torch.where(drop[:, None, None], self.y_embedding[None].to(y.dtype), y)  # (B, L, D)
        return self.y_proj(y)  # (B, L, C)


class Attention(nn.Module):
    """Multi-head self-attention (``qkv``, ``proj``) on F.scaled_dot_product_attention."""

    def __init__(self, dim: int, num_heads: int, attn_drop: float = 0.0) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.attn_drop = attn_drop
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def qkv_heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        return _heads(q, self.num_heads), _heads(k, self.num_heads), _heads(v, self.num_heads)  # (b, h, n, d)

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        p = self.attn_drop if self.training else 0.0
        out = attention(q, k, v, dropout_p=p)  # (b, h, n, d)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.attend(*self.qkv_heads(x))


class MultiHeadCrossAttention(nn.Module):
    """Queries from tokens, keys/values from caption tokens (``q_linear``, ``kv_linear``, ``proj``)."""

    def __init__(self, dim: int, num_heads: int, attn_drop: float = 0.0) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.attn_drop = attn_drop
        self.q_linear = nn.Linear(dim, dim)
        self.kv_linear = nn.Linear(dim, dim * 2)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        p = self.attn_drop if self.training else 0.0
        if cond.shape[1] == 1 and p == 0.0:
            # One caption token (pooled MiniLM / CLIP): the softmax over a single key is 1 for every
            # query (STDiT.prepare guarantees it is not masked), so the output is proj(v) for all
            # tokens. Exact, and it skips q_linear and the attention on every token (~10% of a step).
            c = x.shape[-1]
            v = F.linear(cond, self.kv_linear.weight[c:], self.kv_linear.bias[c:])  # (B, 1, C)
            return self.proj(v).expand(-1, x.shape[1], -1)  # (B, N, C)
        q = _heads(self.q_linear(x), self.num_heads)  # (B, h, N, d)
        k, v = (_heads(z, self.num_heads) for z in self.kv_linear(cond).chunk(2, dim=-1))  # (B, h, L, d)
        attn_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, L), True = attend
        out = attention(q, k, v, attn_mask=attn_mask, dropout_p=p)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))  # (B, N, C)


# ---------------------------------------------------------------------------------------------
# Block, final layer
# ---------------------------------------------------------------------------------------------


class STDiTBlock(nn.Module):
    """Open-Sora v1.0 STDiT block with adaLN-single modulation (see module docstring)."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, eps=1e-6, elementwise_affine=False)
        self.attn = Attention(hidden_size, num_heads, attn_drop=dropout)
        self.cross_attn = MultiHeadCrossAttention(hidden_size, num_heads, attn_drop=dropout)
        self.norm2 = nn.LayerNorm(hidden_size, eps=1e-6, elementwise_affine=False)
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio), hidden_size, drop=dropout)
        self.scale_shift_table = nn.Parameter(torch.randn(6, hidden_size) / hidden_size**0.5)
        self.attn_temp = Attention(hidden_size, num_heads, attn_drop=dropout)

    def modulation(self, t_mod: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """adaLN-single: (B, 6C) -> shift, scale, gate of attention, then of the MLP, (B, 1, C) each."""
        B, C = t_mod.shape[0], self.scale_shift_table.shape[1]
        return (self.scale_shift_table[None] + t_mod.reshape(B, 6, C)).chunk(6, dim=1)

    def temporal(self, x: torch.Tensor, T: int, S: int, tpe: torch.Tensor | None) -> torch.Tensor:
        """Temporal self-attention across frames at each spatial position (un-normalised, as Open-Sora)."""
        x_t = rearrange(x, "b (t s) c -> (b s) t c", t=T, s=S)
        if tpe is not None:
            x_t = x_t + tpe[None]
        return rearrange(self.attn_temp(x_t), "(b s) t c -> b (t s) c", s=S)  # (B, T*S, C)

    def per_token(self, x: torch.Tensor, y: torch.Tensor, y_mask: torch.Tensor | None, shift_mlp: torch.Tensor,
                  scale_mlp: torch.Tensor, gate_mlp: torch.Tensor) -> torch.Tensor:
        """Cross-attention to the caption, then the modulated MLP: both act on each token alone."""
        x = x + self.cross_attn(x, y, y_mask)
        return x + gate_mlp * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))

    def forward(
        self,
        x: torch.Tensor,  # (B, T*S, C)
        y: torch.Tensor,  # (B, L, C)
        t_mod: torch.Tensor,  # (B, 6C)
        y_mask: torch.Tensor | None,  # (B, L)
        T: int,
        S: int,
        tpe: torch.Tensor | None = None,  # (T, C) temporal pos embed, block 0 only
    ) -> torch.Tensor:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.modulation(t_mod)  # (B, 1, C) each
        x_m = rearrange(modulate(self.norm1(x), shift_msa, scale_msa), "b (t s) c -> (b t) s c", t=T, s=S)
        x = x + gate_msa * rearrange(self.attn(x_m), "(b t) s c -> b (t s) c", t=T)  # spatial, within each frame
        x = x + gate_msa * self.temporal(x, T, S, tpe)  # (B, T*S, C)
        return self.per_token(x, y, y_mask, shift_mlp, scale_mlp, gate_mlp)  # (B, T*S, C)


class T2IFinalLayer(nn.Module):
    """LayerNorm + (scale_shift_table (2, C) + t) modulation + Linear to prod(patch) * out_channels."""

    def __init__(self, hidden_size: int, num_patch: int, out_channels: int) -> None:
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size, eps=1e-6, elementwise_affine=False)
        self.linear = nn.Linear(hidden_size, num_patch * out_channels)
        self.scale_shift_table = nn.Parameter(torch.randn(2, hidden_size) / hidden_size**0.5)

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        shift, scale = (self.scale_shift_table[None] + t_emb[:, None]).chunk(2, dim=1)  # (B, 1, C) each
        return self.linear(modulate(self.norm_final(x), shift, scale))  # (B, N, P*Cout)


# ---------------------------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------------------------


@dataclass
class STDiTState:
    """Everything the blocks need besides the token stream (built once by ``STDiT.prepare``)."""

    tokens: torch.Tensor  # (B, T*S, C) patch embeddings + spatial pos embed
    t_mod: torch.Tensor  # (B, 6C) t_block(t_emb), shared by all blocks
    t_emb: torch.Tensor  # (B, C) timestep embedding (final layer)
    y: torch.Tensor  # (B, L, C) projected caption
    y_mask: torch.Tensor | None  # (B, L) bool, True = real token
    T: int  # latent frames after patchifying
    S: int  # spatial tokens per frame
    grid: tuple[int, int, int] = field(default=(0, 0, 0))  # (T', H', W') for unpatchify


class STDiT(nn.Module):
    """Open-Sora v1.0 STDiT over 2C input channels; ``forward = prepare -> blocks -> final``."""

    def __init__(self, config: STDiTConfig) -> None:
        super().__init__()
        self.config = cfg = config
        C = cfg.hidden_size
        self.x_embedder = PatchEmbed3D(cfg.patch_size, cfg.input_channels, C)
        self.t_embedder = TimestepEmbedder(C)
        self.t_block = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))
        self.y_embedder = CaptionEmbedder(cfg.caption_channels, C, cfg.model_max_length, drop=cfg.dropout)
        self.blocks = nn.ModuleList(
            [STDiTBlock(C, cfg.num_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth)]
        )
        self.final_layer = T2IFinalLayer(C, math.prod(cfg.patch_size), cfg.out_channels)
        # fixed sin-cos tables for the configured grid; not in the state dict (Open-Sora's are dropped)
        gt, gh, gw = cfg.grid
        self.register_buffer("pos_embed", spatial_pos_embed(C, gh, gw, cfg.space_scale), persistent=False)
        self.register_buffer("pos_embed_temporal", temporal_pos_embed(C, gt, cfg.time_scale), persistent=False)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT / Open-Sora initialisation; a fresh model outputs exactly zero."""
        # every linear: xavier-uniform weights, zero bias (DiT's _basic_init)
        init_linears_(self)
        init_patch_embed_(self.x_embedder.proj)  # like a linear layer over the flattened patch
        # timestep MLP, adaLN-single projection and caption MLP: normal std 0.02
        for lin in (self.t_embedder.mlp[0], self.t_embedder.mlp[2], self.t_block[1]):
            nn.init.normal_(lin.weight, std=0.02)
        init_caption_mlp_(self.y_embedder)
        # per-block modulation tables and the null caption: randn / sqrt(dim), as at construction
        with torch.no_grad():
            for tbl in [b.scale_shift_table for b in self.blocks] + [self.final_layer.scale_shift_table]:
                tbl.copy_(torch.randn_like(tbl) / tbl.shape[1] ** 0.5)
        init_null_caption_(self.y_embedder)
        # cross-attention and temporal-attention outputs start at zero (Open-Sora zeroes both), and the
        # output layer: the initial prediction is exactly 0
        zero_linears_(*[lin for b in self.blocks for lin in (b.cross_attn.proj, b.attn_temp.proj)], self.final_layer.linear)

    # -- pieces ----------------------------------------------------------------------------------

    def _pos_embeds(self, gt: int, gh: int, gw: int) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        if (gt, gh, gw) == cfg.grid:
            return self.pos_embed, self.pos_embed_temporal
        dev = self.pos_embed.device
        return (
            spatial_pos_embed(cfg.hidden_size, gh, gw, cfg.space_scale).to(dev),
            temporal_pos_embed(cfg.hidden_size, gt, cfg.time_scale).to(dev),
        )

    def prepare(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        y: torch.Tensor,
        y_mask: torch.Tensor | None = None,
        drop_caption: torch.Tensor | None = None,
    ) -> STDiTState:
        """Embed inputs. ``drop_caption=None`` in training draws caption dropout at class_dropout_prob;
        pass an all-False tensor to disable it."""
        cfg = self.config
        B = x.shape[0]
        cin = self.x_embedder.proj.in_channels
        if x.ndim != 5 or x.shape[1] != cin:
            raise ValueError(f"STDiT input x must be (B, {cin}, T, H, W), got {tuple(x.shape)}")
        if any(n % p for n, p in zip(x.shape[2:], cfg.patch_size)):
            raise ValueError(f"STDiT input size {tuple(x.shape[2:])} is not divisible by patch {cfg.patch_size}")
        L, D = self.y_embedder.y_embedding.shape
        if y.ndim != 3 or y.shape[0] != B or tuple(y.shape[1:]) != (L, D):
            raise ValueError(f"STDiT caption y must be ({B}, {L}, {D}), got {tuple(y.shape)}")
        if t.shape != (B,):
            raise ValueError(f"STDiT timesteps t must be ({B},), got {tuple(t.shape)}")
        if y_mask is not None:
            if y_mask.shape != (B, L):
                raise ValueError(f"STDiT y_mask must be ({B}, {L}), got {tuple(y_mask.shape)}")
            y_mask = y_mask.bool()
            # a data-dependent check: outside torch.compile only (inside it would break the graph here)
            if not torch.compiler.is_compiling() and not bool(y_mask.any(dim=1).all()):
                raise ValueError("STDiT y_mask has a sample with no caption token; keep at least one True")
        if drop_caption is None and self.training and cfg.class_dropout_prob > 0:
            drop_caption = torch.rand(B, device=x.device) < cfg.class_dropout_prob
        if drop_caption is not None and drop_caption.shape != (B,):
            raise ValueError(f"STDiT drop_caption must be ({B},), got {tuple(drop_caption.shape)}")

        gt, gh, gw = (n // p for n, p in zip(x.shape[2:], cfg.patch_size))
        pos, _ = self._pos_embeds(gt, gh, gw)
        tokens = rearrange(self.x_embedder(x), "b (t s) c -> b t s c", t=gt) + pos  # (B, T, S, C)
        t_emb = self.t_embedder(t)  # (B, C)
        return STDiTState(
            tokens=rearrange(tokens, "b t s c -> b (t s) c"),  # (B, T*S, C)
            t_mod=self.t_block(t_emb),  # (B, 6C)
            t_emb=t_emb,
            y=self.y_embedder(y.to(tokens.dtype), None if drop_caption is None else drop_caption.bool()),
            y_mask=y_mask,
            T=gt,
            S=gh * gw,
            grid=(gt, gh, gw),
        )

    def block_inputs(self, i: int, state: STDiTState) -> tuple:
        """What block i takes besides its tokens: (y, t_mod, y_mask, T, S, temporal pos embed or None)."""
        tpe = self._pos_embeds(*state.grid)[1] if i == 0 else None
        return (state.y, state.t_mod, state.y_mask, state.T, state.S, tpe)

    def checkpointed(self, fn, *args):
        """``fn(*args)``, under activation checkpointing when the config asks for it in training."""
        if self.config.grad_checkpointing and self.training and torch.is_grad_enabled():
            return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def block(self, i: int, tokens: torch.Tensor, state: STDiTState) -> torch.Tensor:
        """Run block i on (B, T*S, C) tokens."""
        return self.checkpointed(self.blocks[i], tokens, *self.block_inputs(i, state))

    def final(self, tokens: torch.Tensor, state: STDiTState) -> torch.Tensor:
        """(B, T*S, C) -> (B, out_C, T, H, W)."""
        pt, ph, pw = self.config.patch_size
        gt, gh, gw = state.grid
        out = self.final_layer(tokens, state.t_emb)  # (B, T*S, pt*ph*pw*Cout)
        return rearrange(
            out,
            "b (nt nh nw) (pt ph pw c) -> b c (nt pt) (nh ph) (nw pw)",
            nt=gt, nh=gh, nw=gw, pt=pt, ph=ph, pw=pw,
        )

    def forward(
        self,
        x: torch.Tensor,  # (B, 2C, T, H, W)
        t: torch.Tensor,  # (B,)
        y: torch.Tensor,  # (B, L, D)
        y_mask: torch.Tensor | None = None,  # (B, L)
        drop_caption: torch.Tensor | None = None,  # (B,)
    ) -> torch.Tensor:
        state = self.prepare(x, t, y, y_mask, drop_caption)
        tokens = state.tokens
        for i in range(len(self.blocks)):
            tokens = self.block(i, tokens, state)
        return self.final(tokens, state)  # (B, out_C, T, H, W)


# ---------------------------------------------------------------------------------------------
# Open-Sora checkpoint import
# ---------------------------------------------------------------------------------------------


@dataclass
class LoadReport:
    """What ``load_opensora_checkpoint`` did with each key."""

    loaded: list[str] = field(default_factory=list)  # copied unchanged
    adapted: list[str] = field(default_factory=list)  # reshaped (widened input / cut sigma rows)
    dropped: list[str] = field(default_factory=list)  # in the checkpoint, deliberately not used
    missing: list[str] = field(default_factory=list)  # model keys the checkpoint lacked (strict=False)


_WRAPPERS = ("ema", "model", "state_dict", "module")
_BUFFERS = ("pos_embed", "pos_embed_temporal")


def _read_state_dict(src: str | Path | dict) -> dict[str, torch.Tensor]:
    if isinstance(src, dict):
        sd: Any = src
    else:
        path = Path(src)
        if not path.is_file():
            raise MissingInput(f"Open-Sora checkpoint not found: {path}")
        if path.suffix == ".safetensors":
            from vidman.io import load_safetensors

            sd = load_safetensors(path)
        else:  # official Open-Sora .pth: torch's restricted unpickler builds tensors and containers, and no other object
            try:
                sd = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001 - UnpicklingError for a global outside the allow-list, or corruption
                raise InvalidInput(f"{path}: not a plain tensor checkpoint (torch.load(weights_only=True) refused it: "
                                   f"{str(e).splitlines()[0]})") from None
    while isinstance(sd, dict):  # unwrap {"ema": {...}} / {"model": {...}} / {"state_dict": {...}}
        key = next((k for k in _WRAPPERS if isinstance(sd.get(k), dict)), None)
        if key is None:
            break
        sd = sd[key]
    if isinstance(sd, dict) and not any(isinstance(v, torch.Tensor) for v in sd.values()):
        raise InvalidInput(f"checkpoint {src!s:.200} holds no tensors and no {_WRAPPERS} wrapper; keys {list(sd)[:10]}")
    if not isinstance(sd, dict):
        raise InvalidInput(f"checkpoint {src!s:.200} is not a state dict (got {type(sd).__name__})")
    return {k.removeprefix("module."): v for k, v in sd.items() if isinstance(v, torch.Tensor)}


def load_opensora_checkpoint(
    model: STDiT, path_or_state_dict: str | Path | dict, strict: bool = True
) -> LoadReport:
    """Copy Open-Sora v1.0 STDiT weights into ``model``; see the adaptations below.

    - drops the ``pos_embed`` / ``pos_embed_temporal`` buffers and blocks >= model depth;
    - widens ``x_embedder.proj.weight`` from C to 2C input channels, the history half zero;
    - learned sigma (checkpoint has 2C outputs, model C): keeps, for every patch position, the
      first C channels (the epsilon half) of ``final_layer.linear`` -- the output layout is
      ``(pt ph pw c)`` with c innermost, so these are not simply the first rows;
    - any other shape mismatch raises ValueError naming the key and both shapes.
    """
    sd = _read_state_dict(path_or_state_dict)
    own = model.state_dict()
    report = LoadReport()
    depth = len(model.blocks)
    new: dict[str, torch.Tensor] = {}
    unexpected = []
    for k, v in sd.items():
        if k in _BUFFERS:
            report.dropped.append(k)
            continue
        if k.startswith("blocks.") and int(k.split(".")[1]) >= depth:
            report.dropped.append(k)
            continue
        if k not in own:
            unexpected.append(k)
            continue
        target = own[k]
        if v.shape == target.shape:
            new[k] = v.to(target.dtype)
            report.loaded.append(k)
        elif k == "x_embedder.proj.weight" and v.shape[1] * 2 == target.shape[1] and v.shape[2:] == target.shape[2:]:
            w = torch.zeros_like(target)
            w[:, : v.shape[1]] = v
            new[k] = w
            report.adapted.append(k)
        elif k.startswith("final_layer.linear.") and v.shape[0] == 2 * target.shape[0] and v.shape[1:] == target.shape[1:]:
            c = model.config.out_channels
            v = rearrange(v, "(p c) ... -> p c ...", c=2 * c)[:, :c]
            new[k] = rearrange(v, "p c ... -> (p c) ...").to(target.dtype).contiguous()
            report.adapted.append(k)
        else:
            raise InvalidInput(
                f"Open-Sora checkpoint key {k!r} has shape {tuple(v.shape)} but the model expects "
                f"{tuple(target.shape)}; adjust the STDiTConfig to match the checkpoint"
            )
    report.missing = sorted(set(own) - set(new))
    if strict and (unexpected or report.missing):
        raise InvalidInput(
            f"Open-Sora checkpoint does not match the model: missing {report.missing[:20]} "
            f"(+{max(0, len(report.missing) - 20)}), unexpected {unexpected[:20]} (+{max(0, len(unexpected) - 20)})"
        )
    report.dropped.extend(unexpected)
    model.load_state_dict(new, strict=False)
    return report


__all__ = [
    "STDiTConfig",
    "PRESETS",
    "stdit_config",
    "STDiT",
    "STDiTState",
    "LoadReport",
    "load_opensora_checkpoint",
]
