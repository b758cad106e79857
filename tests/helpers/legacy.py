"""A model directory in the layout of vidman before config-driven policies (format vidman-policy/1 and
vidman-bc-policy/1, as ``Policy.save_pretrained`` wrote it at b8b4358), to test that it still loads.

That layout: config.json {"format", "policy_type", the class's own entries ("policy" and
"input_image_size" for VidMan; "bc" and "window" for BC), "instructions" (sorted), "text", "fps", and
the extra entries at the top level}; model.safetensors with the network's keys unprefixed;
normalizer.safetensors; text_cache.safetensors (only with instructions): VidMan "emb" (N, L, D) and
"mask" (N, L), BC "emb" (N, D), the pooled vectors without masks; VidMan's vae/.
"""

from __future__ import annotations

import json
from pathlib import Path


def save_legacy(policy, out: Path, extra: dict | None = None) -> Path:
    """``policy`` written exactly as the b8b4358 ``save_pretrained`` wrote it."""
    import torch
    from safetensors.torch import save_file

    from vidman.config import to_dict

    out = Path(out)
    out.mkdir(parents=True)
    save_file({k: v.contiguous().cpu() for k, v in policy.net.state_dict().items()}, out / "model.safetensors")
    policy.normalizer.save(out / "normalizer.safetensors")
    names = sorted(policy.known_instructions)
    rows = [policy.instructions.get(n) for n in names]  # (L, D), (L,) each
    if policy.policy_type == "vidman":
        own = {"policy": to_dict(policy.cfg), "input_image_size": policy.input_image_size}
        text = {"emb": torch.stack([e for e, _ in rows]), "mask": torch.stack([m for _, m in rows])} if names else None
        policy.tokenizer.save_pretrained(out / "vae")
    else:
        own = {"bc": to_dict(policy.cfg), "window": to_dict(policy.window)}
        text = {"emb": torch.stack([e[0] for e, _ in rows])} if names else None  # (N, D): one pooled vector each
    if text is not None:
        save_file({k: v.contiguous() for k, v in text.items()}, out / "text_cache.safetensors")
    fmt = {"vidman": "vidman-policy/1", "bc": "vidman-bc-policy/1"}[policy.policy_type]
    meta = {"format": fmt, "policy_type": policy.policy_type, **own, "instructions": names,
            "text": to_dict(policy.config.text) if policy.config.text is not None else None, "fps": policy.fps,
            **(extra or {})}
    (out / "config.json").write_text(json.dumps(meta, indent=2, default=str))
    return out
