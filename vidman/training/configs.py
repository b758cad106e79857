"""Typed settings of the training entry points, each built once from a preset and overrides.

``Stage1Config.resolve(preset, **overrides)`` (likewise ``Stage2Config`` and ``VAETrainConfig``) is
the one place where "unset" is resolved: an override of None takes the preset's value
(``RunPreset``, for the fields in ``FROM_PRESET``) or else the field's default. The CLI, the
quickstart, ``vidman ablate`` and scripts all build their configs this way and hand the object to
``pretrain`` / ``finetune`` / ``train_vae_on_dataset``; those read the preset only for the model's
shape (STDiT size, image size, text encoder, head width, dropout).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

from vidman.config import WindowConfig
from vidman.errors import InvalidInput
from vidman.training.presets import run_preset


def _check_positive(cfg, names) -> None:
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InvalidInput(f"{name} must be a positive integer (or unset for the preset's), got {v!r}")


def check_shifts(cfg) -> None:
    """``shift_views`` / ``shift_pad``: non-negative integers with enough distinct shifts (``shift_offsets``)."""
    for name in ("shift_views", "shift_pad"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InvalidInput(f"{name} must be a non-negative integer, got {v!r}")
    if cfg.shift_views and not cfg.shift_pad:
        raise InvalidInput(f"shift_views={cfg.shift_views} needs shift_pad >= 1 (pixels a view may move)")
    try:
        cfg.shifts
    except ValueError as e:
        raise InvalidInput(f"shift_views / shift_pad: {e}") from None


class ShiftedViews:
    """A config with image augmentation by shifted views (``shift_views``, ``shift_pad`` fields)."""

    @property
    def shifts(self) -> list[tuple[int, int]]:
        """The (dy, dx) of view 0 (the frame itself, (0, 0)) and of each shifted view (``shift_offsets``)."""
        from vidman.data.frames import shift_offsets

        return shift_offsets(self.shift_views, self.shift_pad)


def augment_record(cfg) -> dict:
    """run.json's record of a run's image augmentation, the shifts themselves included (absent without
    it, as runs before it had none)."""
    if not cfg.shift_views:
        return {}
    shifts = [list(s) for s in cfg.shifts[1:]]
    return {"augment": {"shift_views": cfg.shift_views, "shift_pad": cfg.shift_pad, "shifts": shifts}}


def refuse_other_augment(run_dir, cfg) -> None:
    """Refuse a run directory made with other augmentation before any shifted view is encoded
    (``write_run_json`` would refuse it too, but only after that work)."""
    from vidman.runs import refuse_other_settings

    refuse_other_settings(run_dir, {"config": {"augment": augment_record(cfg).get("augment")}}, only=("config.augment",))


class _Resolvable:
    # a RunPreset name is the "preset" field of the configs that have one (the stages); the VAE and
    # BC configs have none
    FROM_PRESET: ClassVar[dict[str, str]] = {}  # field -> RunPreset attribute it defaults to

    @classmethod
    def resolve(cls, preset: str | None = None, **overrides):
        """The config of ``preset`` with ``overrides``; an override of None means "unset"."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"{cls.__name__} has no setting(s) {unknown}; known: {sorted(names)}")
        values = {}
        if "preset" in names:
            preset = preset or "tiny"
            p = run_preset(preset)
            values = {"preset": preset, **{k: getattr(p, attr) for k, attr in cls.FROM_PRESET.items()}}
        elif preset is not None:
            raise TypeError(f"{cls.__name__} takes no preset, got {preset!r}")
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


@dataclass
class VAETrainConfig(_Resolvable):
    """The small frame VAE trained on a dataset (``train_vae_on_dataset``). The defaults are the
    quickstart's: every entry point (``vidman train-vae``, the quickstart, ``train_vae``) shares them."""

    image_size: int = 64  # frames are resized to this square size (the tiny preset's)
    steps: int = 2000  # held-out PSNR on the quickstart's 64 px frames: 26.4 dB after 800, 29.2 after 2000, 30.8 after 4000
    batch_size: int = 16  # small: the VAE's full-resolution convolutions dominate its cost
    lr: float = 2e-3  # AdamW peak LR (50-step warm-up, cosine to a tenth)
    seed: int = 0  # frame subsample, initialisation and batches
    latent_channels: int = 4  # more keep the same 8x8 latent grid (16 for 900 steps gave no clear PSNR gain)
    block_out_channels: tuple[int, ...] | None = None  # encoder widths; their count sets the downsampling (None: 8,16,32,64)
    cameras: tuple[str, ...] | None = None  # cameras whose frames to train on (None: every camera)
    max_frames: int = 20000  # frames sampled from the dataset at most, over all cameras

    def __post_init__(self) -> None:
        _check_positive(self, ("image_size", "steps", "batch_size", "latent_channels", "max_frames"))
        if not self.lr > 0:
            raise InvalidInput(f"VAETrainConfig.lr must be > 0, got {self.lr!r}")
        if self.block_out_channels is not None:
            self.block_out_channels = tuple(self.block_out_channels)
        if self.cameras is not None:
            self.cameras = tuple(self.cameras)


BACKBONES = ("stdit", "gpt")  # stage 1's world model: STDiT video diffusion, or the VidMan-GPT baseline


@dataclass
class Stage1Config(ShiftedViews, _Resolvable):
    """Stage 1, video diffusion pretraining (``pretrain``)."""

    FROM_PRESET: ClassVar[dict[str, str]] = {
        "steps": "stage1_steps", "batch_size": "batch_size", "lr": "stage1_lr", "grad_accum": "grad_accum",
        "ema_decay": "ema_decay", "prediction_type": "prediction_type", "residual": "residual",
        "token_grid": "token_grid"}

    preset: str  # RunPreset name: model size, image size, text encoder, and the defaults below
    steps: int  # optimizer steps
    batch_size: int  # global batch of one optimizer step, split over the processes
    lr: float  # AdamW peak LR (constant: the paper's stage 1 has no schedule)
    grad_accum: int  # micro-batches per step: reach a global batch on fewer GPUs
    ema_decay: float  # EMA horizon ~1/(1-decay) steps: short CPU runs need a short one
    prediction_type: str  # what the STDiT predicts (WorldModelConfig.prediction_type)
    residual: bool  # diffuse each future frame's change from the last history frame (WorldModelConfig.residual)
    token_grid: int  # spatial tokens per side of each frame (the STDiT patch is latent side // it; 0: the STDiT preset's patch)
    seed: int = 0  # data order, noise, dropout and initialisation
    window: WindowConfig = field(default_factory=WindowConfig)  # m, n, s, chunk and the video cameras
    loss_frames: str = "future"  # "future": loss on the future frames only; "all": history frames too
    text_encoder_path: str | None = None  # a local path / hub id of the preset's text encoder (None: its default)
    val_every: int = 5  # hold out every k-th episode of each task (0: none)
    ckpt_every: int = 500  # steps between checkpoints
    latent_dtype: str = "float32"  # the latent cache on disk ("float16" halves it)
    shift_views: int = 0  # image augmentation: this many shifted copies of every frame, encoded once into the cache
    shift_pad: int = 4  # the most pixels a shifted view moves each way, at the preset's image size
    compile: bool = False  # train under torch.compile
    fsdp: bool = False  # multi-process runs: shard weights, gradients, optimizer state and EMA (TrainConfig.fsdp)
    backbone: str = "stdit"  # "stdit": video diffusion (VidMan); "gpt": next-frame prediction (VidMan-GPT, models/gpt.py)

    def __post_init__(self) -> None:
        _check_positive(self, ("steps", "batch_size", "grad_accum", "ckpt_every"))
        check_shifts(self)
        if self.backbone not in BACKBONES:
            raise InvalidInput(f"Stage1Config.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.token_grid != 0:  # 0: the STDiT preset's own patch
            _check_positive(self, ("token_grid",))
        if not isinstance(self.window, WindowConfig):
            raise InvalidInput(f"Stage1Config.window must be a WindowConfig, got {self.window!r}")


WINDOW_FIELDS = ("history", "future", "interval", "chunk", "cameras", "wrist_cameras")
STAGE1_WINDOW = ("history", "future", "interval", "cameras")  # fixed by the stage-1 backbone


@dataclass
class Stage2Config(ShiftedViews, _Resolvable):
    """Stage 2, action fine-tuning (``finetune``), from a stage-1 run or from scratch.

    The window is given field by field: each unset one is stage 1's (from a stage-1 run) or
    ``WindowConfig``'s default (from scratch), so ``--chunk 5`` alone keeps stage 1's m, n, s and
    cameras whatever they were (``window_on``)."""

    FROM_PRESET: ClassVar[dict[str, str]] = {
        "steps": "stage2_steps", "batch_size": "batch_size", "lr": "stage2_lr", "schedule": "stage2_schedule",
        "warmup_steps": "warmup_steps", "gate_init": "gate_init", "grad_accum": "grad_accum", "ema_decay": "ema_decay"}

    preset: str  # RunPreset name: model size, image size, text encoder, head width, dropout, the defaults below
    steps: int  # optimizer steps
    batch_size: int  # global batch of one optimizer step, split over the processes
    lr: float  # AdamW peak LR
    schedule: str  # LR after warm-up: "constant", "inverse_sqrt" (the paper's) or "cosine"
    warmup_steps: int  # linear warm-up, capped at a tenth of the run (``warmup``)
    gate_init: float  # adapter tanh-gate init: 6 = open (released code), 0 = Flamingo's closed gate
    grad_accum: int  # micro-batches per step
    ema_decay: float  # EMA horizon ~1/(1-decay) steps
    seed: int = 0  # data order, noise, dropout and initialisation
    history: int | None = None  # m; with a stage-1 run it must be stage 1's
    future: int | None = None  # n; likewise
    interval: int | None = None  # s; likewise
    chunk: int | None = None  # h, the action chunk: free in stage 2
    cameras: tuple[str, ...] | None = None  # the video cameras; with a stage-1 run they must be stage 1's
    wrist_cameras: tuple[str, ...] | None = None  # extra stage-2-only cameras
    variant: str = "adapter"  # "adapter" (VidMan), "no_adapter" (action tokens before the blocks) or "cotrain"
    future_input: str = "noise"  # the future latents the backbone sees: "noise" (the paper's), "zeros" or "clean"
    freeze_backbone: bool = False  # train only the adapters and the action head
    head_prediction: str = "sample"  # what the diffusion action head predicts: "sample" or "epsilon"
    head_state: bool = True  # proprioception also as a token of the action head (released code)
    wrist_history: bool = False  # wrist-camera tokens of the m history frames too, not only the current one
    token_grid: int | None = None  # spatial tokens per side (None: stage 1's, or the preset's from scratch)
    wrist_token_grid: int | None = None  # wrist-camera tokens per side (None: the backbone's token grid)
    text_encoder_path: str | None = None  # as for stage 1 (from scratch only: a stage-1 run brings its encoder)
    val_every: int = 5  # hold out every k-th episode of each task (0: none)
    ckpt_every: int = 500  # steps between checkpoints
    keep_checkpoints: int = 2  # checkpoints kept (more for learning curves)
    latent_dtype: str = "float32"  # the latent cache on disk ("float16" halves it)
    shift_views: int = 0  # image augmentation: this many shifted copies of every frame, encoded once into the cache
    shift_pad: int = 4  # the most pixels a shifted view moves each way, at the model's image size (stage 1's with --init)
    compile: bool = False  # train under torch.compile
    fsdp: bool = False  # multi-process runs: shard weights, gradients, optimizer state and EMA (TrainConfig.fsdp)

    def __post_init__(self) -> None:
        _check_positive(self, ("steps", "batch_size", "grad_accum", "ckpt_every", "keep_checkpoints"))
        check_shifts(self)
        for name in ("token_grid", "wrist_token_grid"):
            if getattr(self, name) is not None:
                _check_positive(self, (name,))
        for name in ("cameras", "wrist_cameras"):
            if getattr(self, name) is not None:
                setattr(self, name, tuple(getattr(self, name)))

    @property
    def warmup(self) -> int:
        """Warm-up steps of this run: the preset's, at most a tenth of the run (at least one step)."""
        return min(self.warmup_steps, max(self.steps // 10, 1))

    def window_on(self, base: WindowConfig, from_stage1: bool) -> WindowConfig:
        """``base`` (stage 1's window, or the default one) with the fields this config sets; from a
        stage-1 run, m, n, s and the cameras must be stage 1's."""
        given = {k: getattr(self, k) for k in WINDOW_FIELDS if getattr(self, k) is not None}
        if from_stage1:
            differ = {k: (given[k], getattr(base, k)) for k in STAGE1_WINDOW if k in given and given[k] != getattr(base, k)}
            if differ:
                raise InvalidInput("the stage-2 window must keep stage 1's m, n, s and cameras; "
                                 + ", ".join(f"{k}={v!r} here, {b!r} in stage 1" for k, (v, b) in differ.items())
                                 + f" (stage 1: {base})")
        return dataclasses.replace(base, **given)


def _bc_default_window() -> WindowConfig:
    return WindowConfig(wrist_cameras=("gripperPOV",))


@dataclass
class BCTrainConfig(ShiftedViews, _Resolvable):
    """The image behaviour-cloning baseline (``training.bc.train_bc``), for a number of steps or a
    wall-clock budget. It has no RunPreset: ``model`` names a ``models.bc.BC_PRESETS`` network."""

    window: WindowConfig = field(default_factory=_bc_default_window)  # VidMan's: BC sees the m history frames of every camera
    model: str = "small"  # BC_PRESETS name: the CNN's widths
    image_size: int = 64  # frames are resized to this square size
    steps: int | None = None  # optimizer steps; give exactly one of steps and seconds
    seconds: float | None = None  # a wall-clock budget instead: steps = seconds / (a 20-step probe's time per step)
    batch_size: int = 32  # frames per step
    lr: float = 3e-4  # AdamW peak LR (20 warm-up steps, then constant)
    seed: int = 0  # data order, augmentation and initialisation
    text_encoder: str = "minilm"  # instruction encoder, pooled to one vector
    text_encoder_path: str | None = None  # a local path / hub id of that encoder (None: its default)
    val_every: int = 5  # hold out every k-th episode of each task, as VidMan's stage 2 does
    ckpt_every: int = 500  # steps between checkpoints
    keep_checkpoints: int = 2  # checkpoints kept (more for learning curves)
    shift_views: int = 0  # image augmentation: the shifted views VidMan's stage 2 takes (Stage2Config.shift_views)
    shift_pad: int = 4  # the most pixels a shifted view moves each way

    def __post_init__(self) -> None:
        check_shifts(self)
        if (self.steps is None) == (self.seconds is None):
            raise InvalidInput(f"BCTrainConfig needs one budget, --steps N or --seconds S (`vidman train-bc`, or its "
                               f"--config): give exactly one of steps ({self.steps}) or seconds ({self.seconds})")
        if self.steps is not None:
            _check_positive(self, ("steps",))
        if self.seconds is not None and not self.seconds > 0:
            raise InvalidInput(f"BCTrainConfig.seconds must be > 0, got {self.seconds!r}")
        _check_positive(self, ("image_size", "batch_size", "ckpt_every", "keep_checkpoints"))
