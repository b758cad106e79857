"""`vidman train-vae`, `pretrain`, `finetune`, `train-bc`: each handler builds its typed config (``config_of``:
the config's ``resolve``, an unset flag taking the preset's value; ``bc_config_of`` for train-bc) and calls the stage."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from vidman.cli.common import (DATA_HELP, _config_arg, _csv, _default, _default_vae, _image_size_arg, _positive,
                               _print_json, _resolve_data, _seed_arg, _shift_args, _train_args, _vae_home, _widths,
                               _window_args, command)
from vidman.config import WindowConfig
from vidman.training.configs import (BACKBONES, BCTrainConfig, Stage1Config, Stage2Config, VAETrainConfig,
                                     _bc_default_window)



def config_of(a: argparse.Namespace):
    """The typed config a training subcommand's parsed flags resolve to (no file is read): the flags
    named like the config's fields, None (not given) taking the preset's value or the default."""
    cls = {"pretrain": Stage1Config, "finetune": Stage2Config, "train-vae": VAETrainConfig}[a.cmd]
    given = {f.name: getattr(a, f.name) for f in dataclasses.fields(cls) if f.name != "preset" and hasattr(a, f.name)}
    if cls is Stage1Config:
        window = {k: getattr(a, k) for k in ("history", "future", "interval", "chunk", "cameras") if getattr(a, k) is not None}
        given["window"] = WindowConfig(**window) if window else None
    return cls.resolve(a.preset, **given) if cls is not VAETrainConfig else cls.resolve(**given)

def _cmd_train_vae(a) -> None:
    from vidman.training.vae import train_vae_on_dataset

    cfg = config_of(a)
    _resolve_data(a)
    _print_json(train_vae_on_dataset(a.data, a.out or str(_vae_home(a.data_specs[0], a.data)), cfg))

def _cmd_pretrain(a) -> None:
    from vidman.training.stages import pretrain

    cfg = config_of(a)
    spec = _resolve_data(a, mixtures=True)
    pretrain(spec, a.out, cfg, vae=_default_vae(a))
    print(f"stage-1 model: {Path(a.out) / 'model'}")

def _cmd_finetune(a) -> None:
    from vidman.data.spec import DataSpec
    from vidman.training.stages import finetune

    cfg = config_of(a)
    spec = _resolve_data(a, mixtures=True)
    videos = DataSpec.parse(a.cotrain_data) if a.cotrain_data else None
    finetune(spec, a.out, cfg, init=a.init, vae=None if a.init else _default_vae(a), cotrain=videos)
    print(f"policy: {Path(a.out) / 'model'}")

def bc_config_of(a: argparse.Namespace):
    """The BCTrainConfig ``vidman train-bc``'s flags resolve to: VidMan's default window with the flags given."""
    window = {k: getattr(a, k) for k in ("history", "interval", "chunk", "cameras", "wrist_cameras") if getattr(a, k) is not None}
    given = {f.name: getattr(a, f.name) for f in dataclasses.fields(BCTrainConfig) if hasattr(a, f.name) and f.name != "window"}
    return BCTrainConfig.resolve(window=dataclasses.replace(_bc_default_window(), **window), **given)

def _cmd_train_bc(a) -> None:
    from vidman.training.bc import train_bc

    cfg = bc_config_of(a)
    _resolve_data(a)
    train_bc(a.data, a.out, cfg)
    print(f"policy: {Path(a.out) / 'model'}")


def add_commands(sub) -> None:
    # long only as a flat list of option declarations, one add_argument each; no logic lives here
    p = command(sub, "train-vae", _cmd_train_vae, "train a small AutoencoderKL on a dataset's frames")
    p.add_argument("--data", required=True, help="dataset directory or hub id (required)")
    p.add_argument("--out", default=None, help="VAE directory (default: DATA/vae; for a hub id $VIDMAN_CACHE/vae/ORG--NAME)")
    p.add_argument("--cameras", type=_csv, default=None, help="cameras whose frames to train on (default: all)")
    _image_size_arg(p, _default(VAETrainConfig, "image_size"), "frames are resized to this square size")
    p.add_argument("--steps", type=_positive, default=_default(VAETrainConfig, "steps"),
                   help="held-out PSNR on the quickstart's 64 px frames: 26.4 dB after 800, 29.2 after 2000, 30.8 after 4000")
    p.add_argument("--batch-size", type=_positive, default=_default(VAETrainConfig, "batch_size"), help="frames per step")
    p.add_argument("--lr", type=float, default=_default(VAETrainConfig, "lr"), help="AdamW peak learning rate")
    _seed_arg(p, "seed of the frame subsample, initialisation and batches")
    p.add_argument("--latent-channels", type=_positive, default=_default(VAETrainConfig, "latent_channels"),
                   help="latent channels (more keep the same 8x8 grid)")
    p.add_argument("--block-out", dest="block_out_channels", type=_widths, default=None,
                   help="encoder widths (default: 8,16,32,64; n widths = 2^(n-1) downsampling); "
                        "8,16,32 gives 4x, 16x16 latents at 64 px, and stage 1 then uses patch 4 to keep the "
                        "preset's token grid")

    p = command(sub, "pretrain", _cmd_pretrain, "stage 1: video diffusion pretraining")
    p.add_argument("--data", nargs="+", required=True, help=DATA_HELP + " (required)")
    p.add_argument("--out", required=True, help="run directory (required; re-run to resume)")
    p.add_argument("--vae", default=None, help="VAE dir (default: DATA/vae from `vidman train-vae`)")
    p.add_argument("--backbone", default=_default(Stage1Config, "backbone"), choices=list(BACKBONES),
                   help="stdit: video diffusion of the n future frames (VidMan); gpt: the paper's VidMan-GPT baseline, a "
                        "frame-causal transformer predicting the next frame, of the same token grid and parameter "
                        "count (`vidman finetune --init` reads it from the stage-1 run)")
    p.add_argument("--loss-frames", default=_default(Stage1Config, "loss_frames"), choices=["future", "all"],
                   help="frames the diffusion loss covers (the paper: all of V_s)")
    p.add_argument("--prediction-type", default=None, choices=["epsilon", "v_prediction", "sample"],
                   help="what the STDiT predicts (default: the preset's; epsilon is the paper's)")
    p.add_argument("--residual", action=argparse.BooleanOptionalAction, default=None,
                   help="diffuse each future frame's change from the last history frame (default: the preset's)")
    _shift_args(p, Stage1Config, "image augmentation: K shifted copies of every frame (at most --shift-pad px each way), "
                "encoded once into the latent cache (K+1 times its size); each sample's window draws one")
    _train_args(p, Stage1Config)
    _window_args(p, stage2=False)

    p = command(sub, "finetune", _cmd_finetune, "stage 2: action fine-tuning (from --init, or from scratch)")
    p.add_argument("--data", nargs="+", required=True, help=DATA_HELP + " (required)")
    p.add_argument("--out", required=True, help="run directory (required; re-run to resume)")
    p.add_argument("--init", default=None, help="stage-1 RUN_DIR (default: none, 'no video pretraining')")
    p.add_argument("--vae", default=None, help="VAE dir when training from scratch (default: DATA/vae)")
    p.add_argument("--variant", default=_default(Stage2Config, "variant"), choices=["adapter", "no_adapter", "cotrain"],
                   help="adapter (VidMan), no_adapter (action tokens before the blocks) or cotrain (video + action loss)")
    p.add_argument("--cotrain-data", nargs="+", default=None,
                   help="with --variant cotrain: action-free video datasets or video indexes (each optionally :WEIGHT) "
                        "whose windows join every batch for the video loss alone (default: the demos' own videos only)")
    p.add_argument("--future-input", default=_default(Stage2Config, "future_input"), choices=["noise", "zeros", "clean"],
                   help="the future latents the backbone sees (clean: offline evaluation only)")
    p.add_argument("--freeze-backbone", action="store_true", help="train only the adapters and the action head")
    p.add_argument("--gate-init", type=float, default=None,
                   help="adapter gate init (default: the preset's, 6 = open as the released code; 0 = Flamingo's closed gate)")
    p.add_argument("--schedule", default=None, choices=["constant", "inverse_sqrt", "cosine"],
                   help="stage-2 LR after warm-up (default: the preset's; tiny/small constant, paper inverse_sqrt)")
    p.add_argument("--head-state", action=argparse.BooleanOptionalAction, default=_default(Stage2Config, "head_state"),
                   help="feed proprioception to the action head as a token, besides the adapters (released code)")
    p.add_argument("--wrist-history", action="store_true",
                   help="wrist-camera tokens of the m history frames too, not only of the current frame")
    p.add_argument("--wrist-token-grid", type=_positive, default=None,
                   help="wrist-camera tokens per side of a frame, e.g. 8 = 64 tokens from 8x8 latents "
                        "(default: the backbone's token grid); they are adapter keys only: the backbone's cost is unchanged")
    p.add_argument("--keep-checkpoints", type=_positive, default=_default(Stage2Config, "keep_checkpoints"),
                   help="checkpoints to keep (more for learning curves: `vidman eval ... --checkpoint STEP`)")
    p.add_argument("--wrist-cameras", type=_csv, default=None,
                   help="extra stage-2 cameras (full keys or short names), e.g. gripperPOV (default: none, or stage 1's)")
    p.add_argument("--head-prediction", default=_default(Stage2Config, "head_prediction"), choices=["sample", "epsilon"],
                   help="what the diffusion action head predicts")
    _shift_args(p, Stage2Config, "image augmentation: K shifted copies of every frame (at most --shift-pad px each way), "
                "encoded once into the latent cache (K+1 times its size); each sample draws one",
                " (stage 1's with --init)")
    _train_args(p, Stage2Config)
    _window_args(p, stage2=True)

    p = command(sub, "train-bc", _cmd_train_bc, "the image behaviour-cloning baseline: a small CNN on VidMan's window of pixels")
    p.add_argument("--data", nargs="+", required=True, help="dataset directories or hub ids (required)")
    p.add_argument("--out", required=True, help="run directory (required; re-run to resume)")
    budget = p.add_mutually_exclusive_group()  # one of them is required, on the command line or in --config
    budget.add_argument("--steps", type=_positive, default=None, help="optimizer steps (this or --seconds is required)")
    budget.add_argument("--seconds", type=float, default=None,
                        help="a wall-clock budget instead: steps = seconds / the time of a 20-step probe "
                             "(this or --steps is required)")
    p.add_argument("--model", default=_default(BCTrainConfig, "model"), choices=["tiny", "small"],
                   help="the CNN's widths (models/bc.py BC_PRESETS)")
    p.add_argument("--image-size", type=_positive, default=_default(BCTrainConfig, "image_size"),
                   help="frames are resized to this square size")
    p.add_argument("--batch-size", type=_positive, default=_default(BCTrainConfig, "batch_size"), help="frames per step")
    p.add_argument("--lr", type=float, default=_default(BCTrainConfig, "lr"), help="AdamW LR (20 warm-up steps, then constant)")
    _seed_arg(p, "seed of data order and initialisation")
    p.add_argument("--ckpt-every", type=_positive, default=_default(BCTrainConfig, "ckpt_every"), help="steps between checkpoints")
    p.add_argument("--keep-checkpoints", type=_positive, default=_default(BCTrainConfig, "keep_checkpoints"),
                   help="checkpoints to keep (more for learning curves)")
    p.add_argument("--val-every", type=int, default=_default(BCTrainConfig, "val_every"),
                   help="hold out every k-th episode per task, as VidMan's stage 2 does (0: none)")
    p.add_argument("--text-encoder-path", default=None, help="local path / hub id of the MiniLM encoder (default: the packaged one)")
    _shift_args(p, BCTrainConfig, "image augmentation: K shifted views of every frame, the same as "
                "`vidman finetune --shift-views K`")
    g = p.add_argument_group("window (VidMan's: BC sees the m history frames of every camera)")
    w = _bc_default_window()
    g.add_argument("--history", type=_positive, default=None, help=f"m history frames (default: {w.history})")
    g.add_argument("--interval", type=_positive, default=None, help=f"s frame interval (default: {w.interval})")
    g.add_argument("--chunk", type=_positive, default=None, help=f"h action-chunk length (default: {w.chunk})")
    g.add_argument("--cameras", type=_csv, default=None, help=f"cameras, comma list (default: {','.join(w.cameras)})")
    g.add_argument("--wrist-cameras", type=_csv, default=None,
                   help=f"more cameras, comma list; '' for none (default: {','.join(w.wrist_cameras)})")
    _config_arg(p)
