"""The policy contract evaluation and serving call, and the loader that picks a saved policy's class.

``Policy`` owns what every deployable policy shares: the receding-horizon queue (``select_action``,
``reset``), the per-episode ``History`` of frames, the instruction cache (``InstructionCache``:
training instructions plus a bounded LRU of others, length-checked), the normalisation of the
state and un-normalisation of the actions with their NaN guards, ``metadata``, ``state_range`` and
the self-describing model directory (``save_pretrained`` / ``from_pretrained``). A subclass holds
its network and config and implements only the model code: ``observation_batch`` (one observation
-> a model batch) and ``sample_chunk`` (a model batch -> a normalised chunk). The names follow
LeRobot's ``PreTrainedPolicy`` (``select_action``, ``predict_action_chunk``, ``reset``,
``from_pretrained``, ``save_pretrained``); LeRobot's ``forward(batch) -> (loss, metrics)`` is the
training objective the trainer sees (``VidManNet.forward``, ``BCPolicyNet.forward``: (loss, metrics)).

The interface, as docs/DESIGN.md states it::

    policy.reset()                                   # new episode: clears action queue + history
    policy.select_action(obs) -> np.ndarray (A,)     # receding-horizon queue over predict_action_chunk
    policy.new_history() -> History                  # per-episode cache of history frames
    policy.predict_action_chunk(obs, history=None) -> np.ndarray (H, A)   # un-normalised actions
    policy.metadata -> dict  # {"policy", "action_dim", "chunk", "n_action_steps", "cameras", "image_size",
                             #  "state_dim", "interval", "history", "fps", "instruction": "text",
                             #  "known_instructions"}
    policy.state_range(multiple) -> (low, high) | None
    policy.knows_instruction(text) / policy.prepare_instruction(text)   # the server's text thread

A model directory records its class in ``config.json`` (``"policy_type": "vidman" | "bc"``);
``load_policy(path)`` (or ``Policy.from_pretrained``) builds that class.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from vidman.config import from_dict, to_dict
from vidman.data.normalize import Normalizer, require_finite
from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_dir, load_safetensors, read_json, read_model_config
from vidman.models.action_queue import ActionQueue
from vidman.models.text import InstructionCache

# policy_type -> (module, class); imported on first use (the subclasses import this module)
POLICY_TYPES = {"vidman": ("vidman.models.vidman", "VidManPolicy"), "bc": ("vidman.models.bc", "BCPolicy")}
# Model directories written before "policy_type" was recorded in config.json: their "format" string
# already named the class, so it is inferred from that.
LEGACY_FORMATS = {"vidman-policy/1": "vidman", "vidman-bc-policy/1": "bc"}


class History:
    """Per-episode cache of current-frame latents keyed by environment step.

    Frames are stored raw and encoded once, on first use; the window's history frames at
    ``now - j*s`` are then read from here, never re-encoded. Before the episode's first frame the
    window clamps to it, as training windows do at episode edges. Only the frames the window can
    still read are kept, so memory is bounded whatever steps arrive; a step lower than the previous
    one starts a new episode (frames and sampling noise start over, as after a reset).
    """

    def __init__(self, interval: int, history: int, stride: int, seed: int = 0, device="cpu"):
        self.interval, self.history, self.stride = interval, history, stride
        self.seed, self.device = seed, device
        self.encoded = 0  # frames encoded so far (a test checks history frames are not re-encoded)
        self.episodes = 0  # episodes started by a step going backwards
        self._start()

    def _start(self) -> None:
        # the episode's own sampling noise: the same observations give the same actions whether the
        # policy runs in-process or behind a server with many connections
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self.raw: dict[int, dict[str, np.ndarray]] = {}
        self.latents: dict[int, dict[str, torch.Tensor]] = {}
        self.step = -1

    def observe(self, images: dict[str, np.ndarray], step: int | None = None) -> None:
        step = self.step + self.stride if step is None else int(step)
        if step < self.step:  # the environment started over without a reset
            self._start()
            self.episodes += 1
        self.step = step
        self.raw[self.step] = images
        oldest = self.step - self.interval * (self.history - 1)
        older = [s for s in self.raw if s < oldest]
        for s in older:  # keep only the newest frame older than the window (it may still be read)
            if s != max(older):
                self.raw.pop(s)
                self.latents.pop(s, None)

    def steps(self) -> list[int]:
        """Stored steps used for the m history frames, oldest first (nearest stored step <= target)."""
        known = sorted(self.raw)
        out = []
        for j in range(self.history - 1, -1, -1):
            target = self.step - j * self.interval
            le = [s for s in known if s <= target]
            out.append(le[-1] if le else known[0])
        return out


def policy_state(state) -> np.ndarray:
    """An observation's state as the float32 (D,) the network takes; values float32 cannot hold are an error
    (a float64 1e300 would otherwise become inf, and NaN actions)."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.asarray(state, dtype=np.float32)
    return require_finite("state (as float32)", out, f"got {np.asarray(state).dtype} {state}")


class Policy:
    """A deployable policy: network + Normalizer + instruction embeddings, self-describing on disk.

    A subclass sets ``policy_type``, ``FORMAT`` and ``DESCRIPTION``, and before calling
    ``Policy.__init__`` the attributes ``window`` (its WindowConfig), ``executed_steps``,
    ``cameras`` (what an observation must carry) and ``history_cameras`` (what ``History`` keeps);
    it implements ``observation_batch``, ``sample_chunk`` and the persistence hooks below.
    ``net.cfg`` has ``action_dim``, ``state_dim`` and ``image_size``.
    """

    policy_type: ClassVar[str]  # recorded in config.json; the key of POLICY_TYPES
    FORMAT: ClassVar[str]  # config.json "format": the directory layout's version
    DESCRIPTION: ClassVar[str]  # what error messages call a directory of this class
    temporal_ensemble: float = 0.0  # >0: ACT-style temporal ensembling in select_action

    def __init__(self, net: nn.Module, normalizer: Normalizer, text_cache: dict, text_cfg=None,
                 device: str | torch.device = "cpu", seed: int = 0, fps: float | None = None):
        self.net = net.eval().to(device)
        self.cfg = net.cfg
        self.normalizer = normalizer
        self.text_cache = text_cache  # the training instructions -> their embedding (saved with the policy)
        self.text_cfg = text_cfg  # the encoder of unseen instructions; None: only the training ones
        self.instructions = InstructionCache(text_cache, text_cfg, self.convert_text)
        self.device = torch.device(device)
        self.seed = seed
        self.fps = fps  # the training data's frame rate (metadata for robot clients)
        self.reset()

    # -- to implement ---------------------------------------------------------------------------
    @staticmethod
    def convert_text(emb: torch.Tensor, mask: torch.Tensor) -> Any:
        """An encoder's output for one instruction, (1, L, D) and (1, L), as this policy keeps it."""
        raise NotImplementedError

    def instruction_tokens(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The instruction as token embeddings (L, D) and mask (L,) on the CPU (a text encoder's output)."""
        raise NotImplementedError

    def observation_batch(self, obs: dict, history: History) -> dict:
        """The model batch (B = 1) for one observation, updating ``history`` (see ``observe``)."""
        raise NotImplementedError

    def sample_chunk(self, batch: dict, generator: torch.Generator | None = None, **kwargs) -> torch.Tensor:
        """Normalised action chunk (B, h, A) for a model batch (from ``observation_batch`` or a dataset)."""
        raise NotImplementedError

    def config_dict(self) -> dict:
        """This policy's own entries of config.json (its network config and window)."""
        raise NotImplementedError

    def text_tensors(self, names: list[str]) -> dict[str, torch.Tensor]:
        """``text_cache`` of these instructions as the tensors of text_cache.safetensors."""
        raise NotImplementedError

    @staticmethod
    def text_cache_from(tensors: dict[str, torch.Tensor], names: list[str]) -> dict:
        raise NotImplementedError

    @classmethod
    def net_from_config(cls, meta: dict) -> nn.Module:
        raise NotImplementedError

    @classmethod
    def from_parts(cls, path: Path, meta: dict, net: nn.Module, normalizer: Normalizer, text_cache: dict, text_cfg,
                   device, seed: int) -> "Policy":
        """The policy from its loaded pieces (a subclass reads its own extra files from ``path``)."""
        raise NotImplementedError

    @staticmethod
    def cameras_in(meta: dict) -> tuple[str, ...]:
        """The cameras (``metadata["cameras"]``) of the policy that config.json ``meta`` describes."""
        raise NotImplementedError

    def save_files(self, tmp: Path) -> None:
        """Write the files only this policy has (e.g. its VAE) into the model directory being written."""

    # -- metadata -------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        w, c = self.window, self.cfg
        return {
            "policy": self.policy_type, "action_dim": c.action_dim, "chunk": w.chunk,
            "n_action_steps": self.executed_steps, "cameras": list(self.cameras), "image_size": c.image_size,
            "state_dim": c.state_dim, "interval": w.interval, "history": w.history, "instruction": "text",
            "known_instructions": sorted(self.text_cache), "fps": self.fps,
        }

    def state_range(self, multiple: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high) of the states within ``multiple`` x the training statistics (Normalizer.bounds);
        None without proprioception (nothing to check)."""
        return self.normalizer.bounds("observation.state", multiple) if self.cfg.state_dim else None

    # -- episode state --------------------------------------------------------------------------
    def new_history(self) -> History:
        w = self.window
        return History(w.interval, w.history, self.executed_steps, self.seed, self.device)

    def reset(self) -> None:
        self.history = self.new_history()
        self.action_queue = ActionQueue(self.executed_steps, self.temporal_ensemble)

    def set_execution(self, n_action_steps: int | None = None, temporal_ensemble: float | None = None) -> "Policy":
        """Override how chunks are executed in closed loop (None keeps the saved setting): the receding
        horizon ``n_action_steps`` (1..chunk) and ACT's ``temporal_ensemble`` coefficient (0 = off). Starts a
        new episode; returns self."""
        n = self.executed_steps if n_action_steps is None else int(n_action_steps)
        te = self.temporal_ensemble if temporal_ensemble is None else float(temporal_ensemble)
        ActionQueue.check(n, te, chunk=self.window.chunk)  # both, before anything changes
        self.executed_steps, self.temporal_ensemble = n, te
        self.reset()
        return self

    @property
    def t(self) -> int:
        """Environment steps ``select_action`` has taken in this episode."""
        return self.action_queue.t

    # -- observations ---------------------------------------------------------------------------
    def observe(self, obs: dict, history: History) -> list[int]:
        """Check the observation's cameras, store its frames in ``history``; the m history steps, oldest first."""
        images = obs["images"]
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise KeyError(f"observation lacks camera(s) {missing}; it has {sorted(images)}")
        history.observe({c: images[c] for c in self.history_cameras}, obs.get("step"))
        return history.steps()

    def normalized_state(self, obs: dict) -> torch.Tensor:
        """(1, D) normalised proprioception; (1, 0) for a policy trained without it (any state sent is ignored)."""
        if not self.cfg.state_dim:
            return torch.zeros(1, 0, device=self.device)
        state = torch.as_tensor(policy_state(obs["state"]), device=self.device)[None]
        return require_finite("state after normalisation", self.normalizer.normalize("observation.state", state),
                              f"state {obs['state']} is far outside the training statistics")

    def knows_instruction(self, instruction: str) -> bool:
        """Whether the instruction is encoded already (cheap; ``prepare_instruction`` is not)."""
        return instruction in self.instructions

    def prepare_instruction(self, instruction: str) -> None:
        """Encode (and cache) an instruction ahead of inference; a server calls it from another thread."""
        self.instructions.get(instruction)

    # -- the policy API -------------------------------------------------------------------------
    def predict_action_chunk(self, obs: dict, history: History | None = None, **sample_kwargs) -> np.ndarray:
        """Un-normalised action chunk (h, A) for one observation; non-finite actions are an error."""
        history = history if history is not None else self.new_history()
        with torch.inference_mode():
            batch = self.observation_batch(obs, history)
            act = self.normalizer.unnormalize("action", self.sample_chunk(batch, history.generator, **sample_kwargs))
        return require_finite("actions", act[0].float().cpu().numpy(), "refusing to return them")

    def select_action(self, obs: dict) -> np.ndarray:
        """Receding horizon: predict a chunk, execute its first ``executed_steps`` actions (``ActionQueue``);
        the frames of the steps in between still go into the history."""
        return self.action_queue.next(
            lambda t: self.predict_action_chunk({**obs, "step": t}, self.history),
            lambda t: self.history.observe({c: obs["images"][c] for c in self.history_cameras}, t))

    def warmup(self) -> None:
        """One dummy inference so the first real request pays no allocation cost."""
        if self.text_cache:
            img = np.zeros((self.cfg.image_size, self.cfg.image_size, 3), np.uint8)
            self.predict_action_chunk({"images": {c: img for c in self.cameras}, "instruction": next(iter(self.text_cache)),
                                       "state": np.zeros(self.cfg.state_dim, np.float32)})
        self.reset()

    # -- persistence ----------------------------------------------------------------------------
    def save_pretrained(self, out_dir: str | Path, extra: dict | None = None) -> Path:
        """A self-describing directory, written atomically: config.json (format, policy_type, the
        subclass's config), model.safetensors, normalizer.safetensors, text_cache.safetensors and
        the subclass's own files. ``extra``: more config.json entries (held-out episodes, data)."""
        out_dir = Path(out_dir)
        with atomic_dir(out_dir) as tmp:
            save_file({k: v.contiguous().cpu() for k, v in self.net.state_dict().items()}, tmp / "model.safetensors")
            self.normalizer.save(tmp / "normalizer.safetensors")
            names = sorted(self.text_cache)
            if names:
                save_file({k: v.contiguous() for k, v in self.text_tensors(names).items()}, tmp / "text_cache.safetensors")
            self.save_files(tmp)
            meta = {"format": self.FORMAT, "policy_type": self.policy_type, **self.config_dict(), "instructions": names,
                    "text": to_dict(self.text_cfg) if self.text_cfg is not None else None, "fps": self.fps,
                    **(extra or {})}
            (tmp / "config.json").write_text(json.dumps(meta, indent=2, default=str))
        return out_dir

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu", seed: int = 0) -> "Policy":
        """The policy saved in ``path``; on ``Policy`` itself, of the class its config.json records."""
        from vidman.models.text import TextConfig

        path = Path(path)
        if cls is Policy:
            cls = policy_class(path)
        meta = read_model_config(path, cls.FORMAT, cls.DESCRIPTION)
        net = cls.net_from_config(meta)
        net.load_state_dict(load_safetensors(path / "model.safetensors"))
        names = meta["instructions"]
        text_cache = cls.text_cache_from(load_safetensors(path / "text_cache.safetensors"), names) if names else {}
        text_cfg = from_dict(TextConfig, meta["text"]) if meta.get("text") else None
        return cls.from_parts(path, meta, net, Normalizer.load(path / "normalizer.safetensors"), text_cache, text_cfg,
                              device, seed)


def policy_type(model_dir: str | Path) -> str:
    """The ``policy_type`` a model directory records (inferred from ``format`` for older directories)."""
    cfg_file = Path(model_dir) / "config.json"
    if not cfg_file.exists():
        raise MissingInput(f"{cfg_file}: not a policy directory (no config.json)")
    meta = read_json(cfg_file)
    kind = meta.get("policy_type") or LEGACY_FORMATS.get(meta.get("format"))
    if kind not in POLICY_TYPES:
        raise InvalidInput(f"{cfg_file}: not a saved policy (policy_type {meta.get('policy_type')!r}, format "
                           f"{meta.get('format')!r}); policy types: {sorted(POLICY_TYPES)}")
    return kind


def policy_class(model_dir: str | Path) -> type[Policy]:
    """The Policy subclass that saved ``model_dir``."""
    module, name = POLICY_TYPES[policy_type(model_dir)]
    return getattr(importlib.import_module(module), name)


def model_dir(path: str | Path) -> Path:
    """``path/model`` of a run directory, or ``path`` itself if it is the model directory."""
    path = Path(path)
    found = path / "model" if (path / "model").is_dir() else path
    if not found.is_dir():
        raise MissingInput(f"no model directory at {path}/model (nor is {path} one)")
    return found


def load_policy(path: str | Path, device: str = "cpu", seed: int = 0, n_action_steps: int | None = None,
                temporal_ensemble: float | None = None) -> Policy:
    """The policy of a run directory (RUN_DIR/model) or model directory, of the class it records
    (VidManPolicy or BCPolicy); ``n_action_steps`` / ``temporal_ensemble`` override its saved execution
    (``Policy.set_execution``). Picklable as an evaluation worker's factory:
    ``functools.partial(load_policy, path, "cpu", seed)``."""
    policy = Policy.from_pretrained(model_dir(path), device=device, seed=seed)
    if n_action_steps is not None or temporal_ensemble is not None:
        policy.set_execution(n_action_steps, temporal_ensemble)
    return policy


def policy_cameras(path: str | Path) -> tuple[str, ...]:
    """The cameras a saved policy reads (what an evaluator must render), from its config.json alone."""
    directory = model_dir(path)
    return policy_class(directory).cameras_in(read_json(directory / "config.json"))
