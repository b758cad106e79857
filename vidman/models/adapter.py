"""Layer-wise gated self-attention adapter (VidMan, NeurIPS 2024, Sec. 3.3 and Appendix A).

After every STDiT block, h learnable action tokens are concatenated with that block's output tokens
(plus proprioception and wrist-camera tokens) and a Flamingo-style block updates *only the action
tokens*: a gated multi-head self-attention and a gated FFN, each scaled by ``tanh(gate)``. The video
tokens pass on to the next block untouched, so the backbone's features are exactly stage 1's; the
adapter "distils the information extracted by the VDT block into the action query".

Gate initialisation is a config choice:
  * ``gate_init = 0`` (Flamingo, our default): tanh(0) = 0, so at initialisation the action tokens
    leave every adapter unchanged and training opens the gates gradually.
  * ``gate_init = 6.0`` (the authors' released code): tanh(6) ~ 1, the adapter is open from step 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange
from torch import nn

from vidman.errors import InvalidInput
from vidman.models.stdit import attention


@dataclass
class AdapterConfig:
    hidden_size: int  # C: width of the backbone tokens the adapter reads
    num_heads: int = 4  # heads of the gated self-attention
    mlp_ratio: float = 4.0  # FFN width multiplier, as in the backbone
    gate_init: float = 0.0  # 0: Flamingo identity-at-init (default); 6.0: the released code's open gate
    dropout: float = 0.1  # the paper's stage-2 dropout

    def __post_init__(self) -> None:
        if self.hidden_size % self.num_heads:
            raise InvalidInput(f"AdapterConfig.hidden_size={self.hidden_size} not divisible by num_heads={self.num_heads}")


class GatedSelfAttentionAdapter(nn.Module):
    """One adapter: action tokens attend over [action; context] and are updated through tanh gates."""

    def __init__(self, cfg: AdapterConfig):
        super().__init__()
        c = cfg.hidden_size
        self.cfg = cfg
        self.norm_q = nn.LayerNorm(c, eps=1e-6)
        self.norm_ctx = nn.LayerNorm(c, eps=1e-6)
        self.q = nn.Linear(c, c)
        self.kv = nn.Linear(c, 2 * c)
        self.proj = nn.Linear(c, c)
        self.norm_ff = nn.LayerNorm(c, eps=1e-6)
        hidden = int(c * cfg.mlp_ratio)
        self.ff = nn.Sequential(nn.Linear(c, hidden), nn.GELU(approximate="tanh"), nn.Dropout(cfg.dropout), nn.Linear(hidden, c))
        self.attn_gate = nn.Parameter(torch.full((1,), float(cfg.gate_init)))
        self.ff_gate = nn.Parameter(torch.full((1,), float(cfg.gate_init)))

    def forward(self, action: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """action (B, h, C); context (B, N, C) = block output + proprio + wrist tokens -> (B, h, C)."""
        heads = self.cfg.num_heads
        q_in = self.norm_q(action)
        kv_in = torch.cat([q_in, self.norm_ctx(context)], dim=1)  # (B, h+N, C)
        q = rearrange(self.q(q_in), "b n (h d) -> b h n d", h=heads)
        k, v = rearrange(self.kv(kv_in), "b n (two h d) -> two b h n d", two=2, h=heads)
        drop = self.cfg.dropout if self.training else 0.0
        out = attention(q, k, v, dropout_p=drop)  # (B, heads, h, d)
        out = self.proj(rearrange(out, "b h n d -> b n (h d)"))
        action = action + torch.tanh(self.attn_gate) * out
        return action + torch.tanh(self.ff_gate) * self.ff(self.norm_ff(action))
