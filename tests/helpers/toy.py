"""A toy regression source and model for trainer tests (one process and several)."""
import torch
from torch import nn

from vidman.training.trainer import TrainConfig

N = 64  # samples in the toy data set


class RecordingSource:
    """Toy regression data that records the indices of every batch it gathers."""

    def __init__(self, n=N):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 8, generator=g)
        self.y = self.x @ torch.randn(8, 2, generator=g)
        self.seen: list[list[int]] = []

    def __len__(self):
        return len(self.x)

    def batch(self, idx):
        self.seen.append([int(i) for i in idx])
        return {"x": self.x[idx], "y": self.y[idx]}


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(8, 16), nn.Dropout(0.1), nn.Linear(16, 2))

    def forward(self, batch):
        loss = ((self.net(batch["x"]) - batch["y"]) ** 2).mean()
        return loss, {"noise": torch.randn(()).item()}  # exercises the per-step (per-shard) RNG


def toy_config(steps, grad_accum=1, fsdp=False):
    # inverse-sqrt after a warm-up: a schedule stepped once per process (accelerate's prepared
    # scheduler) would show in the logged lr
    return TrainConfig(steps=steps, batch_size=8, grad_accum=grad_accum, lr=1e-2, warmup_steps=3,
                       schedule="inverse_sqrt", ckpt_every=3, log_every=1, progress=False, mixed_precision="no",
                       fsdp=fsdp)
