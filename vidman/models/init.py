"""Weight initialisation shared by the model files (DiT's ``_basic_init``)."""

from __future__ import annotations

from torch import nn


def init_linears_(module: nn.Module) -> None:
    """Every ``nn.Linear`` inside ``module``: Xavier-uniform weights, zero biases (DiT's basic init),
    in ``module.modules()`` order, so a model seeded alike draws the same weights."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
