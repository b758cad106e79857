"""Weight initialisation shared by the model files (DiT's ``_basic_init``)."""

from __future__ import annotations

import torch
from torch import nn


def init_linears_(module: nn.Module) -> None:
    """Every ``nn.Linear`` inside ``module``: Xavier-uniform weights, zero biases (DiT's basic init),
    in ``module.modules()`` order, so a model seeded alike draws the same weights."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def init_patch_embed_(proj: nn.Module) -> None:
    """A patch embedder's conv like a linear layer over the flattened patch (not conv fan-in init)."""
    w = proj.weight.data
    nn.init.xavier_uniform_(w.view(w.shape[0], -1))
    nn.init.zeros_(proj.bias)


def init_caption_mlp_(y_embedder: nn.Module) -> None:
    """The caption MLP (``stdit.CaptionEmbedder``): normal weights of std 0.02."""
    nn.init.normal_(y_embedder.y_proj.fc1.weight, std=0.02)
    nn.init.normal_(y_embedder.y_proj.fc2.weight, std=0.02)


@torch.no_grad()
def init_null_caption_(y_embedder: nn.Module) -> None:
    """The learnt null caption (classifier-free guidance): randn / sqrt(dim), as at construction."""
    emb = y_embedder.y_embedding
    emb.copy_(torch.randn_like(emb) / emb.shape[1] ** 0.5)


def zero_linears_(*linears: nn.Linear) -> None:
    """Output projections that start at zero (cross-attention, temporal attention, the output layer)."""
    for lin in linears:
        nn.init.zeros_(lin.weight)
        nn.init.zeros_(lin.bias)
