"""LeRobot configurations of vidman's policies: ``vidman`` (stage 2, trainable by lerobot-train) and
``vidman_bc`` (vidman's image-BC baseline, exported from a vidman run; inference only).

A LeRobot policy directory of either type holds LeRobot's files (config.json, model.safetensors,
policy_preprocessor*/policy_postprocessor*) and vidman's run.json and model/ (the same policy as a vidman model
directory), so it is a vidman run directory too: ``vidman eval`` and ``vidman serve`` read it
(docs/guide/lerobot.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

# A LeRobot policy directory of vidman's is also a vidman run directory: run.json and model/ beside LeRobot's files
VIDMAN_SUBDIR = "model"
IMAGE_PREFIX = "observation.images."  # a camera <name> is the feature observation.images.<name> (or a key itself)


def camera_feature(camera: str) -> str:
    """A camera's LeRobot feature: observation.images.<camera>, or the camera name itself where it is
    a feature key already (a dataset's observation.image: vidman's camera names are free)."""
    return camera if camera.startswith("observation.") else IMAGE_PREFIX + camera


def stage1_meta(path: str) -> dict:
    """config.json of a vidman stage-1 run (or its model/ directory), read with vidman's checks."""
    from vidman.errors import InvalidInput, MissingInput
    from vidman.models.world_model import world_model_meta

    try:
        return world_model_meta(path)[1]
    except (InvalidInput, MissingInput) as e:
        raise type(e)(f"--policy.world_model={path}: {e}") from None


def _wrist_like(name: str) -> bool:
    return any(w in name.lower() for w in ("wrist", "gripper", "hand"))


@dataclass
class _VidmanBase(PreTrainedConfig):
    """What both types share: the receding horizon and the cameras read from the observation."""

    # actions executed per predicted chunk in closed loop; None keeps the trained policy's (the frame interval s)
    n_action_steps: int | None = None
    # video cameras (observation.images.<name>); empty: the stage-1 run's, or from scratch every image
    # feature whose name does not say wrist/gripper/hand
    cameras: list[str] = field(default_factory=list)
    # stage-2-only cameras (the paper's wrist camera); empty: from scratch, the image features named wrist/gripper/hand
    wrist_cameras: list[str] = field(default_factory=list)
    # the training tasks' instructions, filled from the dataset (their embeddings are saved with the policy)
    instructions: list[str] = field(default_factory=list)

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError(f"{type(self).__name__}: the policy needs at least one observation.images.* input; "
                             f"got inputs {sorted(self.input_features or {})}")
        if self.action_feature is None:
            raise ValueError(f"{type(self).__name__}: the policy needs an 'action' output feature")

    @property
    def reward_delta_indices(self) -> None:
        return None

    def camera_roles(self, stage1_cameras: tuple[str, ...] = (), stage1_wrist: tuple[str, ...] = ()) -> tuple[list[str], list[str]]:
        """(video cameras, wrist cameras) by name, each checked against the input features."""
        names = [k.removeprefix(IMAGE_PREFIX) for k in self.image_features]
        cams = list(self.cameras) or list(stage1_cameras) or [n for n in names if not _wrist_like(n)] or names[:1]
        wrist = list(self.wrist_cameras) or list(stage1_wrist) or [n for n in names if _wrist_like(n) and n not in cams]
        missing = [c for c in (*cams, *wrist) if c not in names]
        if missing:
            raise ValueError(f"camera(s) {missing} are not among the image features "
                             f"{sorted(self.image_features)}; set --policy.cameras / --policy.wrist_cameras, "
                             "or map the dataset's keys with --rename_map")
        return cams, wrist


@PreTrainedConfig.register_subclass("vidman")
@dataclass
class VidManConfig(_VidmanBase):
    """VidMan stage 2 (the dynamics-modulated action stage) as a LeRobot policy.

    ``lerobot-train --policy.type=vidman --policy.world_model=STAGE1_RUN`` fine-tunes stage 2 on a
    vidman stage-1 run's backbone, VAE and text encoder; ``--policy.vae=VAE_DIR`` instead trains stage
    2 from scratch (no video pretraining) on that VAE. The window's history frames come from
    LeRobot's dataset through ``observation_delta_indices`` (m frames, s steps apart).
    """

    world_model: str | None = None  # a vidman stage-1 run directory (or its model/)
    vae: str | None = None  # from scratch: a vidman VAE directory (`vidman train-vae`) or an sd-vae directory
    preset: str = "tiny"  # vidman's RunPreset: model sizes and the defaults below
    history: int | None = None  # m (from scratch; a stage-1 run fixes it)
    interval: int | None = None  # s, environment steps between frames (likewise)
    chunk: int | None = None  # h, the action chunk (free in stage 2)
    variant: str = "adapter"  # "adapter" (VidMan) or "no_adapter"
    future_input: str = "noise"  # "noise" (the paper's) or "zeros"
    freeze_backbone: bool = False
    head_prediction: str = "sample"
    gate_init: float | None = None  # adapter tanh-gate init; None: the preset's
    text_encoder_path: str | None = None  # from scratch: the text encoder's local directory (MiniLM by default)
    seed: int = 0  # initialisation of the stage-2 network and the policy's sampling noise

    optimizer_lr: float | None = None  # None: the preset's stage-2 LR
    optimizer_weight_decay: float = 0.1  # vidman's TrainConfig (the paper's)
    optimizer_grad_clip_norm: float = 1.0  # vidman's TrainConfig

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # frames go to the VAE as they are, in [0, 1]
            "STATE": NormalizationMode.MEAN_STD,  # vidman's stage-2 normalisation (training/stages.py)
            "ACTION": NormalizationMode.MIN_MAX,  # the diffusion head works in [-1, 1]
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.variant not in ("adapter", "no_adapter"):
            raise ValueError(f"--policy.variant={self.variant!r}: the plugin trains 'adapter' or 'no_adapter' "
                             "('cotrain' needs future frames: train it with `vidman finetune`)")
        if self.future_input not in ("noise", "zeros"):
            raise ValueError(f"--policy.future_input={self.future_input!r}: 'noise' or 'zeros' "
                             "('clean' is an offline-only ablation of `vidman finetune`)")

    def _window(self) -> tuple[int, int, int]:
        """(m, s, h): the fields set here, else the stage-1 run's, else vidman's WindowConfig defaults.
        Building the policy writes the resolved values into ``history``, ``interval`` and ``chunk``."""
        from vidman.config import WindowConfig

        if self.history and self.interval and self.chunk:
            return self.history, self.interval, self.chunk
        if self.world_model:
            w = stage1_meta(self.world_model)["world"]["window"]
            m, s, h = w["history"], w["interval"], w["chunk"]
        else:
            d = WindowConfig()
            m, s, h = d.history, d.interval, d.chunk
        m = self.history or m
        s = self.interval or s
        return m, s, self.chunk or h

    @property
    def observation_delta_indices(self) -> list[int]:
        m, s, _ = self._window()
        return [-(m - 1 - j) * s for j in range(m)]  # the m history frames, oldest first, s steps apart

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self._window()[2]))

    def get_optimizer_preset(self) -> AdamWConfig:
        from vidman.training.presets import run_preset

        lr = self.optimizer_lr if self.optimizer_lr is not None else run_preset(self.preset).stage2_lr
        return AdamWConfig(lr=lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)


@PreTrainedConfig.register_subclass("vidman_bc")
@dataclass
class VidManBCConfig(_VidmanBase):
    """vidman's image-BC baseline (``vidman train-bc``), exported with ``vidman export-lerobot``:
    inference only (lerobot-eval, lerobot-rollout, lerobot-policy-server)."""

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,  # vidman's BC normalisation (training/bc.py)
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    @property
    def observation_delta_indices(self) -> None:
        return None  # inference only: the policy keeps its own history of frames

    @property
    def action_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        raise ValueError("vidman_bc is inference only here: train vidman's BC baseline with `vidman train-bc`, "
                         "then `vidman export-lerobot RUN --out DIR`")
