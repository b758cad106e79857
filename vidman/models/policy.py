"""The policy contract evaluation and serving call, its saved form, and the loader that picks a saved policy's class.

``Policy`` owns what every deployable policy shares: the receding-horizon queue (``select_action``,
``reset``), the per-episode ``History`` of frames, the instruction cache (``InstructionCache``:
training instructions plus a bounded LRU of others, length-checked), the normalisation of the
state and un-normalisation of the actions with their NaN guards, ``metadata``, ``state_range`` and
the self-describing model directory (``save_pretrained`` / ``from_pretrained``).

It is config-driven, as LeRobot's ``PreTrainedPolicy`` is: each subclass has one typed config
(``config_class``, a ``PolicyDirConfig``: its network config, the training instructions, the text
encoder, fps) saved as the model directory's config.json; ``cls(config, normalizer)`` builds the
network, and ``load_state_dict`` restores the state: the network's weights (``net.*``) and the
training instructions' embeddings and masks (``text.emb`` (N, L, D), ``text.mask`` (N, L), one row
per ``config.instructions``). A subclass implements only the model code: ``observation_batch`` (one
observation -> a model batch) and ``sample_chunk`` (a model batch -> a normalised chunk), and
overrides what genuinely differs (``convert_text``: how an encoder's output is kept; its own files).
LeRobot's ``forward(batch) -> (loss, metrics)`` is the training objective the trainer sees
(``VidManNet.forward``, ``BCPolicyNet.forward``).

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
``load_policy(path)`` (or ``Policy.from_pretrained``) builds that class. Directories of the layout
before config-driven policies (``LEGACY_FORMAT``: the network's keys unprefixed in model.safetensors,
the text cache in text_cache.safetensors) are read into the new state on load, with a warning.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from vidman.config import from_dict, to_dict
from vidman.data.normalize import Normalizer, require_finite
from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_dir, load_safetensors, read_json, read_model_config
from vidman.models.action_queue import ActionQueue
from vidman.models.text import InstructionCache, TextConfig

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

    def read_later(self, step: int, every: int) -> bool:
        """Whether the window of a later prediction, one every ``every`` steps from step 0 (the action
        queue's schedule), reads the frame of ``step``: some prediction step step + j*s with 1 <= j < m."""
        return any((step + j * self.interval) % every == 0 for j in range(1, self.history))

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


NET_PREFIX = "net."  # the network's entries of a policy's state (model.safetensors)
TEXT_KEYS = ("text.emb", "text.mask")  # the training instructions' embeddings (N, L, D) and masks (N, L)


@dataclass(kw_only=True)
class PolicyDirConfig:
    """What every policy's config.json holds beside its own network config (a subclass adds that)."""

    instructions: list[str] = field(default_factory=list)  # training instructions: the rows of text.emb / text.mask
    text: TextConfig | None = None  # the encoder of unseen instructions; None: only the training ones are known
    fps: float | None = None  # the training data's frame rate (metadata for robot clients)
    origin: dict = field(default_factory=dict)  # what made it (held-out episodes, data roots): a record, never read back

    def __post_init__(self) -> None:
        self.instructions = list(self.instructions)
        dup = sorted({t for t in self.instructions if self.instructions.count(t) > 1})
        if dup:
            raise InvalidInput(f"{type(self).__name__}.instructions must be unique (one text row each), repeats {dup}")


class Policy:
    """A deployable policy: network + Normalizer + instruction embeddings, built from its config.

    A subclass sets ``policy_type``, ``FORMAT``, ``LEGACY_FORMAT``, ``DESCRIPTION`` and ``config_class``
    (whose config has properties ``window``, ``cameras`` (what an observation must carry),
    ``history_cameras`` (what ``History`` keeps), ``executed_steps``, ``temporal_ensemble`` and
    ``text_shape`` (L, D)); it builds its network and implements ``observation_batch`` and
    ``sample_chunk``. ``net.cfg`` has ``action_dim``, ``state_dim`` and ``image_size``.
    """

    policy_type: ClassVar[str]  # recorded in config.json; the key of POLICY_TYPES
    FORMAT: ClassVar[str]  # config.json "format" save_pretrained writes: the directory layout's version
    LEGACY_FORMAT: ClassVar[str]  # the layout before config-driven policies, migrated on load
    DESCRIPTION: ClassVar[str]  # what error messages call a directory of this class
    config_class: ClassVar[type[PolicyDirConfig]]

    def __init__(self, config: PolicyDirConfig, net: nn.Module, normalizer: Normalizer | None = None,
                 device: str | torch.device = "cpu", seed: int = 0):
        self.config = config
        self.net = net.eval().to(device)
        self.cfg = net.cfg
        self.normalizer = normalizer  # None until given: from_pretrained loads the saved one
        self.window = config.window
        self.cameras, self.history_cameras = tuple(config.cameras), tuple(config.history_cameras)
        self.executed_steps, self.temporal_ensemble = config.executed_steps, config.temporal_ensemble
        n, (length, dim) = len(config.instructions), config.text_shape
        # the state's text rows (zeros until load_state_dict / load_text); kept on the CPU, moved per request
        self.text_emb, self.text_mask = torch.zeros(n, length, dim), torch.zeros(n, length, dtype=torch.bool)
        self.instructions = InstructionCache({}, config.text, self.convert_text)
        self._index_text()
        self.device = torch.device(device)
        self.seed = seed
        self.reset()

    # -- to implement ---------------------------------------------------------------------------
    def observation_batch(self, obs: dict, history: History) -> dict:
        """The model batch (B = 1) for one observation, updating ``history`` (see ``observe``)."""
        raise NotImplementedError

    def sample_chunk(self, batch: dict, generator: torch.Generator | None = None, **kwargs) -> torch.Tensor:
        """Normalised action chunk (B, h, A) for a model batch (from ``observation_batch`` or a dataset)."""
        raise NotImplementedError

    # -- overridden where a policy differs ------------------------------------------------------
    @staticmethod
    def convert_text(emb: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """An encoder's output for one instruction, (1, L, D) and (1, L), as this policy keeps it: (L, D), (L,)
        (every token, as the STDiT's caption; BC pools them)."""
        return emb[0].float().cpu(), mask[0].cpu()

    def save_files(self, tmp: Path) -> None:
        """Write the files only this policy has (e.g. its VAE) into the model directory being written."""

    @classmethod
    def saved_parts(cls, path: Path) -> dict:
        """Constructor arguments read from those files (``save_files``) of a saved directory."""
        return {}

    # -- the text state -------------------------------------------------------------------------
    def _index_text(self) -> None:
        rows = {t: (self.text_emb[i], self.text_mask[i]) for i, t in enumerate(self.config.instructions)}
        with self.instructions._lock:  # shared with copies of this policy (the LeRobot plugin's views)
            self.instructions.known.clear()
            self.instructions.known.update(rows)

    def load_text(self, emb: torch.Tensor, mask: torch.Tensor) -> None:
        """The training instructions' embeddings (N, L, D) and masks (N, L), rows in ``config.instructions`` order."""
        want = (len(self.config.instructions), *self.config.text_shape)
        if tuple(emb.shape) != want or tuple(mask.shape) != want[:2]:
            raise InvalidInput(f"text state: emb {tuple(emb.shape)} and mask {tuple(mask.shape)} must be {want} and "
                               f"{want[:2]} ({want[0]} instructions of config.instructions; text_shape {want[1:]})")
        self.text_emb, self.text_mask = emb.detach().float().cpu().clone(), mask.detach().bool().cpu().clone()
        self._index_text()

    @property
    def known_instructions(self) -> list[str]:
        """The training instructions (encoded in the state; others need ``config.text``)."""
        return list(self.config.instructions)

    @property
    def fps(self) -> float | None:
        return self.config.fps

    @fps.setter
    def fps(self, value: float | None) -> None:
        self.config.fps = value

    # -- the state ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The network's weights (``net.*``) and the text state (``text.emb``, ``text.mask``): model.safetensors."""
        state = {NET_PREFIX + k: v for k, v in self.net.state_dict().items()}
        return {**state, TEXT_KEYS[0]: self.text_emb, TEXT_KEYS[1]: self.text_mask}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict()``'s entries, all of them (a missing or unexpected key raises)."""
        other = sorted(k for k in state if not k.startswith(NET_PREFIX) and k not in TEXT_KEYS)
        missing = [k for k in TEXT_KEYS if k not in state]
        if other or missing:
            raise InvalidInput(f"{self.DESCRIPTION} state: unexpected entries {other[:5]}, missing {missing}")
        self.net.load_state_dict({k[len(NET_PREFIX):]: v for k, v in state.items() if k.startswith(NET_PREFIX)})
        self.load_text(state[TEXT_KEYS[0]], state[TEXT_KEYS[1]])

    # -- metadata -------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        w, c = self.window, self.cfg
        return {
            "policy": self.policy_type, "action_dim": c.action_dim, "chunk": w.chunk,
            "n_action_steps": self.executed_steps, "cameras": list(self.cameras), "image_size": c.image_size,
            "state_dim": c.state_dim, "interval": w.interval, "history": w.history, "instruction": "text",
            "known_instructions": sorted(self.config.instructions), "fps": self.fps,
        }

    def state_range(self, multiple: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high) of the states within ``multiple`` x the training statistics (Normalizer.bounds);
        None without proprioception (nothing to check)."""
        return self._normalizer().bounds("observation.state", multiple) if self.cfg.state_dim else None

    def _normalizer(self) -> Normalizer:
        if self.normalizer is None:
            raise MissingInput(f"this {self.DESCRIPTION} has no Normalizer: pass one to its constructor "
                               "(or load a saved policy with from_pretrained)")
        return self.normalizer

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
        return require_finite("state after normalisation", self._normalizer().normalize("observation.state", state),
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
            act = self._normalizer().unnormalize("action", self.sample_chunk(batch, history.generator, **sample_kwargs))
        return require_finite("actions", act[0].float().cpu().numpy(), "refusing to return them")

    def select_action(self, obs: dict) -> np.ndarray:
        """Receding horizon: predict a chunk, execute its first ``executed_steps`` actions (``ActionQueue``);
        the frames of the steps in between go into the history when a later prediction's window reads them.
        The others are never read, so an environment with lazy frames (``sim.metaworld.Frames``) never renders them."""
        return self.action_queue.next(lambda t: self.predict_action_chunk({**obs, "step": t}, self.history),
                                      lambda t: self._observe_between(obs, t))

    def _observe_between(self, obs: dict, t: int) -> None:
        if self.history.read_later(t, self.action_queue.n_action_steps):
            self.history.observe({c: obs["images"][c] for c in self.history_cameras}, t)

    def warmup(self) -> None:
        """One dummy inference so the first real request pays no allocation cost."""
        if self.config.instructions:
            img = np.zeros((self.cfg.image_size, self.cfg.image_size, 3), np.uint8)
            self.predict_action_chunk({"images": {c: img for c in self.cameras}, "instruction": self.config.instructions[0],
                                       "state": np.zeros(self.cfg.state_dim, np.float32)})
        self.reset()

    # -- persistence ----------------------------------------------------------------------------
    def save_pretrained(self, out_dir: str | Path, extra: dict | None = None) -> Path:
        """A self-describing directory, written atomically: config.json (``format``, ``policy_type`` and the
        config), model.safetensors (``state_dict()``), normalizer.safetensors and the subclass's own files
        (``save_files``). ``extra``: more entries of the config's ``origin`` (held-out episodes, data)."""
        out_dir = Path(out_dir)
        config = to_dict(self.config)
        config["origin"] = {**config["origin"], **(extra or {})}
        with atomic_dir(out_dir) as tmp:
            save_file({k: v.contiguous().cpu() for k, v in self.state_dict().items()}, tmp / "model.safetensors")
            self._normalizer().save(tmp / "normalizer.safetensors")
            self.save_files(tmp)
            meta = {"format": self.FORMAT, "policy_type": self.policy_type, **config}
            (tmp / "config.json").write_text(json.dumps(meta, indent=2, default=str))
        return out_dir

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu", seed: int = 0) -> "Policy":
        """The policy saved in ``path``: ``cls(config, normalizer)``, then ``load_state_dict``; on ``Policy``
        itself, of the class its config.json records. A ``LEGACY_FORMAT`` directory is migrated in memory."""
        path = Path(path)
        if cls is Policy:
            cls = policy_class(path)
        config = cls.read_config(path)
        policy = cls(config, Normalizer.load(path / "normalizer.safetensors"), device=device, seed=seed,
                     **cls.saved_parts(path))
        legacy = read_json(path / "config.json")["format"] == cls.LEGACY_FORMAT
        policy.load_state_dict(legacy_state(path, config) if legacy else load_safetensors(path / "model.safetensors"))
        return policy

    @classmethod
    def read_config(cls, path: str | Path) -> PolicyDirConfig:
        """The ``config_class`` of a saved directory's config.json (either layout)."""
        path = Path(path)
        meta = read_model_config(path, (cls.FORMAT, cls.LEGACY_FORMAT), cls.DESCRIPTION)
        body = {k: v for k, v in meta.items() if k not in ("format", "policy_type")}
        if meta["format"] == cls.LEGACY_FORMAT:
            warnings.warn(f"{path}: a {cls.LEGACY_FORMAT} model directory (the layout before config-driven policies) is "
                          f"read into the {cls.FORMAT} layout in memory; re-save it to upgrade it "
                          "(Policy.from_pretrained(old).save_pretrained(new))", FutureWarning, stacklevel=3)
            fields = {f.name for f in dataclasses.fields(cls.config_class)}  # the rest was provenance: now `origin`
            body = {**{k: v for k, v in body.items() if k in fields},
                    "origin": {k: v for k, v in body.items() if k not in fields}}
        return from_dict(cls.config_class, body)


def legacy_state(path: Path, config: PolicyDirConfig) -> dict[str, torch.Tensor]:
    """The state of a ``LEGACY_FORMAT`` directory: model.safetensors held the network's keys unprefixed, and
    text_cache.safetensors (none without instructions) "emb" (N, L, D) and "mask" (N, L), or BC's pooled
    "emb" (N, D) without masks (one token each)."""
    state = {NET_PREFIX + k: v for k, v in load_safetensors(path / "model.safetensors").items()}
    n, shape = len(config.instructions), config.text_shape
    text = load_safetensors(path / "text_cache.safetensors") if n else {"emb": torch.zeros(0, *shape)}
    emb = text["emb"] if text["emb"].ndim == 3 else text["emb"][:, None]
    mask = text["mask"] if "mask" in text else torch.ones(emb.shape[:2], dtype=torch.bool)
    return {**state, TEXT_KEYS[0]: emb, TEXT_KEYS[1]: mask}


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
    return tuple(policy_class(directory).read_config(directory).cameras)
