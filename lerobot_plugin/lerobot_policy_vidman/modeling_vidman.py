"""vidman's policies as LeRobot ``PreTrainedPolicy`` classes (``VidManPolicy``, ``VidManBCPolicy``).

Each wraps one vidman ``Policy`` (vidman/models/policy.py) and registers its network (and, for
VidMan, its VAE) as submodules, so LeRobot's optimizer, ``.to(device)``, ``state_dict`` and
model.safetensors see them. Inference runs vidman's own code, per environment of a batch: its
``History`` of frames (VidMan: their latents, encoded once) and its receding-horizon ``ActionQueue``.
LeRobot's processors normalise the state and un-normalise the actions (``processor_vidman``), so
the wrapped policy runs with an identity normaliser; the vidman run saved beside LeRobot's files
(``run.json`` and ``model/``) keeps vidman's own normaliser with the same statistics.

Training (``VidManPolicy.forward``, under lerobot-train) encodes the batch's frames with the frozen
VAE on every step: LeRobot's dataset hands over pixels, where vidman's own trainer reads a latent
cache (docs/DESIGN.md, "The LeRobot plugin").
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from vidman.data.frames import resize_frames
from vidman.data.normalize import Normalizer
from vidman.models.policy import Policy, load_policy

from .configuration_vidman import VIDMAN_SUBDIR, VidManBCConfig, VidManConfig, _VidmanBase, camera_feature, stage1_meta

STATE_KEY, ACTION_KEY = "observation.state", "action"
# the task lerobot-policy-server warms a deployment with (lerobot/remote_inference/deployment.py): a policy
# that knows only its training instructions runs the warmup on one of them (its actions are discarded)
WARMUP_TASK = "warmup"


def identity_view(policy: Policy) -> Policy:
    """The same policy (shared network, text cache) with an identity normaliser: it takes normalised
    states and returns normalised actions, as LeRobot's processors expect of a policy."""
    view = copy.copy(policy)
    view.normalizer = Normalizer({}, {STATE_KEY: "identity", ACTION_KEY: "identity"})
    view.reset()
    return view


def frames_uint8(x: Tensor) -> np.ndarray:
    """LeRobot's float [0, 1] frame(s) (..., 3, H, W) -> uint8 (..., H, W, 3), as cameras and datasets
    hold them (the float frames are uint8 / 255, so this is exact)."""
    return (x.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).movedim(-3, -1).cpu().numpy()


def _stats_numpy(stats: dict | None, key: str) -> dict[str, np.ndarray]:
    if not stats or key not in stats:
        return {}
    return {k: np.asarray(v.cpu() if isinstance(v, Tensor) else v, dtype=np.float32) for k, v in stats[key].items()}


def _read_record(directory: Path) -> dict:
    """directory/run.json (vidman's run record), or {} where there is none."""
    from vidman.io import read_json

    return read_json(directory / "run.json") if (directory / "run.json").is_file() else {}


class _VidmanPolicy(PreTrainedPolicy):
    """The shared wrapper: a vidman ``Policy`` (``self.inner``) behind LeRobot's interface."""

    config_class = _VidmanBase
    name = "vidman_base"

    def __init__(self, config: _VidmanBase, dataset_stats: dict | None = None, inner: Policy | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.run_record: dict = {}  # vidman's run.json of this policy (written beside LeRobot's files)
        if inner is None:
            saved = Path(config.pretrained_path) / VIDMAN_SUBDIR if config.pretrained_path else None
            if saved is not None and (saved / "config.json").is_file():
                inner = load_policy(saved, seed=getattr(config, "seed", 0))
                self.run_record = _read_record(saved.parent)
            elif config.pretrained_path and not Path(config.pretrained_path).is_dir():
                raise FileNotFoundError(f"{config.pretrained_path}: not a local directory (the vidman plugin loads "
                                        "policies from local directories only)")
            else:
                inner = self.build(config, dataset_stats)
        if config.n_action_steps is not None:
            inner.set_execution(n_action_steps=config.n_action_steps)
        self.inner = inner
        self.net = inner.net  # registered: LeRobot's optimizer, device moves and model.safetensors see it
        tok = getattr(inner, "tokenizer", None)
        if isinstance(tok, torch.nn.Module):
            self.vae = tok.requires_grad_(False)
        self._view = identity_view(inner)
        self._envs: list[Policy] = []

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """LeRobot's loader, with ``config.pretrained_path`` naming the directory (lerobot 0.6 leaves it
        unset when it reads the config itself, and the vidman run inside it is found from there)."""
        from lerobot.configs import PreTrainedConfig

        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path)
        if config.pretrained_path is None and Path(pretrained_name_or_path).is_dir():
            config.pretrained_path = Path(pretrained_name_or_path)
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # -- building ----------------------------------------------------------------------------------
    def build(self, config, dataset_stats) -> Policy:
        raise ValueError(f"{type(self).__name__} loads a policy exported by `vidman export-lerobot` "
                         f"(--policy.path=DIR); {config.pretrained_path} holds no {VIDMAN_SUBDIR}/ directory")

    # -- LeRobot's interface -----------------------------------------------------------------------
    def get_optim_params(self):
        return [p for p in self.net.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._envs = []

    def drop_queued_actions(self) -> None:
        """Discard each environment's queued actions (a new task takes effect at once); its frames stay."""
        for e in self._envs:
            e.action_queue.actions.clear()
            e.action_queue.ensemble = []

    def count_queued_actions(self) -> int:
        return sum(len(e.action_queue.actions) for e in self._envs)

    def chunk_inference_spec(self):
        """LeRobot's chunk-serving contract (lerobot-policy-server's PolicyRunner, 0.7): the runner passes
        the current observation only, and the policy keeps the history of frames itself, per session
        (``History``, cleared by ``reset``): each ``predict_action_chunk`` call is taken to come
        ``n_action_steps`` environment steps after the previous one, as in vidman's receding horizon. A
        chunk holds h = chunk actions; the runner returns its first ``n_action_steps``."""
        from lerobot.policies.chunk import ChunkPolicySpec, ExecutionMode

        return ChunkPolicySpec(prediction_steps=int(self.inner.window.chunk), execution_steps=int(self.inner.executed_steps),
                               modes=(ExecutionMode.CHUNK,), current_observation_only=True, retains_session_state=True)

    def validate_chunk_input_features(self, features) -> None:
        """The serving contract's features: exactly the policy's inputs; frames of any size (vidman resizes
        every frame with ``resize_frames``, the one frame policy of training and serving), other inputs
        of the policy's shape."""
        expected = self.config.input_features or {}
        supplied = {f.name: f for f in features}
        if supplied.keys() != expected.keys():
            raise ValueError(f"the served features {sorted(supplied)} must be the policy's inputs {sorted(expected)}")
        for name, feature in expected.items():
            got = supplied[name]
            if name in self.config.image_features:
                if got.kind != "rgb" or len(got.shape) != 3 or got.shape[-1] != 3:
                    raise ValueError(f"{name}: an RGB (H, W, 3) feature, got {got.kind} {got.shape}")
            elif got.kind != "tensor" or tuple(got.shape) != tuple(feature.shape):
                raise ValueError(f"{name}: a tensor of shape {tuple(feature.shape)}, got {got.kind} {got.shape}")

    def _env_policies(self, n: int) -> list[Policy]:
        """One view per environment of the batch (its own History and ActionQueue; the network shared)."""
        device = next(self.net.parameters()).device
        if len(self._envs) != n or self._view.device != device:
            self._view.device = device
            self._envs = [copy.copy(self._view) for _ in range(n)]
            for e in self._envs:
                e.reset()
        return self._envs

    def observations(self, batch: dict) -> list[dict]:
        """vidman observations (vidman's observation format, docs/DESIGN.md) of a LeRobot batch."""
        images = {}
        for cam in self.inner.cameras:
            key = camera_feature(cam)
            if key not in batch:
                raise KeyError(f"the batch lacks {key!r} (the policy reads cameras {list(self.inner.cameras)}); "
                               f"it has {sorted(k for k in batch if 'image' in k)}")
            x = batch[key]
            images[cam] = frames_uint8(x if x.ndim == 4 else x[None])
        n = next(iter(images.values())).shape[0]
        tasks = self._tasks(batch, n)
        state = batch.get(STATE_KEY)
        states = state.detach().float().reshape(n, -1).cpu().numpy() if state is not None else np.zeros((n, 0), np.float32)
        return [{"images": {c: v[b] for c, v in images.items()}, "state": states[b], "instruction": tasks[b]}
                for b in range(n)]

    def _tasks(self, batch: dict, n: int) -> list[str]:
        task = batch.get("task")
        if task is None:
            known = sorted(self.inner.known_instructions)
            if len(known) != 1:
                raise KeyError(f"the batch has no 'task' (the instruction) and the policy knows {len(known)} "
                               f"instructions; pass the task (lerobot-eval and lerobot-record do)")
            task = known[0]
        tasks = [task] * n if isinstance(task, str) else list(task)
        if WARMUP_TASK in tasks and self.inner.known_instructions and not self.inner.knows_instruction(WARMUP_TASK):
            first = sorted(self.inner.known_instructions)[0]
            tasks = [first if t == WARMUP_TASK else t for t in tasks]
        return tasks

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised action chunks (B, h, A); each environment's history advances ``n_action_steps``."""
        obs = self.observations(batch)
        envs = self._env_policies(len(obs))
        out = [torch.as_tensor(e.predict_action_chunk(o, e.history)) for e, o in zip(envs, obs)]
        return torch.stack(out).to(next(self.net.parameters()).device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised actions (B, A): vidman's receding horizon, per environment."""
        obs = self.observations(batch)
        envs = self._env_policies(len(obs))
        out = [torch.as_tensor(e.select_action(o)) for e, o in zip(envs, obs)]
        return torch.stack(out).to(next(self.net.parameters()).device)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        raise NotImplementedError(f"{type(self).__name__} is inference only")

    # -- persistence -------------------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, *args, **kwargs) -> None:
        super()._save_pretrained(save_directory, *args, **kwargs)  # lerobot 0.6 also passes state_dict
        if not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0:  # the main process writes
            from vidman.io import save_json

            self.inner.save_pretrained(Path(save_directory) / VIDMAN_SUBDIR)
            save_json(Path(save_directory) / "run.json", {**self.run_record, "lerobot_type": self.config.type})


class VidManPolicy(_VidmanPolicy):
    """VidMan stage 2 in LeRobot: trained by lerobot-train, run by lerobot-eval / rollout / policy server."""

    config_class = VidManConfig
    name = "vidman"

    def build(self, config: VidManConfig, dataset_stats) -> Policy:
        """A new stage-2 policy on a vidman stage-1 run (``world_model``) or from scratch (``vae``)."""
        from vidman.models.vidman import VidManNet, VidManPolicyConfig
        from vidman.models.vidman import VidManPolicy as Stage2Policy
        from vidman.training.configs import Stage2Config
        from vidman.training.presets import run_preset
        from vidman.config import to_dict
        from vidman.runs import run_record
        from vidman.training.stages import NORMALIZATION, stage2_parts, stage2_policy_config

        if not (config.world_model or config.vae):
            raise ValueError("--policy.type=vidman needs --policy.world_model=STAGE1_RUN (a `vidman pretrain` run), "
                             "or --policy.vae=VAE_DIR to train stage 2 from scratch (`vidman train-vae` makes one)")
        if config.world_model:
            w = stage1_meta(config.world_model)["world"]["window"]
            cams, wrist = config.camera_roles(tuple(w["cameras"]), tuple(w["wrist_cameras"]))
        else:
            cams, wrist = config.camera_roles()
        m, s, h = config._window()
        cfg2 = Stage2Config.resolve(
            config.preset, history=m, interval=s, chunk=h, cameras=tuple(cams), wrist_cameras=tuple(wrist),
            variant=config.variant, future_input=config.future_input, freeze_backbone=config.freeze_backbone,
            head_prediction=config.head_prediction, gate_init=config.gate_init,
            text_encoder_path=config.text_encoder_path, seed=config.seed)
        wcfg, world, tokenizer, text, text_cfg, image_size = stage2_parts(cfg2, init=config.world_model, vae=config.vae)
        state = config.robot_state_feature
        state_dim = int(state.shape[0]) if state is not None else 0
        pcfg = stage2_policy_config(run_preset(cfg2.preset), cfg2, wcfg, state_dim, int(config.action_feature.shape[0]),
                                    image_size)
        torch.manual_seed(config.seed)
        net = VidManNet(pcfg)
        if world is not None:
            net.world.load_state_dict(world.state_dict())
        meta = getattr(config, "_runtime_dataset_meta", None)
        tasks = list(config.instructions) or (list(meta.tasks.index) if meta is not None else [])
        modes = {k: v for k, v in NORMALIZATION.items() if k != STATE_KEY or state_dim}
        stats = {k: _stats_numpy(dataset_stats, k) for k in modes}
        frame = config.image_features[camera_feature(cams[0])].shape  # (3, H, W)
        pconfig = VidManPolicyConfig(policy=pcfg, text=text_cfg, instructions=tasks, fps=getattr(meta, "fps", None),
                                     input_image_size=int(frame[1]) if frame[1] == frame[2] else [int(frame[1]), int(frame[2])])
        inner = Stage2Policy(pconfig, Normalizer(stats, modes), tokenizer=tokenizer, net=net, seed=config.seed)
        rows = [inner.convert_text(*text.encode([t])) for t in tasks]  # each instruction encoded alone, as vidman's stages do
        if rows:
            inner.load_text(torch.stack([e for e, _ in rows]), torch.stack([m for _, m in rows]))
        # what the policy was built with, so that config.json describes it without the stage-1 run
        config.history, config.interval, config.chunk = wcfg.window.history, wcfg.window.interval, wcfg.window.chunk
        config.cameras, config.wrist_cameras, config.instructions = list(cams), list(wrist), tasks
        self.run_record = run_record(
            "stage2", {"policy": to_dict(pcfg), "preset": cfg2.preset, "text": to_dict(text_cfg), "trainer": "lerobot-train"},
            [meta.root] if meta is not None and getattr(meta, "root", None) else [], init=config.world_model,
            val_episodes=[])  # lerobot-train trains on every episode it is given (--dataset.episodes)
        return inner

    def _latents(self, x: Tensor) -> Tensor:
        """LeRobot frames (B, T, 3, H, W) in [0, 1] -> VAE latents (B, T, C, h, w), as vidman's cache holds them."""
        b, t = x.shape[:2]
        u8 = torch.from_numpy(frames_uint8(x.flatten(0, 1)))  # (B*T, H, W, 3)
        with torch.no_grad():
            z = self.vae.encode(resize_frames(u8, self.inner.cfg.image_size).to(x.device))
        return z.unflatten(0, (b, t))

    def train_batch(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """vidman's stage-2 model batch from a LeRobot training batch (normalised by the preprocessor)."""
        cfg = self.inner.cfg
        w = cfg.world.window
        frames = {}
        for cam in (*w.cameras, *w.wrist_cameras):
            x = batch[camera_feature(cam)]
            frames[cam] = self._latents(x if x.ndim == 5 else x[:, None])  # (B, m, C, h, w)
        video = []
        for cam in w.cameras:
            z = frames[cam]
            video += [z, z.new_zeros(z.shape[0], w.future, *z.shape[2:])]  # the future slots: replaced by noise/zeros
        out = {"video": torch.cat(video, dim=1).transpose(1, 2)}  # (B, C, T, h, w)
        if cfg.state_dim:
            st = batch[STATE_KEY]
            out["state"] = st[:, -1] if st.ndim == 3 else st
        if w.wrist_cameras:
            wz = [frames[c] if cfg.wrist_history else frames[c][:, -1:] for c in w.wrist_cameras]
            out["wrist"] = torch.cat(wz, dim=1)  # (B, Nw [x m], C, h, w)
        tasks = self._tasks(batch, out["video"].shape[0])
        texts = [self.inner.instructions.get(t) for t in tasks]
        out["text"] = torch.stack([e for e, _ in texts]).to(out["video"].device)
        out["text_mask"] = torch.stack([m for _, m in texts]).to(out["video"].device)
        out["action"] = batch[ACTION_KEY]
        pad = batch.get(f"{ACTION_KEY}_is_pad")
        out["action_is_pad"] = pad if pad is not None else torch.zeros(out["action"].shape[:2], dtype=torch.bool,
                                                                      device=out["action"].device)
        return out

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """vidman's stage-2 loss (``VidManNet.forward``) on a LeRobot batch."""
        loss, metrics = self.net(self.train_batch(batch))
        return loss, {k: float(v) for k, v in metrics.items()}


class VidManBCPolicy(_VidmanPolicy):
    """vidman's image-BC baseline in LeRobot (inference only)."""

    config_class = VidManBCConfig
    name = "vidman_bc"


def export_lerobot(run: str | Path, out: str | Path, device: str = "cpu") -> Path:
    """A vidman stage-2 or BC run (or model directory) as a LeRobot policy directory: config.json,
    model.safetensors, the processors' files, and the run's run.json and model/ (a vidman run too)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    from vidman.models.policy import model_dir

    inner = load_policy(run, device=device)
    record = _read_record(model_dir(run).parent)
    md = inner.metadata
    size = md["image_size"]
    shape = lambda cam: (3, *(size[cam] if isinstance(size, dict) else size if isinstance(size, list) else (size, size)))  # noqa: E731
    features = {camera_feature(c): PolicyFeature(type=FeatureType.VISUAL, shape=tuple(int(v) for v in shape(c)))
                for c in inner.cameras}
    if md["state_dim"]:
        features[STATE_KEY] = PolicyFeature(type=FeatureType.STATE, shape=(int(md["state_dim"]),))
    action = {ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(int(md["action_dim"]),))}
    w = inner.window
    common = dict(device=device, input_features=features, output_features=action, push_to_hub=False,
                  instructions=sorted(inner.known_instructions), n_action_steps=inner.executed_steps)
    if inner.policy_type == "vidman":
        cfg = VidManConfig(**common, history=w.history, interval=w.interval, chunk=w.chunk, cameras=list(w.cameras),
                           wrist_cameras=list(w.wrist_cameras), variant=inner.cfg.variant,
                           future_input=inner.cfg.future_input, seed=inner.seed)
        policy = VidManPolicy(cfg, inner=inner)
    else:
        cfg = VidManBCConfig(**common, cameras=list(w.cameras))
        policy = VidManBCPolicy(cfg, inner=inner)
    policy.run_record = record
    stats = {k: {s: torch.as_tensor(v) for s, v in inner.normalizer.stats[k].items()} for k in inner.normalizer.stats}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = Path(out)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


__all__ = ["VidManPolicy", "VidManBCPolicy", "export_lerobot", "identity_view"]
