"""Training and deployment of the plain image behaviour-cloning baseline (``vidman.models.bc``).

The BC baseline sees pixels, not latents: every camera frame is decoded once, resized to the
model's image size and kept in memory as uint8; a batch is one vectorised gather
(``window_indices``) of the same m history frames (every s steps) VidMan's window holds, plus the
normalised proprioception, the mean-pooled instruction embedding and the normalised action chunk.
It trains with the shared trainer (``vidman.training.trainer.train``), so checkpoints, resume,
EMA and logging are VidMan's.

"Same wall-clock budget": the shared trainer counts steps, not seconds. ``train_bc(seconds=...)``
times the first ``PROBE_STEPS`` steps (a real part of the run, checkpointed), sets
``steps = seconds / step_time``, records the choice in ``RUN_DIR/budget.json`` (so a resumed run
keeps it) and continues from that checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from vidman.config import WindowConfig, from_dict, to_dict
from vidman.data.frames import resize_frames
from vidman.data.latents import EncodedData, encode_datasets, split_episodes
from vidman.data.lerobot import LeRobotMeta, decode_frames
from vidman.data.normalize import Normalizer, action_stats, require_finite
from vidman.data.windows import window_indices
from vidman.io import atomic_dir, load_safetensors, read_model_config, save_json
from vidman.models.bc import BC_PRESETS, BCConfig, BCPolicyNet
from vidman.models.text import InstructionCache
from vidman.models.vidman import History, policy_state
from vidman.training.trainer import TrainConfig, positive_or, train

PROBE_STEPS = 20  # steps timed to turn a seconds budget into a step count
NORMALIZATION = {"action": "mean_std", "observation.state": "mean_std"}  # MSE regression: standardised targets
FORMAT = "vidman-bc-policy/1"


# -- data ----------------------------------------------------------------------------------------

def pool_text(emb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean over tokens (sentence-transformers' pooling): (B, L, D), (B, L) -> (B, D)."""
    w = mask.to(emb.dtype)[..., None]  # (B, L, 1)
    return (emb * w).sum(1) / w.sum(1).clamp_min(1.0)


def to_uint8(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> uint8 (N, 3, size, size): the one resize both training and the policy use."""
    return (resize_frames(frames, size) * 255).round().to(torch.uint8)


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
    """BC training windows: ``batch(idx)`` gathers frames, state, pooled text and action chunks."""

    def __init__(self, data: EncodedData, window: WindowConfig, normalizer: Normalizer, frames: np.ndarray | None = None):
        if data.action is None:
            raise ValueError("BCSource needs actions in the data")
        missing = [c for c in window.cameras if c not in data.latents]
        if missing:
            raise KeyError(f"cameras {missing} were not loaded; loaded: {sorted(data.latents)}")
        self.data, self.window, self.normalizer = data, window, normalizer
        self.frames = np.arange(len(data)) if frames is None else np.asarray(frames)
        self.text = pool_text(data.text, data.text_mask)  # (num_tasks, D)

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, idx: np.ndarray) -> dict:
        d, w = self.data, self.window
        cur = self.frames[np.asarray(idx)]
        fidx, _ = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.frame_offsets)  # (B, m), clamped at episode start
        aidx, apad = window_indices(cur, d.ep_from[cur], d.ep_to[cur], w.action_offsets)  # (B, h)
        cur_t = torch.as_tensor(cur)
        return {
            "frames": {c: d.latents[c][torch.as_tensor(fidx)] for c in w.cameras},  # cam -> (B, m, 3, S, S) uint8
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


def train_bc(data: list[str], out: str | Path, window: WindowConfig | None = None, preset: str = "small",
             image_size: int = 64, steps: int | None = None, seconds: float | None = None, batch_size: int = 32,
             lr: float = 3e-4, seed: int = 0, text_encoder: str = "minilm", text_path: str | None = None,
             val_every: int = 5, ckpt_every: int = 500, progress: bool = True, keep_checkpoints: int = 2) -> Path:
    """Train the image BC baseline for ``steps`` steps or a wall-clock budget of ``seconds``.

    window: VidMan's window (m, s, chunk, cameras + wrist cameras); BC sees the m history frames of
    every camera. Held-out episodes are chosen as VidMan's stage 2 chooses them (``val_every``).
    Writes RUN_DIR/run.json, train_result.json and the policy export RUN_DIR/model."""
    from vidman.training.stages import _ema_into, _text_encoder, write_run_json

    if (steps is None) == (seconds is None):
        raise ValueError(f"train_bc: give exactly one of steps ({steps}) or seconds ({seconds})")
    steps = positive_or(steps, None, "steps")
    if seconds is not None and not seconds > 0:
        raise ValueError(f"train_bc: seconds must be > 0, got {seconds!r}")
    if preset not in BC_PRESETS:
        raise ValueError(f"unknown BC preset {preset!r}; choose one of {sorted(BC_PRESETS)}")
    out = Path(out)
    window = bc_window(window or WindowConfig(wrist_cameras=("gripperPOV",)))
    text, text_cfg = _text_encoder(text_encoder, text_path)
    encoded = load_frame_data(data, window.cameras, image_size, text)
    train_eps, val_eps = split_episodes(encoded, val_every)
    train_frames = encoded.frames_of(train_eps)
    normalizer = Normalizer(action_stats(encoded, train_frames), NORMALIZATION)
    source = BCSource(encoded, window, normalizer, train_frames)
    cfg = dataclasses.replace(BC_PRESETS[preset], image_size=image_size, cameras=len(window.cameras),
                              history=window.history, state_dim=encoded.state.shape[1], text_dim=source.text.shape[1],
                              action_dim=encoded.action.shape[1], chunk=window.chunk)
    tcfg = TrainConfig(steps=steps or PROBE_STEPS, batch_size=batch_size, lr=lr, warmup_steps=PROBE_STEPS, seed=seed,
                       ckpt_every=ckpt_every, progress=progress, keep_checkpoints=keep_checkpoints)
    torch.manual_seed(seed)
    objective = BCObjective(BCPolicyNet(cfg))
    probe_seconds = 0.0
    if seconds is not None:
        budget_file = out / "budget.json"
        if budget_file.exists():
            tcfg.steps = json.loads(budget_file.read_text())["steps"]
        else:
            probe = train(objective, source, dataclasses.replace(tcfg, steps=PROBE_STEPS, ckpt_every=PROBE_STEPS), out,
                          desc="bc: timing")
            probe_seconds = probe["seconds"]
            tcfg.steps = budget_steps(probe_seconds / PROBE_STEPS, seconds)
            save_json(budget_file, {"seconds": seconds, "probe_steps": PROBE_STEPS, "probe_seconds": probe_seconds,
                                    "step_seconds": probe_seconds / PROBE_STEPS, "steps": tcfg.steps})
    write_run_json(out, "bc", {"bc": to_dict(cfg), "window": to_dict(window), "train": to_dict(tcfg), "preset": preset,
                               "image_size": image_size, "text": to_dict(text_cfg), "budget_seconds": seconds},
                   data, val_episodes=val_eps.tolist())
    result = train(objective, source, tcfg, out, desc="bc: image behaviour cloning")
    result["seconds"] += probe_seconds
    _ema_into(objective, out)
    text_cache = {t: source.text[i] for i, t in enumerate(encoded.tasks)}
    policy = BCPolicy(objective.net, normalizer, text_cache, window, text_cfg, seed=seed, fps=encoded.fps)
    policy.save_pretrained(out / "model", extra={"val_episodes": val_eps.tolist(), "data": [str(Path(d).resolve()) for d in data]})
    save_json(out / "train_result.json", result)
    return out


# -- the deployable policy -----------------------------------------------------------------------

class BCPolicy:
    """BC network + Normalizer + pooled instruction embeddings, with the policy interface of docs/DESIGN.md."""

    def __init__(self, net: BCPolicyNet, normalizer: Normalizer, text_cache: dict, window: WindowConfig,
                 text_cfg=None, device: str | torch.device = "cpu", seed: int = 0, fps: float | None = None):
        if net.cfg.cameras != len(window.cameras) or net.cfg.history != window.history or net.cfg.chunk != window.chunk:
            raise ValueError(f"BCConfig (cameras={net.cfg.cameras}, history={net.cfg.history}, chunk={net.cfg.chunk}) "
                             f"disagrees with the window {window}")
        self.net = net.eval().to(device)
        self.cfg, self.window = net.cfg, window
        self.normalizer = normalizer
        self.text_cache = text_cache  # instruction -> pooled embedding (D_text,)
        self.text_cfg = text_cfg
        self.instructions = InstructionCache(text_cache, text_cfg, lambda emb, mask: pool_text(emb.float().cpu(), mask.cpu())[0])
        self.device = torch.device(device)
        self.seed, self.fps = seed, fps
        self.executed_steps = min(window.interval, window.chunk)  # VidMan's receding horizon
        self.reset()

    @property
    def metadata(self) -> dict:
        w = self.window
        return {"policy": "bc", "action_dim": self.cfg.action_dim, "chunk": w.chunk, "n_action_steps": self.executed_steps,
                "cameras": list(w.cameras), "image_size": self.cfg.image_size, "state_dim": self.cfg.state_dim,
                "interval": w.interval, "history": w.history, "instruction": "text",
                "known_instructions": sorted(self.text_cache), "fps": self.fps}

    def new_history(self) -> History:
        return History(self.window.interval, self.window.history, self.executed_steps)

    def reset(self) -> None:
        self.history = self.new_history()
        self.queue: deque = deque()
        self.t = 0
        torch.manual_seed(self.seed)

    def _text(self, instruction: str) -> torch.Tensor:
        return self.instructions.get(instruction).to(self.device)

    def knows_instruction(self, instruction: str) -> bool:
        """Whether the instruction is encoded already (cheap; ``prepare_instruction`` is not)."""
        return instruction in self.instructions

    def prepare_instruction(self, instruction: str) -> None:
        """Encode (and cache) an instruction ahead of inference; a server calls it from another thread."""
        self.instructions.get(instruction)

    def observation_batch(self, obs: dict, history: History) -> dict:
        """Model batch (B=1) for one observation, updating ``history`` with its frames."""
        images = obs["images"]
        missing = [c for c in self.window.cameras if c not in images]
        if missing:
            raise KeyError(f"observation lacks camera(s) {missing}; it has {sorted(images)}")
        history.observe({c: images[c] for c in self.window.cameras}, obs.get("step"))
        steps = history.steps()  # m stored steps, oldest first
        frames = {}
        for c in self.window.cameras:
            raw = torch.as_tensor(np.stack([history.raw[s][c] for s in steps]))  # (m, H, W, 3)
            frames[c] = to_uint8(raw, self.cfg.image_size)[None].to(self.device)  # (1, m, 3, S, S)
        state = torch.as_tensor(policy_state(obs["state"]), device=self.device)[None]
        state = require_finite("state after normalisation", self.normalizer.normalize("observation.state", state),
                               f"state {obs['state']} is far outside the training statistics")
        return {"frames": frames, "state": state,
                "text": self._text(obs["instruction"])[None]}

    def predict_action_chunk(self, obs: dict, history: History | None = None) -> np.ndarray:
        """Un-normalised action chunk (h, A) for one observation."""
        history = history if history is not None else self.new_history()
        with torch.inference_mode():
            act = self.normalizer.unnormalize("action", self.net.predict(self.observation_batch(obs, history)))
        return require_finite("actions", act[0].float().cpu().numpy(), "refusing to return them")

    def state_range(self, multiple: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high) of the states within ``multiple`` x the training statistics (Normalizer.bounds)."""
        return self.normalizer.bounds("observation.state", multiple)

    def select_action(self, obs: dict) -> np.ndarray:
        """Receding horizon: predict a chunk, execute its first ``executed_steps`` actions."""
        obs = {**obs, "step": self.t}
        if not self.queue:
            self.queue.extend(self.predict_action_chunk(obs, self.history)[: self.executed_steps])
        else:
            self.history.observe({c: obs["images"][c] for c in self.window.cameras}, self.t)
        self.t += 1
        return self.queue.popleft()

    def save_pretrained(self, out_dir: str | Path, extra: dict | None = None) -> Path:
        """A self-describing directory: config, weights, Normalizer, instruction embeddings (atomic)."""
        out_dir = Path(out_dir)
        with atomic_dir(out_dir) as tmp:
            save_file({k: v.contiguous().cpu() for k, v in self.net.state_dict().items()}, tmp / "model.safetensors")
            self.normalizer.save(tmp / "normalizer.safetensors")
            names = sorted(self.text_cache)
            if names:
                save_file({"emb": torch.stack([self.text_cache[n] for n in names]).contiguous()}, tmp / "text_cache.safetensors")
            meta = {"format": FORMAT, "bc": to_dict(self.cfg), "window": to_dict(self.window), "instructions": names,
                    "text": to_dict(self.text_cfg) if self.text_cfg is not None else None, "fps": self.fps, **(extra or {})}
            (tmp / "config.json").write_text(json.dumps(meta, indent=2, default=str))
        return out_dir

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu", seed: int = 0) -> "BCPolicy":
        path = Path(path)
        meta = read_model_config(path, FORMAT, "BC policy")
        net = BCPolicyNet(from_dict(BCConfig, meta["bc"]))
        net.load_state_dict(load_safetensors(path / "model.safetensors"))
        text_cache = {}
        if meta["instructions"]:
            emb = load_safetensors(path / "text_cache.safetensors")["emb"]
            text_cache = {n: emb[i] for i, n in enumerate(meta["instructions"])}
        text_cfg = None
        if meta.get("text"):
            from vidman.models.text import TextConfig

            text_cfg = from_dict(TextConfig, meta["text"])
        return cls(net, Normalizer.load(path / "normalizer.safetensors"), text_cache, from_dict(WindowConfig, meta["window"]),
                   text_cfg, device=device, seed=seed, fps=meta.get("fps"))


def load_bc_policy(path: str, device: str = "cpu", seed: int = 0) -> BCPolicy:
    """Picklable factory target for evaluation workers: ``functools.partial(load_bc_policy, path)``."""
    return BCPolicy.from_pretrained(path, device=device, seed=seed)
