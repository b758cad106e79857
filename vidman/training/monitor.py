"""What a training run shows and logs: the progress bar, metrics.jsonl, TensorBoard and wandb."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from vidman.io import atomic_write_text
from vidman.runs import jsonable

if TYPE_CHECKING:
    from vidman.training.trainer import TrainConfig


def progress_bar(cfg: TrainConfig, start: int, desc: str, main: bool):
    if not (cfg.progress and main):
        return None
    from tqdm.auto import tqdm

    return tqdm(total=cfg.steps, initial=start, desc=desc, dynamic_ncols=True,
                mininterval=0.5 if sys.stderr.isatty() else 10.0)


class MetricsLog:
    """metrics.jsonl (truncated to the resumed step), TensorBoard, and wandb when asked."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, main: bool, start: int):
        self.main = main
        self.tb = self.wandb = None
        if not main:
            return
        self.path = run_dir / "metrics.jsonl"
        if self.path.exists():  # drop rows logged after the checkpoint we resume from
            rows = [ln for ln in self.path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start]
            atomic_write_text(self.path, "".join(r + "\n" for r in rows))  # a kill here keeps the old log
        self.file = self.path.open("a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"))
        except Exception:  # tensorboard missing: jsonl is the record
            self.tb = None
        if cfg.wandb:
            try:
                import wandb

                self.wandb = wandb.init(project="vidman", dir=str(run_dir), config=jsonable(cfg.__dict__), resume="allow")
            except ImportError:
                print("wandb is not installed; logging to TensorBoard and metrics.jsonl only", file=sys.stderr)

    def write(self, step: int, row: dict) -> None:
        if not self.main:
            return
        self.file.write(json.dumps({"step": step, **row}) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in row.items():
                self.tb.add_scalar(f"train/{k}", v, step)
        if self.wandb is not None:
            self.wandb.log(row, step=step)

    def close(self) -> None:
        if not self.main:
            return
        self.file.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
