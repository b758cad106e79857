"""Models: STDiT backbone, VAE frame tokenizer, text encoders, adapter, action head, and the policies.

``load_policy(path)`` loads a saved policy of whichever class its directory records (``Policy``:
``VidManPolicy`` or ``BCPolicy``).

Names are imported lazily so ``import vidman.models`` does not pull in diffusers/transformers.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "STDiT": "stdit", "STDiTConfig": "stdit", "STDiTState": "stdit", "PRESETS": "stdit",
    "stdit_config": "stdit", "load_opensora_checkpoint": "stdit", "LoadReport": "stdit",
    "VAEConfig": "vae", "FrameTokenizer": "vae", "build_vae": "vae", "load_vae": "vae",
    "TextConfig": "text", "TextEncoder": "text", "TextEmbeddingCache": "text",
    "Policy": "policy", "History": "policy", "load_policy": "policy", "ActionQueue": "action_queue",
    "PolicyDirConfig": "policy", "VidManPolicy": "vidman", "VidManPolicyConfig": "vidman", "BCPolicy": "bc",
    "BCPolicyConfig": "bc",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)
