"""The exponential moving average of a run's trainable weights (what a run exports)."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """Exponential moving average of trainable parameters (float32 shadow copies)."""

    def __init__(self, named_params: dict[str, torch.Tensor], decay: float):
        self.decay = decay
        self.shadow = {k: p.detach().float().clone() for k, p in named_params.items()}

    @torch.no_grad()
    def update(self, named_params: dict[str, torch.Tensor], step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))  # warm-up of the decay, as in DiT/Open-Sora
        keys = list(named_params)
        # one fused call instead of one lerp per tensor (the per-tensor loop was ~2% of a tiny step)
        torch._foreach_lerp_([self.shadow[k] for k in keys], [named_params[k].detach().float() for k in keys], 1 - d)

    def full_state(self, keep: bool = True) -> dict[str, torch.Tensor]:
        """The shadow as whole CPU tensors ({} unless ``keep``). A sharded (FSDP) shadow is gathered
        one tensor at a time, a collective: every process must call it."""
        from torch.distributed.tensor import DTensor

        out = {}
        for k, v in self.shadow.items():
            whole = v.full_tensor() if isinstance(v, DTensor) else v
            if keep:
                out[k] = whole.cpu()
        return out

    def load_full_state(self, full: dict[str, torch.Tensor]) -> None:
        """Inverse of ``full_state``: each whole tensor cut into this process's shard where the shadow is sharded."""
        from torch.distributed.tensor import DTensor, distribute_tensor

        def like(k: str, v: torch.Tensor) -> torch.Tensor:
            own = self.shadow.get(k)
            if isinstance(own, DTensor):  # every process holds the whole tensor: each keeps its shard
                return distribute_tensor(v.to(own.device, own.dtype), own.device_mesh, own.placements, src_data_rank=None)
            return v if own is None else v.to(own.device)

        self.shadow = {k: like(k, v) for k, v in full.items()}

    def copy_to(self, model: nn.Module) -> None:
        own = dict(model.named_parameters())
        with torch.no_grad():
            for k, v in self.shadow.items():
                own[k].copy_(v.to(own[k].dtype))
