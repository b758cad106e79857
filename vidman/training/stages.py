"""The two VidMan training stages as functions the CLI calls: ``pretrain`` and ``finetune``.

Both encode their datasets once (VAE latents + text embeddings, cached), build the model from a
preset, run the shared trainer, and export the EMA weights as a self-describing ``RUN_DIR/model``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from vidman.config import WindowConfig, to_dict
from vidman.data.latents import encode_datasets, split_episodes
from vidman.data.normalize import Normalizer, action_stats, per_dataset_stats
from vidman.data.spec import DataSpec
from vidman.data.windows import CotrainSource, WindowSource
from vidman.errors import InvalidInput
from vidman.io import save_json
from vidman.models.stdit import stdit_config
from vidman.models.world_model import (WorldModelConfig, build_world_model, history_anchor, load_world_model,
                                       save_world_model)
from vidman.training.configs import Stage1Config, Stage2Config, augment_record, refuse_other_augment
from vidman.training.presets import run_preset
from vidman.runs import ema_weights, run_record, write_run
from vidman.training.trainer import (TrainConfig, is_main_process, main_process_first, train, train_conflicts,
                                     wait_for_everyone)

NORMALIZATION = {"action": "min_max", "observation.state": "mean_std"}  # head diffuses in [-1, 1]


def write_run_json(out: Path, stage: str, config: dict, data, init=None, **extra) -> None:
    """RUN_DIR/run.json (``vidman.runs.run_record``); refused, naming each differing field, over a run made
    with other settings (a longer ``--steps`` that keeps the past continues it)."""
    write_run(out, run_record(stage, config, data, init, **extra), main=is_main_process(), train_conflicts=train_conflicts)


def _text_encoder(name: str, path: str | None):
    from vidman.models.text import TextConfig, TextEncoder

    cfg = TextConfig(encoder=name, path=path) if path else TextConfig(encoder=name)
    return TextEncoder(cfg), cfg


def _patch_for(preset, h: int, w: int, token_grid: int | None = None) -> tuple[int, int, int]:
    """STDiT patch that gives the token grid (``token_grid``, else the preset's) on an h x w latent:
    the compute of a preset stays the same whatever the VAE's downsampling (8x latents at 64 px:
    patch 2; 4x: patch 4)."""
    from vidman.models.stdit import PRESETS as STDIT_PRESETS

    g = preset.token_grid if token_grid is None else token_grid
    if not g:
        return STDIT_PRESETS[preset.stdit].patch_size
    return _grid_patch(h, w, g, f"--token-grid {g} (or RunPreset.token_grid)")


def _grid_patch(h: int, w: int, g: int, setting: str) -> tuple[int, int, int]:
    """The (1, ph, pw) patch that cuts h x w latents into g x g tokens; refused, naming ``setting``,
    when g does not divide both sides."""
    if h % g or w % g:
        raise InvalidInput(f"{setting}: the {h}x{w} latents do not divide into a {g}x{g} token grid; use a "
                         f"grid that divides {h} and {w}, or a VAE whose latent side is a multiple of {g}")
    return (1, h // g, w // g)


def _mixture_fields(weights, camera_maps, latent_dtype: str = "float32") -> dict:
    """run.json fields of a mixture and of a float16 latent cache (evaluation re-reads the camera maps
    and the dtype), absent for plain runs."""
    return {**({"weights": weights} if weights else {}), **({"camera_maps": camera_maps} if camera_maps else {}),
            **({"latent_dtype": latent_dtype} if latent_dtype != "float32" else {})}


def _world_config(window: WindowConfig, preset, tokenizer, text, loss_frames: str,
                  prediction_type: str = "epsilon", token_grid: int | None = None, backbone: str = "stdit") -> WorldModelConfig:
    with torch.inference_mode():
        lat = tokenizer.encode(torch.zeros(1, 3, preset.image_size, preset.image_size))  # (1, C, h, w)
    emb, _ = text.encode(["probe"])
    return world_config_for(window, preset, tuple(lat.shape[1:]), tuple(emb.shape[1:]), loss_frames, prediction_type,
                            token_grid, backbone)


def world_config_for(window: WindowConfig, preset, latent: tuple[int, int, int], text: tuple[int, int],
                     loss_frames: str = "future", prediction_type: str = "epsilon",
                     token_grid: int | None = None, backbone: str = "stdit") -> WorldModelConfig:
    """The world model a preset (RunPreset) builds over (C, h, w) latents and (L, D) caption embeddings,
    with ``token_grid`` spatial tokens per side (None: the preset's); ``backbone`` "gpt": VidMan-GPT of the
    same shape and parameter count (models/gpt.py)."""
    c, h, w = latent
    overrides = {"patch_size": _patch_for(preset, h, w, token_grid), "dropout": preset.dropout, **preset.stdit_overrides}
    stdit = stdit_config(preset.stdit, in_channels=c, input_size=(len(window.cameras) * window.num_frames, h, w),
                         caption_channels=text[1], model_max_length=text[0], **overrides)
    gpt = None
    if backbone == "gpt":
        from vidman.models.gpt import gpt_config_for

        gpt = gpt_config_for(stdit)
    return WorldModelConfig(stdit=stdit, window=window, loss_frames=loss_frames, prediction_type=prediction_type, gpt=gpt)


def _ema_into(model: torch.nn.Module, run_dir: Path) -> None:
    """The EMA weights of the run's newest checkpoint into ``model``, which holds what was trained."""
    unexpected = model.load_state_dict(ema_weights(run_dir), strict=False).unexpected_keys
    if unexpected:
        raise ValueError(f"{run_dir}: its checkpoint holds weights this model does not have: {unexpected[:5]}")


# -- stage 1 -------------------------------------------------------------------------------------

def pretrain(data: DataSpec | list[str], out: str | Path, cfg: Stage1Config, *, vae: str, progress: bool = True) -> Path:
    """Stage 1: video diffusion pretraining (``cfg``: ``Stage1Config.resolve(preset, ...)``) on the frames
    of ``data`` through the VAE ``vae``. Writes RUN_DIR/model (EMA weights + VAE + config).

    ``data``: a ``DataSpec`` (or local roots): its per-dataset sampling weights (``WindowSource``; none:
    frames uniformly across the datasets) and camera roles (``encode_datasets``) come with it."""
    from vidman.models.vae import FrameTokenizer

    spec = DataSpec.of(data)
    data, weights, camera_maps = spec.roots, spec.weights, spec.camera_maps
    out = Path(out)
    p = run_preset(cfg.preset)
    window = cfg.window
    tokenizer = FrameTokenizer.from_pretrained(vae)
    text, text_cfg = _text_encoder(p.text_encoder, cfg.text_encoder_path)
    refuse_other_augment(out, cfg)
    with main_process_first():  # the main process fills the latent cache, the others read it
        encoded = encode_datasets(data, window.cameras, tokenizer, text, p.image_size, with_actions=False,
                                  camera_maps=camera_maps, latent_dtype=cfg.latent_dtype, shifts=cfg.shifts)
    train_eps, val_eps = split_episodes(encoded, cfg.val_every)
    wcfg = _world_config(window, p, tokenizer, text, cfg.loss_frames, cfg.prediction_type, cfg.token_grid, cfg.backbone)
    source = WindowSource(encoded, window, frames=encoded.frames_of(train_eps), with_actions=False, weights=weights,
                          views=1 + cfg.shift_views)  # a sample's view shifts all its frames, history and future alike
    if cfg.residual:
        wcfg = dataclasses.replace(wcfg, residual=True, residual_scale=_residual_scale(wcfg, source, cfg.seed))
    tcfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed, ckpt_every=cfg.ckpt_every,
                       grad_accum=cfg.grad_accum, compile=cfg.compile, fsdp=cfg.fsdp, ema_decay=cfg.ema_decay,
                       progress=progress)
    write_run_json(out, "stage1", {"world": to_dict(wcfg), "train": to_dict(tcfg), "preset": cfg.preset,
                                   "text": to_dict(text_cfg), "image_size": p.image_size, **augment_record(cfg)}, data,
                   vae=str(Path(vae).resolve()), val_episodes=val_eps.tolist(),
                   **_mixture_fields(weights, camera_maps, cfg.latent_dtype))
    torch.manual_seed(cfg.seed)
    model = build_world_model(wcfg)
    result = train(model, source, tcfg, out, desc="stage 1: video pretraining")
    _ema_into(model, out)
    if is_main_process():
        save_world_model(model, out / "model", tokenizer, text_cfg, p.image_size)
        save_json(out / "train_result.json", result)
    wait_for_everyone()  # the export is complete before any process returns it
    return out


def _residual_scale(wcfg: WorldModelConfig, source, seed: int, windows: int = 512) -> float:
    """1 / std of the future frames' change from the last history frame over up to ``windows`` training windows."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(source), size=min(windows, len(source)), replace=False)
    batch = source.batch(np.sort(idx))
    fut = ~wcfg.history_mask()
    res = (batch["video"] - history_anchor(batch["video"], wcfg.window))[:, :, fut]
    keep = ~batch["video_is_pad"][:, fut]  # (B, T_future): padded frames repeat the episode's last frame
    std = res.permute(0, 2, 1, 3, 4)[keep].std().item() if keep.any() else 0.0
    if not std > 0:
        raise InvalidInput("residual diffusion: the training windows' future frames never differ from the last history "
                         "frame (static video?); train without --residual")
    return 1.0 / std


# -- stage 2 -------------------------------------------------------------------------------------

def _input_image_size(sizes: dict[str, tuple[int, int]], cameras) -> int | list | dict:
    """Frame size robots should send (the training data's, resized by ``resize_frames`` like training):
    an int for square frames, [H, W], or {camera: int | [H, W]} when the cameras differ."""
    as_size = lambda hw: hw[0] if hw[0] == hw[1] else [hw[0], hw[1]]  # noqa: E731
    per = {c: as_size(sizes[c]) for c in cameras}
    return next(iter(per.values())) if len({str(v) for v in per.values()}) == 1 else per


def stage2_policy_config(p, cfg: Stage2Config, wcfg: WorldModelConfig, state_dim: int, action_dim: int,
                         image_size: int):
    """The stage-2 PolicyConfig on a world model: the preset ``p`` (RunPreset) gives the model's sizes
    (head width, dropout), the resolved ``cfg`` the rest (gate init, head target and proprioception
    token, variant, future input, frozen backbone, wrist history); no default is looked up here."""
    from vidman.models.action_head import ActionHeadConfig
    from vidman.models.adapter import AdapterConfig
    from vidman.models.vidman import PolicyConfig

    s = wcfg.stdit
    return PolicyConfig(
        world=wcfg, state_dim=state_dim, action_dim=action_dim, image_size=image_size,
        head=ActionHeadConfig(action_dim=action_dim, chunk=wcfg.window.chunk, cond_dim=s.hidden_size,
                              hidden=p.head_hidden, prediction_type=cfg.head_prediction, dropout=p.dropout,
                              state_dim=state_dim if cfg.head_state else 0),
        adapter=AdapterConfig(hidden_size=s.hidden_size, num_heads=s.num_heads, dropout=p.dropout, gate_init=cfg.gate_init),
        variant=cfg.variant, future_input=cfg.future_input, freeze_backbone=cfg.freeze_backbone,
        wrist_history=cfg.wrist_history, wrist_patch=_wrist_patch(cfg.wrist_token_grid, s))


def _wrist_patch(grid: int | None, stdit) -> int:
    """The wrist tokenizer's patch for ``grid`` wrist tokens per side (None: 0, the backbone's patch)."""
    if grid is None:
        return 0
    return _grid_patch(*stdit.input_size[1:], grid, f"--wrist-token-grid {grid}")[1]


def _check_token_grid(token_grid: int | None, stdit, init) -> None:
    """A stage-2 run on a stage-1 backbone keeps its token grid (its patch embedding's shape)."""
    have = stdit.input_size[1] // stdit.patch_size[1]
    if token_grid is not None and token_grid != have:
        raise InvalidInput(f"--token-grid {token_grid}: the stage-1 run {init} was trained with {have}x{have} tokens "
                         f"per frame (patch {tuple(stdit.patch_size)} on {stdit.input_size[1]}x{stdit.input_size[2]} "
                         "latents); stage 2 keeps stage 1's grid, so leave --token-grid unset")


def stage2_parts(cfg: Stage2Config, *, init: str | Path | None = None, vae: str | None = None):
    """What a stage-2 network is built on, from a stage-1 run (``init``) or from scratch (``vae``):
    (the world-model config with the stage-2 window and dropout, the stage-1 VideoWorldModel or None,
    the FrameTokenizer, the TextEncoder, its TextConfig, the model's image size). ``finetune`` and
    the LeRobot plugin (lerobot_policy_vidman) build stage 2 from these."""
    from vidman.models.text import TextEncoder
    from vidman.models.vae import FrameTokenizer

    p = run_preset(cfg.preset)
    if init:
        world, tokenizer, text_cfg, image_size = load_world_model(init)
        window = cfg.window_on(world.cfg.window, from_stage1=True)
        _check_token_grid(cfg.token_grid, world.cfg.stdit, init)
        # stage 2 trains with the preset's dropout, whatever stage 1 used
        wcfg = dataclasses.replace(world.cfg, window=window, stdit=dataclasses.replace(world.cfg.stdit, dropout=p.dropout))
        return wcfg, world, tokenizer, TextEncoder(text_cfg), text_cfg, image_size
    if not vae:
        raise InvalidInput("finetune without --init (no video pretraining) needs --vae")
    tokenizer = FrameTokenizer.from_pretrained(vae)
    text, text_cfg = _text_encoder(p.text_encoder, cfg.text_encoder_path)
    window = cfg.window_on(WindowConfig(), from_stage1=False)
    wcfg = _world_config(window, p, tokenizer, text, "future", token_grid=cfg.token_grid)
    return wcfg, None, tokenizer, text, text_cfg, p.image_size


def _cotrain_spec(cotrain, cfg: Stage2Config) -> DataSpec | None:
    """The co-training videos as a DataSpec, refused unless the variant's video loss reads them."""
    videos = DataSpec.of(cotrain) if cotrain else None
    if videos is not None and cfg.variant != "cotrain":
        raise InvalidInput(f"cotrain data {videos.roots} is read by the video loss of variant 'cotrain' alone, "
                           f"not by {cfg.variant!r}: pass --variant cotrain, or leave out --cotrain-data")
    return videos


def _cotrain_fields(videos: DataSpec) -> dict:
    """run.json's record of the co-training videos (a resumed run with others is refused)."""
    return {"cotrain_data": [str(Path(r).resolve()) for r in videos.roots],
            **({"cotrain_weights": videos.weights} if videos.weights else {})}


def _video_source(videos: DataSpec, window: WindowConfig, tokenizer, text, image_size: int, cfg: Stage2Config,
                  fps: float):
    """The co-training videos' windows (stage 1's window: the video cameras, no wrist cameras), every
    episode of them, with the run's shifted views; at the demos' ``fps``, since the interval counts frames."""
    with main_process_first():
        enc = encode_datasets(videos.roots, window.cameras, tokenizer, text, image_size, with_actions=False,
                              camera_maps=videos.camera_maps, latent_dtype=cfg.latent_dtype, shifts=cfg.shifts)
    if enc.fps != fps:
        raise InvalidInput(f"cotrain data {videos.roots[0]}: fps {enc.fps:g} differs from the demos' {fps:g}; the frame "
                           "interval counts frames, so co-training videos need the demos' frame rate")
    return WindowSource(enc, dataclasses.replace(window, wrist_cameras=()), with_actions=False, weights=videos.weights,
                        views=1 + cfg.shift_views)


def finetune(data: DataSpec | list[str], out: str | Path, cfg: Stage2Config, *, init: str | Path | None = None,
             vae: str | None = None, progress: bool = True, cotrain: DataSpec | list[str] | None = None) -> Path:
    """Stage 2: action fine-tuning (``cfg``: ``Stage2Config.resolve(preset, ...)``) from a stage-1 run
    (``init``) or from scratch (``vae`` given).

    ``data``: a ``DataSpec`` (or local roots). With per-dataset sampling weights (``WindowSource``;
    none: frames uniformly) each dataset is normalised with its own statistics, under its gripper
    convention (``per_dataset_stats``); camera roles map each dataset's cameras (``encode_datasets``).
    ``cotrain`` (``cfg.variant == "cotrain"`` only): action-free video datasets (or video indexes) whose
    windows join every batch for the video loss alone (``CotrainSource``)."""
    from vidman.models.vidman import VidManNet, VidManPolicy, VidManPolicyConfig

    spec, videos = DataSpec.of(data), _cotrain_spec(cotrain, cfg)
    data, weights, camera_maps, grippers = spec.roots, spec.weights, spec.camera_maps, spec.grippers
    out = Path(out)
    p = run_preset(cfg.preset)
    wcfg, world, tokenizer, text, text_cfg, image_size = stage2_parts(cfg, init=init, vae=vae)
    window = wcfg.window
    refuse_other_augment(out, cfg)
    with main_process_first():  # the main process fills the latent cache, the others read it
        encoded = encode_datasets(data, (*window.cameras, *window.wrist_cameras), tokenizer, text, image_size,
                                  camera_maps=camera_maps, latent_dtype=cfg.latent_dtype,
                                  shifts=cfg.shifts)
    train_eps, val_eps = split_episodes(encoded, cfg.val_every)
    train_frames = encoded.frames_of(train_eps)
    modes = {k: v for k, v in NORMALIZATION.items() if k != "observation.state" or encoded.has_state}  # no state: actions only
    if weights and len(data) > 1:  # a weighted mixture: each dataset normalised with its own statistics
        stats = per_dataset_stats(encoded, train_frames, grippers)
        modes = {k: modes[k.split("@")[0]] for k in stats}
    else:
        stats = action_stats(encoded, train_frames)
    normalizer = Normalizer(stats, modes)
    pcfg = stage2_policy_config(p, cfg, wcfg, encoded.state.shape[1], encoded.action.shape[1], image_size)
    tcfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, schedule=cfg.schedule, warmup_steps=cfg.warmup,
                       seed=cfg.seed, ckpt_every=cfg.ckpt_every, grad_accum=cfg.grad_accum, compile=cfg.compile, fsdp=cfg.fsdp,
                       ema_decay=cfg.ema_decay, progress=progress, keep_checkpoints=cfg.keep_checkpoints)
    write_run_json(out, "stage2", {"policy": to_dict(pcfg), "train": to_dict(tcfg), "preset": cfg.preset,
                                   "text": to_dict(text_cfg), **augment_record(cfg)}, data, init=init,
                   val_episodes=val_eps.tolist(),
                   **_mixture_fields(weights, camera_maps, cfg.latent_dtype), **({"grippers": grippers} if grippers else {}),
                   **(_cotrain_fields(videos) if videos is not None else {}))
    torch.manual_seed(cfg.seed)
    net = VidManNet(pcfg)
    if world is not None:
        net.world.load_state_dict(world.state_dict())
    source = WindowSource(encoded, window, frames=train_frames, normalizer=normalizer, wrist_history=cfg.wrist_history,
                          weights=weights, views=1 + cfg.shift_views)
    if videos is not None:
        source = CotrainSource(source, _video_source(videos, window, tokenizer, text, image_size, cfg, encoded.fps))
    result = train(net, source, tcfg, out, params=net.trainable_parameters(), desc="stage 2: action fine-tuning")
    _ema_into(net, out)
    config = VidManPolicyConfig(policy=pcfg, text=text_cfg, instructions=list(encoded.tasks), fps=encoded.fps,
                                input_image_size=_input_image_size(encoded.frame_sizes, (*window.cameras, *window.wrist_cameras)))
    policy = VidManPolicy(config, normalizer, tokenizer=tokenizer, net=net, seed=cfg.seed)
    policy.load_text(encoded.text, encoded.text_mask)
    if is_main_process():
        policy.save_pretrained(out / "model", extra={"val_episodes": val_eps.tolist(), "data": [str(Path(d).resolve()) for d in data]})
        save_json(out / "train_result.json", result)
    wait_for_everyone()  # the export is complete before any process returns it
    return out
