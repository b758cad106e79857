"""Training of the plain image behaviour-cloning baseline (network and policy: ``vidman.models.bc``).

The BC baseline sees pixels, not latents: every camera frame is decoded once, resized to the
model's image size and kept in memory as uint8; a batch is one vectorised gather
(``window_indices``) of the same m history frames (every s steps) VidMan's window holds, plus the
normalised proprioception, the mean-pooled instruction embedding and the normalised action chunk.
It trains with the shared trainer (``vidman.training.trainer.train``), so checkpoints, resume,
EMA and logging are VidMan's.

"Same wall-clock budget": the shared trainer counts steps, not seconds. ``BCTrainConfig(seconds=...)``
times the first ``PROBE_STEPS`` steps (a real part of the run, checkpointed), sets
``steps = seconds / step_time``, records the choice in ``RUN_DIR/budget.json`` (so a resumed run
keeps it) and continues from that checkpoint.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vidman.config import WindowConfig, to_dict
from vidman.data.frames import shift_frames
from vidman.data.latents import EncodedData, encode_datasets, split_episodes
from vidman.data.lerobot import LeRobotMeta, decode_frames
from vidman.data.normalize import Normalizer, action_stats
from vidman.data.windows import window_indices
from vidman.errors import InvalidInput
from vidman.io import read_json, save_json
from vidman.models.bc import BC_PRESETS, BCPolicy, BCPolicyNet, pool_text, to_uint8
from vidman.training.configs import BCTrainConfig, augment_record, refuse_other_augment
from vidman.training.trainer import TrainConfig, train

PROBE_STEPS = 20  # steps timed to turn a seconds budget into a step count
NORMALIZATION = {"action": "mean_std", "observation.state": "mean_std"}  # MSE regression: standardised targets


# -- data ----------------------------------------------------------------------------------------

def load_frame_data(roots: list[str], cameras: tuple[str, ...], image_size: int, text_encoder,
                    chunk: int = 512) -> EncodedData:
    """Datasets as ``EncodedData`` whose ``latents[camera]`` hold uint8 pixels (N, 3, S, S), not VAE latents.

    Episodes, tasks, states, actions and text come from ``encode_datasets`` (no camera encoded there),
    so frame order and episode bookkeeping are exactly those of the VidMan runs on the same data."""
    data = encode_datasets(roots, (), None, text_encoder, image_size)
    frames: dict[str, list[torch.Tensor]] = {c: [] for c in cameras}
    for root in roots:
        meta = LeRobotMeta.load(root)
        for c in cameras:
            raw = torch.from_numpy(decode_frames(meta, c))  # (N_root, H, W, 3); full key or short name
            frames[c].append(torch.cat([to_uint8(raw[i : i + chunk], image_size) for i in range(0, len(raw), chunk)]))
    data.latents = {c: torch.cat(v) for c, v in frames.items()}
    for c, x in data.latents.items():
        if len(x) != len(data):
            raise ValueError(f"camera {c!r}: {len(x)} decoded frames but {len(data)} rows in the datasets {roots}")
    return data


class BCSource:
    """BC training windows: ``batch(idx)`` gathers frames, state, pooled text and action chunks.

    ``shifts`` (``frames.shift_offsets``) are image-augmentation views, as VidMan's stage 2 takes them
    (``WindowSource(views=...)``): position ``p`` is frame ``p % len(frames)`` shifted by
    ``shifts[p // len(frames)]``, one shift for all of a sample's frames and cameras."""

    def __init__(self, data: EncodedData, window: WindowConfig, normalizer: Normalizer, frames: np.ndarray | None = None,
                 shifts: list[tuple[int, int]] | None = None):
        self.shifts = [tuple(v) for v in (shifts or [(0, 0)])]
        if data.action is None:
            raise ValueError("BCSource needs actions in the data")
        missing = [c for c in window.cameras if c not in data.latents]
        if missing:
            raise KeyError(f"cameras {missing} were not loaded; loaded: {sorted(data.latents)}")
        self.data, self.window, self.normalizer = data, window, normalizer
        self.frames = np.arange(len(data)) if frames is None else np.asarray(frames)
        self.text = pool_text(data.text, data.text_mask)  # (num_tasks, D)

    def __len__(self) -> int:
        return len(self.frames) * len(self.shifts)

    def _frames(self, camera: str, idx: torch.Tensor, view: np.ndarray) -> torch.Tensor:
        x = self.data.latents[camera][idx]  # (B, m, 3, S, S) uint8
        for v in np.unique(view):
            if self.shifts[v] != (0, 0):
                m = torch.from_numpy(view == v)
                x[m] = shift_frames(x[m], *self.shifts[v])
        return x

    def batch(self, idx: np.ndarray) -> dict:
        d, w = self.data, self.window
        pos = np.asarray(idx)
        cur, view = self.frames[pos % len(self.frames)], pos // len(self.frames)
        fidx, _ = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.frame_offsets)  # (B, m), clamped at episode start
        aidx, apad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.action_offsets)  # (B, h)
        cur_t = torch.as_tensor(cur)
        return {
            "frames": {c: self._frames(c, torch.as_tensor(fidx), view) for c in w.cameras},  # cam -> (B, m, 3, S, S) uint8
            "state": self.normalizer.normalize("observation.state", d.state[cur_t]),  # (B, D)
            "text": self.text[d.task[cur_t]],  # (B, D_text)
            "action": self.normalizer.normalize("action", d.action[torch.as_tensor(aidx)]),  # (B, h, A)
            "action_is_pad": torch.as_tensor(apad),  # (B, h)
        }


def bc_window(window: WindowConfig) -> WindowConfig:
    """The BC baseline's window: VidMan's m history frames of every camera (wrist included), no future."""
    return dataclasses.replace(window, future=0, cameras=(*window.cameras, *window.wrist_cameras), wrist_cameras=())


class BCObjective(nn.Module):
    """The trainer's view of the BC network: ``forward(batch) -> (loss, metrics)``."""

    def __init__(self, net: BCPolicyNet):
        super().__init__()
        self.net = net

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        return self.net.loss(batch)


# -- training ------------------------------------------------------------------------------------

def budget_steps(step_seconds: float, seconds: float, minimum: int = PROBE_STEPS) -> int:
    """Optimizer steps that fill ``seconds`` at ``step_seconds`` per step (at least ``minimum``)."""
    if seconds <= 0 or step_seconds <= 0:
        raise ValueError(f"budget_steps needs positive times, got seconds={seconds}, step_seconds={step_seconds}")
    return max(minimum, int(seconds / step_seconds))


def train_bc(data: list[str], out: str | Path, cfg: BCTrainConfig, *, progress: bool = True) -> Path:
    """Train the image BC baseline (``cfg``: ``BCTrainConfig.resolve(...)``) for ``cfg.steps`` steps or
    a wall-clock budget of ``cfg.seconds``.

    The window is VidMan's (m, s, chunk, cameras + wrist cameras); BC sees the m history frames of
    every camera. Held-out episodes are chosen as VidMan's stage 2 chooses them (``val_every``).
    Writes RUN_DIR/run.json, train_result.json and the policy export RUN_DIR/model."""
    from vidman.training.stages import _ema_into, _text_encoder, write_run_json

    if cfg.model not in BC_PRESETS:
        raise InvalidInput(f"unknown BC preset {cfg.model!r}; choose one of {sorted(BC_PRESETS)}")
    out = Path(out)
    window = bc_window(cfg.window)
    image_size, seed, seconds = cfg.image_size, cfg.seed, cfg.seconds
    refuse_other_augment(out, cfg)
    text, text_cfg = _text_encoder(cfg.text_encoder, cfg.text_encoder_path)
    encoded = load_frame_data(data, window.cameras, image_size, text)
    train_eps, val_eps = split_episodes(encoded, cfg.val_every)
    train_frames = encoded.frames_of(train_eps)
    normalizer = Normalizer(action_stats(encoded, train_frames), NORMALIZATION)
    source = BCSource(encoded, window, normalizer, train_frames, shifts=cfg.shifts)
    net_cfg = dataclasses.replace(BC_PRESETS[cfg.model], image_size=image_size, cameras=len(window.cameras),
                                  history=window.history, state_dim=encoded.state.shape[1], text_dim=source.text.shape[1],
                                  action_dim=encoded.action.shape[1], chunk=window.chunk)
    tcfg = TrainConfig(steps=cfg.steps or PROBE_STEPS, batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=PROBE_STEPS,
                       seed=seed, ckpt_every=cfg.ckpt_every, progress=progress, keep_checkpoints=cfg.keep_checkpoints)
    torch.manual_seed(seed)
    objective = BCObjective(BCPolicyNet(net_cfg))
    probe_seconds = 0.0
    if seconds is not None:
        budget_file = out / "budget.json"
        if budget_file.exists():
            tcfg.steps = int(read_json(budget_file)["steps"])
        else:
            probe = train(objective, source, dataclasses.replace(tcfg, steps=PROBE_STEPS, ckpt_every=PROBE_STEPS), out,
                          desc="bc: timing")
            probe_seconds = probe["seconds"]
            tcfg.steps = budget_steps(probe_seconds / PROBE_STEPS, seconds)
            save_json(budget_file, {"seconds": seconds, "probe_steps": PROBE_STEPS, "probe_seconds": probe_seconds,
                                    "step_seconds": probe_seconds / PROBE_STEPS, "steps": tcfg.steps})
    write_run_json(out, "bc", {"bc": to_dict(net_cfg), "window": to_dict(window), "train": to_dict(tcfg), "preset": cfg.model,
                               "image_size": image_size, "text": to_dict(text_cfg), "budget_seconds": seconds,
                               **augment_record(cfg)},
                   data, val_episodes=val_eps.tolist())
    result = train(objective, source, tcfg, out, desc="bc: image behaviour cloning")
    result["seconds"] += probe_seconds
    _ema_into(objective, out)
    text_cache = {t: source.text[i] for i, t in enumerate(encoded.tasks)}
    policy = BCPolicy(objective.net, normalizer, text_cache, window, text_cfg, seed=seed, fps=encoded.fps)
    policy.save_pretrained(out / "model", extra={"val_episodes": val_eps.tolist(), "data": [str(Path(d).resolve()) for d in data]})
    save_json(out / "train_result.json", result)
    return out
