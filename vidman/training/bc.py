"""Training of the plain image behaviour-cloning baseline (network and policy: ``vidman.models.bc``).

The BC baseline sees pixels, not latents (``vidman.data.pixels``: the same m history frames every s
steps VidMan's window holds, as uint8). It trains with the shared trainer (``vidman.training.trainer.train``), so checkpoints, resume,
EMA, logging and multi-process training are VidMan's (a 2-process gloo test: tests/training/test_distributed.py).

"Same wall-clock budget": the shared trainer counts steps, not seconds. ``BCTrainConfig(seconds=...)``
times the first ``PROBE_STEPS`` steps (a real part of the run, checkpointed), sets
``steps = seconds / step_time``, records the choice in ``RUN_DIR/budget.json`` (so a resumed run
keeps it) and continues from that checkpoint.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from vidman.config import to_dict
from vidman.data.latents import split_episodes
from vidman.data.normalize import Normalizer, action_stats
from vidman.data.pixels import PixelSource, load_frame_data, pixel_window
from vidman.errors import InvalidInput
from vidman.io import read_json, save_json
from vidman.models.bc import BC_PRESETS, BCPolicy, BCPolicyConfig, BCPolicyNet
from vidman.training.configs import BCTrainConfig, augment_record, refuse_other_augment
from vidman.training.trainer import TrainConfig, is_main_process, main_process_first, train, wait_for_everyone

PROBE_STEPS = 20  # steps timed to turn a seconds budget into a step count
NORMALIZATION = {"action": "mean_std", "observation.state": "mean_std"}  # MSE regression: standardised targets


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
    window = pixel_window(cfg.window)
    image_size, seed, seconds = cfg.image_size, cfg.seed, cfg.seconds
    refuse_other_augment(out, cfg)
    text, text_cfg = _text_encoder(cfg.text_encoder, cfg.text_encoder_path)
    with main_process_first():  # the main process fills the text cache, the others read it
        encoded = load_frame_data(data, window.cameras, image_size, text)
    train_eps, val_eps = split_episodes(encoded, cfg.val_every)
    train_frames = encoded.frames_of(train_eps)
    normalizer = Normalizer(action_stats(encoded, train_frames), NORMALIZATION)
    source = PixelSource(encoded, window, normalizer, train_frames, shifts=cfg.shifts)
    net_cfg = dataclasses.replace(BC_PRESETS[cfg.model], image_size=image_size, cameras=len(window.cameras),
                                  history=window.history, state_dim=encoded.state.shape[1], text_dim=source.text.shape[1],
                                  action_dim=encoded.action.shape[1], chunk=window.chunk)
    tcfg = TrainConfig(steps=cfg.steps or PROBE_STEPS, batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=PROBE_STEPS,
                       seed=seed, ckpt_every=cfg.ckpt_every, progress=progress, keep_checkpoints=cfg.keep_checkpoints)
    torch.manual_seed(seed)
    net = BCPolicyNet(net_cfg)
    probe_seconds = 0.0
    if seconds is not None:
        budget_file = out / "budget.json"
        if not budget_file.exists():
            probe = train(net, source, dataclasses.replace(tcfg, steps=PROBE_STEPS, ckpt_every=PROBE_STEPS), out,
                          desc="bc: timing")
            probe_seconds = probe["seconds"]
            if is_main_process():  # the main process's timing sets every process's step count
                steps = budget_steps(probe_seconds / PROBE_STEPS, seconds)
                save_json(budget_file, {"seconds": seconds, "probe_steps": PROBE_STEPS, "probe_seconds": probe_seconds,
                                        "step_seconds": probe_seconds / PROBE_STEPS, "steps": steps})
            wait_for_everyone()
        tcfg.steps = int(read_json(budget_file)["steps"])
    write_run_json(out, "bc", {"bc": to_dict(net_cfg), "window": to_dict(window), "train": to_dict(tcfg), "preset": cfg.model,
                               "image_size": image_size, "text": to_dict(text_cfg), "budget_seconds": seconds,
                               **augment_record(cfg)},
                   data, val_episodes=val_eps.tolist())
    result = train(net, source, tcfg, out, desc="bc: image behaviour cloning")  # its seconds include the probe's: it resumed from it
    _ema_into(net, out)
    config = BCPolicyConfig(bc=net_cfg, window=window, instructions=list(encoded.tasks), text=text_cfg, fps=encoded.fps)
    policy = BCPolicy(config, normalizer, net=net, seed=seed)
    policy.load_text(source.text[:, None], torch.ones(len(encoded.tasks), 1, dtype=torch.bool))  # pooled: one token each
    if is_main_process():
        policy.save_pretrained(out / "model", extra={"val_episodes": val_eps.tolist(), "data": [str(Path(d).resolve()) for d in data]})
        save_json(out / "train_result.json", result)
    wait_for_everyone()  # the export is complete before any process returns it
    return out
