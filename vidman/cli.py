"""The ``vidman`` command: argument parsing only; every subcommand calls one library function.

argparse rather than a typed-config CLI library: the subcommands are few and flat, and the
library-side functions carry the typed configs (``training.configs``). Each subcommand's parser
names its handler with ``set_defaults(func=...)``; a training handler builds its config with
``config_of`` (the config's ``resolve``: an unset flag takes the preset's value; ``bc_config_of`` for
``train-bc``, which has no preset) and calls the stage.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from vidman.config import WindowConfig
from vidman.data.calvin import CalvinConvertConfig
from vidman.evaluation.calvin import CalvinEvalConfig
from vidman.evaluation.libero import LiberoEvalConfig
from vidman.data.spec import DataSpec
from vidman.errors import InvalidInput, MissingInput, UserError
from vidman.io import read_json
from vidman.pipelines.profiles import ABLATE_PROFILES, PROFILES, Profile
from vidman.training.configs import (BACKBONES, BCTrainConfig, Stage1Config, Stage2Config, VAETrainConfig,
                                     _bc_default_window)
from vidman.training.presets import PRESETS

API_KEY_ENV = "VIDMAN_API_KEY"


def _csv(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def _widths(s: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in s.split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated channel widths such as 8,16,32,64, got {s!r}") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"channel widths must be positive integers, got {s!r}")
    return out


def _int_at_least(lowest: int, what: str, hint: str = ""):
    """An argparse type: an integer >= ``lowest`` (``what`` names it in the errors)."""
    def parse(s: str) -> int:
        try:
            n = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {what} integer, got {s!r}") from None
        if n < lowest:
            raise argparse.ArgumentTypeError(f"must be a {what} integer{hint}, got {n}")
        return n
    return parse


_positive = _int_at_least(1, "positive", " (leave it out for the default)")
_nonnegative = _int_at_least(0, "non-negative")


def _ints(s: str) -> list[int]:
    out = []
    for part in s.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _vae_home(spec: str, root: str) -> Path:
    """Where train-vae puts a dataset's VAE by default: DATA/vae (for a video index, vae/ in its folder),
    or for a hub id (whose snapshot huggingface_hub owns) $VIDMAN_CACHE/vae/<org>--<name>."""
    if Path(spec).exists():
        return (Path(root).parent if Path(root).is_file() else Path(root)) / "vae"  # a video index: vae/ beside it
    from vidman.data.latents import cache_root

    return cache_root() / "vae" / spec.split("@")[0].replace("/", "--")


CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"  # in a source checkout


def load_config(name_or_path: str) -> dict:
    """The "args" of a config file: a path, or a name such as ``paper/stage1`` under ``configs/``."""
    path = Path(name_or_path)
    if not path.exists():
        path = CONFIG_DIR / (name_or_path if name_or_path.endswith(".json") else f"{name_or_path}.json")
    if not path.exists():
        names = sorted(str(q.relative_to(CONFIG_DIR).with_suffix("")) for q in CONFIG_DIR.rglob("*.json")) if CONFIG_DIR.is_dir() else []
        raise MissingInput(f"--config {name_or_path}: no such file, nor a config name (known: {names})")
    cfg = read_json(path)  # a JSON object, or an error naming the file
    if not isinstance(cfg.get("args"), dict):
        raise InvalidInput(f"{path}: a config is a JSON object with an \"args\" object of option names and values")
    return {k.replace("-", "_"): v for k, v in cfg["args"].items()}


def _subcommand(ap: argparse.ArgumentParser, a) -> argparse.ArgumentParser:
    """The (sub-)subparser that parsed ``a``."""
    p = ap
    for dest in ("cmd", "ecmd"):
        subs = [x for x in p._actions if isinstance(x, argparse._SubParsersAction)]
        if not subs or getattr(a, dest, None) is None:
            break
        p = subs[0].choices[getattr(a, dest)]
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse ``argv``; with ``--config``, its values become the subcommand's defaults and ``argv`` is parsed again."""
    ap = build_parser()
    a = ap.parse_args(argv)
    if getattr(a, "config", None) is None:
        return a
    sub, cfg = _subcommand(ap, a), load_config(a.config)
    known = {x.dest for x in sub._actions} - {"help", "config"}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise InvalidInput(f"--config {a.config}: unknown option(s) {unknown} for `vidman {a.cmd}`")
    sub.set_defaults(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    return ap.parse_args(argv)


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: X)" after an option's help, except where there is nothing to show (None,
    False, a positional) or the help already says what the default is."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or not action.option_strings:
            return text
        shown = ",".join(action.default) if isinstance(action.default, (tuple, list)) else action.default
        return f"{text} (default: {shown})".replace("%", "%%")


def _default(cls, name: str):
    """The default of ``cls``'s field ``name``: argparse shows the library's value, written once."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


class _Deprecated(argparse.Action):
    """A hidden old spelling of an option: it still works, and says which name to use."""

    def __init__(self, option_strings, dest, new: str, **kw):
        self.new = new
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"warning: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def _image_size_arg(p, default: int, what: str) -> None:
    p.add_argument("--image-size", type=_positive, default=default, help=what)
    p.add_argument("--size", dest="image_size", type=_positive, action=_Deprecated, new="--image-size")


def _seed_arg(p, what: str = "seed of data order, noise and initialisation") -> None:
    p.add_argument("--seed", type=int, default=0, help=what)


def _workers_arg(p) -> None:
    p.add_argument("--workers", type=_positive, default=2, help="parallel simulator processes")


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None,
                   help="JSON file of this command's option defaults, or a name under configs/ (e.g. paper/stage1); "
                        "flags given on the command line win")


def _shift_args(p: argparse.ArgumentParser, cls, what: str, size_note: str = "") -> None:
    """--shift-views / --shift-pad, defaulting to ``cls``'s (off)."""
    p.add_argument("--shift-views", type=_nonnegative, default=_default(cls, "shift_views"),
                   help=f"{what} (default: 0, none)")
    p.add_argument("--shift-pad", type=_positive, default=_default(cls, "shift_pad"),
                   help=f"the most pixels a shifted view moves each way, at the model's image size{size_note}")


def _window_args(p: argparse.ArgumentParser, stage2: bool) -> None:
    keep = "; with --init: stage 1's, and m, n, s and cameras must be stage 1's" if stage2 else ""
    g = p.add_argument_group("window (m history, n future frames every s steps, h-step chunk)")
    w = WindowConfig()
    g.add_argument("--history", type=_positive, default=None, help=f"m history frames (default: {w.history}{keep})")
    g.add_argument("--future", type=int, default=None, help=f"n future frames (default: {w.future}{keep})")
    g.add_argument("--interval", type=_positive, default=None,
                   help=f"s frame interval, in frames of the dataset (default: {w.interval}{keep})")
    g.add_argument("--chunk", type=_positive, default=None,
                   help=f"h action-chunk length (default: {w.chunk}" + ("; with --init: stage 1's)" if stage2 else ")"))
    g.add_argument("--cameras", type=_csv, default=None,
                   help=f"cameras the video model sees, comma list of full keys or short names (default: "
                        f"{','.join(w.cameras)}{keep}; `vidman dataset info DATA` lists them)")


def _train_args(p: argparse.ArgumentParser, cls) -> None:
    """Options every stage takes; those whose default is the preset's are None until ``resolve``."""
    stage = "stage1" if cls is Stage1Config else "stage2"
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS),
                   help="model size, image size, text encoder and optimisation (training/presets.py)")
    p.add_argument("--steps", type=_positive, default=None, help=f"optimizer steps (default: the preset's {stage}_steps)")
    p.add_argument("--batch-size", type=_positive, default=None,
                   help="global batch of an optimizer step, split over the processes (default: the preset's)")
    p.add_argument("--grad-accum", type=_positive, default=None,
                   help="micro-batches per step: each process runs batch-size / (processes x grad-accum) at once "
                        "(default: the preset's)")
    _seed_arg(p)
    p.add_argument("--token-grid", type=_positive, default=None,
                   help="spatial tokens per side of each frame: the STDiT patch is the latent side divided by it "
                        "(default: the preset's, tiny 4 = 16 tokens a 64 px frame" +
                        ("" if stage == "stage1" else "; from --init, stage 1's") + ")")
    p.add_argument("--ckpt-every", type=_positive, default=_default(cls, "ckpt_every"), help="steps between checkpoints")
    p.add_argument("--text-encoder-path", default=None,
                   help="local path / hub id of the preset's CLIP or T5 text encoder (default: its hub id)")
    p.add_argument("--val-every", type=int, default=_default(cls, "val_every"),
                   help="hold out every k-th episode per task (0: none)")
    p.add_argument("--latent-dtype", default=_default(cls, "latent_dtype"), choices=["float32", "float16"],
                   help="latent cache on disk (float16 halves it; batches are float32 either way)")
    p.add_argument("--compile", action="store_true", help="train under torch.compile")
    p.add_argument("--fsdp", action="store_true",
                   help="multi-process runs: shard weights, gradients, optimizer state and EMA over the processes "
                        "(FSDP2, one unit per STDiT block) instead of copying them; checkpoints are unchanged")
    _config_arg(p)


DATA_HELP = ("datasets: local dirs, hub ids (org/name[@revision]) or video indexes (INDEX.jsonl: video files and "
             "their instructions, stage 1 only), each optionally :WEIGHT, e.g. "
             "A:0.6 B:0.4 (the probability of drawing each dataset; default: frames uniformly); or one "
             'mixture file MIX.json: {"datasets": [{"data": A, "weight": 0.6, "cameras": {"primary": KEY}}]}')


def config_of(a: argparse.Namespace):
    """The typed config a training subcommand's parsed flags resolve to (no file is read): the flags
    named like the config's fields, None (not given) taking the preset's value or the default."""
    cls = {"pretrain": Stage1Config, "finetune": Stage2Config, "train-vae": VAETrainConfig}[a.cmd]
    given = {f.name: getattr(a, f.name) for f in dataclasses.fields(cls) if f.name != "preset" and hasattr(a, f.name)}
    if cls is Stage1Config:
        window = {k: getattr(a, k) for k in ("history", "future", "interval", "chunk", "cameras") if getattr(a, k) is not None}
        given["window"] = WindowConfig(**window) if window else None
    return cls.resolve(a.preset, **given) if cls is not VAETrainConfig else cls.resolve(**given)


def _resolve_data(a, mixtures: bool = False) -> DataSpec:
    """``--data`` parsed once (``DataSpec.parse``): ``a.data`` becomes the local roots (one root for a
    one-dataset command) and ``a.data_specs`` the datasets as given. Weights and mixture files are
    refused unless the command takes ``mixtures``."""
    spec = DataSpec.parse(a.data if isinstance(a.data, list) else [a.data])
    if not mixtures:
        spec.plain(a.cmd)
    a.data_specs = spec.specs
    a.data = spec.roots if isinstance(a.data, list) else spec.roots[0]
    return spec


def _default_vae(a) -> str:
    if a.vae:
        return a.vae
    guess = _vae_home(a.data_specs[0], a.data[0])
    if not (guess / "vidman_vae.json").exists() and not (guess / "config.json").exists():
        raise MissingInput(f"no VAE at {guess}. Run `vidman train-vae --data {a.data[0]}` first, or pass --vae DIR "
                           "(a vidman VAE dir or a diffusers AutoencoderKL dir such as sd-vae-ft-ema).")
    return str(guess)


def _api_key(a) -> str | None:
    """--api-key, else $VIDMAN_API_KEY (read when the command runs, so it shows neither in `ps` nor in --help)."""
    return a.api_key or os.environ.get(API_KEY_ENV) or None


def _print_json(x) -> None:
    print(json.dumps(x, indent=2, default=str))


# -- handlers: each calls one library function ---------------------------------------------------

def _cmd_dataset_info(a) -> None:
    from vidman.data.hub import resolve_dataset
    from vidman.data.info import dataset_info

    print(dataset_info(resolve_dataset(a.root)))


def _cmd_collect_metaworld(a) -> None:
    from vidman.sim.collect import CollectConfig, collect_metaworld

    cfg = CollectConfig(a.tasks, a.episodes_per_task, a.cameras, a.image_size, a.seed, a.workers, a.max_steps,
                        video_only=a.video_only)
    _print_json(collect_metaworld(cfg, a.out))


def _cmd_convert_calvin(a) -> None:
    from vidman.data.calvin import convert_calvin

    cfg = CalvinConvertConfig(cameras=a.cameras, max_episode_frames=a.max_episode_frames, limit=a.limit)
    _print_json(convert_calvin(a.split, a.out, cfg, all_frames_video=a.all_frames_video))


def _cmd_eval_calvin(a) -> None:
    from vidman.evaluation.calvin import eval_calvin

    cfg = CalvinEvalConfig(num_sequences=a.sequences, ep_len=a.ep_len, videos=a.videos, seed=a.seed,
                           camera_map=dict(_labelled(a.camera_map, "--camera-map")))
    res = eval_calvin(a.run_dir, a.calvin_data, cfg, a.server, _api_key(a), a.out)
    _print_json({k: res[k] for k in ("avg_len", "chain_sr", "chains_done")})


def _cmd_eval_libero(a) -> None:
    from vidman.evaluation.libero import eval_libero

    cfg = LiberoEvalConfig(suites=a.suites, episodes_per_task=a.episodes_per_task, task_ids=a.task_ids,
                           image_size=a.image_size, max_steps=a.max_steps, videos_per_task=a.videos_per_task, seed=a.seed,
                           camera_map=dict(_labelled(a.camera_map, "--camera-map")))
    res = eval_libero(a.run_dir, cfg, a.server, _api_key(a), a.out)
    _print_json({"suites": {k: v["success_rate"] for k, v in res["suites"].items()}, "mean_success": res["mean_success"]})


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
    from vidman.training.stages import finetune

    cfg = config_of(a)
    spec = _resolve_data(a, mixtures=True)
    finetune(spec, a.out, cfg, init=a.init, vae=None if a.init else _default_vae(a))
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


def _cmd_predict_video(a) -> None:
    from vidman.evaluation.runs import predict_video

    _resolve_data(a)
    _print_json(predict_video(a.run_dir, a.data, a.episodes, a.samples, a.steps, a.guidance, a.seed, a.out,
                              a.fid_weights, a.fvd_weights))


def _cmd_eval_metaworld(a) -> None:
    from vidman.evaluation.runs import EvalConfig, eval_metaworld
    from vidman.runs import checkpoint_run

    if a.checkpoint is not None:
        a.run_dir = str(checkpoint_run(a.run_dir, a.checkpoint))
    cfg = EvalConfig(a.tasks, a.episodes_per_task, a.seed, a.workers, a.max_steps, a.videos_per_task, a.server,
                     _api_key(a), a.out, a.n_action_steps, a.temporal_ensemble)
    res = eval_metaworld(a.run_dir, cfg)
    _print_json({"tasks": res["tasks"], "mean_success": res["mean_success"], **({"groups": res["groups"]} if "groups" in res else {})})


def _cmd_eval_offline(a) -> None:
    from vidman.evaluation.runs import eval_offline
    from vidman.runs import checkpoint_run

    if a.data is not None:
        _resolve_data(a)
    if a.checkpoint is not None:
        a.run_dir = str(checkpoint_run(a.run_dir, a.checkpoint))
    _print_json(eval_offline(a.run_dir, a.data, a.episodes, a.seed))


def _labelled(pairs, what: str) -> list[tuple[str, str]]:
    out = []
    for r in pairs:
        if "=" not in r:
            raise InvalidInput(f"{what}: {r!r} is not LABEL=RUN_DIR")
        out.append(tuple(r.split("=", 1)))
    return out


def _cmd_curves(a) -> None:
    from vidman.pipelines.curves import learning_curves

    res = learning_curves(_labelled(a.runs, "curves"), a.out, a.closed_loop, a.episodes_per_task, a.workers,
                          a.max_steps, a.every, a.closed_loop_points, a.points)
    _print_json(res["curves"])
    print(f"figure: {Path(a.out) / 'curves.png'}")


def _cmd_report(a) -> None:
    from vidman.evaluation.report import build_report

    compare = dict(_labelled(a.compare, "--compare")) if a.compare else None
    print(build_report(a.run_dir, compare=compare, curves=a.curves))


def _cmd_serve(a) -> None:
    from vidman.serving.server import ServerConfig, serve

    serve(a.run_dir, ServerConfig(host=a.host, port=a.port, api_key=_api_key(a), insecure=a.insecure,
                                  state_range=a.state_range, out_of_range=a.out_of_range))


def _cmd_export_lerobot(a) -> None:
    try:
        from lerobot_policy_vidman.modeling_vidman import export_lerobot
    except ImportError as e:
        raise MissingInput(f"export-lerobot needs lerobot and vidman's LeRobot plugin ({e}); in a Python >= 3.12 "
                           "environment: pip install -e lerobot_plugin (or: bash scripts/setup_env.sh lerobot)") from None
    print(export_lerobot(a.run_dir, a.out))


def _cmd_quickstart(a) -> None:
    from vidman.pipelines.quickstart import quickstart

    quickstart(a.out, a.budget, workers=a.workers, baseline=a.baseline)


def _cmd_ablate(a) -> None:
    from vidman.pipelines.ablate import ablate

    ablate(a.out, a.budget, a.variants, a.seeds, workers=a.workers, first_seed=a.first_seed, shift_views=a.shift_views,
           shift_pad=a.shift_pad)


# -- the parser ----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vidman", description="VidMan: robot policies from video diffusion models",
                                 formatter_class=_Help)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def command(parent, name: str, func, help: str) -> argparse.ArgumentParser:
        p = parent.add_parser(name, help=help, description=help, formatter_class=_Help)
        p.set_defaults(func=func)
        return p

    p = command(sub, "quickstart", _cmd_quickstart, "collect -> VAE -> stage 1 -> stage 2 -> eval -> report, on a CPU")
    p.add_argument("--out", default="vidman_quickstart", help="output directory (re-run to resume)")
    p.add_argument("--budget", default="quick", choices=sorted(PROFILES),
                   help="profile (pipelines/profiles.py): smoke (minutes), quick (~30 min CPU), full (hours), gpu")
    _workers_arg(p)
    p.add_argument("--baseline", action="store_true",
                   help="also train and evaluate the no-video-pretraining variant for the same total steps")

    p = command(sub, "ablate", _cmd_ablate, "the paper's ablation table at a small budget")
    p.add_argument("--out", default="vidman_ablate", help="output directory (re-run to resume)")
    p.add_argument("--budget", default="ablate", choices=sorted(ABLATE_PROFILES) + sorted(PROFILES),
                   help="profile (pipelines/profiles.py; the quickstart's are accepted too)")
    p.add_argument("--variants", type=_csv, default=None, help="comma list of variant names (default: all)")
    p.add_argument("--seeds", type=_positive, default=1, help="repeat each variant with this many seeds")
    p.add_argument("--first-seed", type=int, default=0,
                   help="offset of the first seed (run seeds in separate processes, e.g. --seeds 1 --first-seed 2)")
    _shift_args(p, Profile, "image augmentation for VidMan's two stages and BC alike: K shifted views of every frame")
    _workers_arg(p)

    ds = sub.add_parser("dataset", help="dataset tools", formatter_class=_Help).add_subparsers(
        dest="dcmd", required=True, metavar="TOOL")
    p = command(ds, "info", _cmd_dataset_info, "print episodes, frames, fps, features, tasks and stats")
    p.add_argument("root", help="dataset directory or hub id (org/name[@revision])")

    col = sub.add_parser("collect", help="collect scripted-expert demonstrations", formatter_class=_Help).add_subparsers(
        dest="ccmd", required=True, metavar="SOURCE")
    p = command(col, "metaworld", _cmd_collect_metaworld, "Meta-World scripted experts -> LeRobot v3.0 dataset")
    p.add_argument("--tasks", default="mt10", help="mt10 | mt50 | easy | medium | hard | comma list of task names")
    p.add_argument("--episodes-per-task", type=_positive, default=25, help="demonstrations per task")
    p.add_argument("--cameras", type=_csv, default=("corner", "gripperPOV"), help="comma list of Meta-World cameras")
    _image_size_arg(p, 128, "rendered frame size in pixels (square)")
    _seed_arg(p, "seed of the task configurations and the expert's noise")
    p.add_argument("--out", required=True, help="dataset directory to write (required)")
    _workers_arg(p)
    p.add_argument("--max-steps", type=_positive, default=500, help="episode step limit")
    p.add_argument("--video-only", action="store_true",
                   help="keep the camera frames alone, no actions or states: a stage-1 (vidman pretrain) dataset")

    cv = sub.add_parser("convert", help="convert a benchmark's raw data to LeRobot v3.0", formatter_class=_Help).add_subparsers(
        dest="vcmd", required=True, metavar="SOURCE")
    p = command(cv, "calvin", _cmd_convert_calvin, "a CALVIN split's language-annotated windows -> LeRobot v3.0 episodes "
                                                  "with their instructions (streamed, resumable)")
    p.add_argument("split", help="a CALVIN split folder, e.g. task_ABC_D/training (episode_*.npz, ep_start_end_ids.npy, "
                                 "lang_annotations/)")
    p.add_argument("--out", required=True, help="dataset directory to write (required; re-run to resume)")
    p.add_argument("--all-frames-video", default=None,
                   help="also write every frame, camera-only, as a stage-1 dataset in this directory (default: none)")
    p.add_argument("--cameras", type=_csv, default=_default(CalvinConvertConfig, "cameras"), help="CALVIN rgb keys to keep")
    p.add_argument("--max-episode-frames", type=_positive, default=_default(CalvinConvertConfig, "max_episode_frames"),
                   help="--all-frames-video: play segments are cut into episodes of at most this many frames")
    p.add_argument("--limit", type=_positive, default=None, help="convert only the first N windows (default: all)")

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

    p = command(sub, "predict-video", _cmd_predict_video, "sample future frames with a stage-1 run; PNG grid + PSNR/SSIM")
    p.add_argument("run_dir", help="stage-1 run directory")
    p.add_argument("--data", required=True, help="dataset directory or hub id (required)")
    p.add_argument("--episodes", type=_ints, default=None, help="episode indices, e.g. 0,4,8-9 (default: held-out)")
    p.add_argument("--samples", type=_positive, default=8, help="windows to predict")
    p.add_argument("--steps", type=_positive, default=50, help="DDIM steps")
    p.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance scale")
    _seed_arg(p, "sampling seed")
    p.add_argument("--out", default=None, help="output directory (default: RUN_DIR/video_pred)")
    p.add_argument("--fid-weights", default=None, help="TorchScript Inception feature extractor for FID (default: no FID)")
    p.add_argument("--fvd-weights", default=None, help="TorchScript I3D feature extractor for FVD (default: no FVD)")

    ev = sub.add_parser("eval", help="evaluation", formatter_class=_Help).add_subparsers(
        dest="ecmd", required=True, metavar="KIND")
    p = command(ev, "metaworld", _cmd_eval_metaworld, "closed-loop success on held-out Meta-World configurations")
    p.add_argument("run_dir", nargs="?", default=None, help="stage-2 run directory (optional with --server)")
    p.add_argument("--tasks", default=None, help="default: the tasks the policy was trained on")
    p.add_argument("--episodes-per-task", type=_positive, default=10, help="held-out episodes per task")
    _seed_arg(p, "seed of the policy's sampling and the episodes")
    _workers_arg(p)
    p.add_argument("--max-steps", type=_positive, default=500, help="episode step limit")
    p.add_argument("--videos-per-task", type=int, default=2, help="episodes per task saved as MP4")
    p.add_argument("--server", default=None, help="ws://host:port: evaluate the policy behind a vidman/openpi server (default: RUN_DIR's policy in-process)")
    p.add_argument("--api-key", default=None,
                   help=f"the server's API key (default: ${API_KEY_ENV}, which keeps it out of `ps`)")
    p.add_argument("--out", default=None, help="output directory (default: RUN_DIR/eval; required without RUN_DIR)")
    p.add_argument("--checkpoint", type=int, default=None,
                   help="evaluate the kept checkpoint of this step (its EMA weights) instead of the final model; "
                        "results go to RUN_DIR/curve/step-XXXXXXX (default: the final model)")
    p.add_argument("--n-action-steps", type=_positive, default=None,
                   help="actions of each predicted chunk executed before replanning, 1..chunk; results go to "
                        "RUN_DIR/eval_nK (default: the policy's own, the frame interval)")
    p.add_argument("--temporal-ensemble", type=float, default=None,
                   help="ACT temporal ensembling: predict every step and average the overlapping chunks with "
                        "weights exp(-C*i), oldest first (default: the policy's own, off)")
    p = command(ev, "calvin", _cmd_eval_calvin, "CALVIN's long-horizon benchmark: chains of 5 subtasks, the 1..5 rates "
                                               "and the average length (needs calvin_env)")
    p.add_argument("run_dir", nargs="?", default=None, help="stage-2 or BC run directory (optional with --server)")
    p.add_argument("--calvin-data", required=True,
                   help="a CALVIN task folder, e.g. task_ABC_D: calvin_env loads the scene of its validation/ (required)")
    p.add_argument("--sequences", type=_positive, default=_default(CalvinEvalConfig, "num_sequences"),
                   help="chains to run (CALVIN reports 1000)")
    p.add_argument("--ep-len", type=_positive, default=_default(CalvinEvalConfig, "ep_len"), help="steps a subtask may take")
    p.add_argument("--videos", type=_nonnegative, default=_default(CalvinEvalConfig, "videos"),
                   help="the first N chains saved as MP4, one per subtask")
    p.add_argument("--camera-map", type=_csv, default=(),
                   help="POLICY_CAMERA=CALVIN_KEY pairs, e.g. primary=rgb_static for a stage 1 trained under another "
                        "camera name (default: none; a camera c reads rgb_obs[c] or rgb_obs['rgb_' + c])")
    _seed_arg(p, "seed of the policy's sampling (chain i uses seed + i)")
    p.add_argument("--server", default=None, help="ws://host:port: the policy behind a vidman/openpi server (default: RUN_DIR's in-process)")
    p.add_argument("--api-key", default=None,
                   help=f"the server's API key (default: ${API_KEY_ENV}, which keeps it out of `ps`)")
    p.add_argument("--out", default=None, help="output directory (default: RUN_DIR/eval_calvin; required without RUN_DIR)")
    p = command(ev, "libero", _cmd_eval_libero, "success on LIBERO's suites, episodes from each task's fixed initial "
                                               "states (needs the libero package)")
    p.add_argument("run_dir", nargs="?", default=None, help="stage-2 or BC run directory (optional with --server)")
    p.add_argument("--suites", type=_csv, default=_default(LiberoEvalConfig, "suites"), help="LIBERO suites, comma list")
    p.add_argument("--episodes-per-task", type=_positive, default=_default(LiberoEvalConfig, "episodes_per_task"),
                   help="episodes per task, one per initial state (LIBERO reports 50)")
    p.add_argument("--task-ids", type=lambda x: tuple(_ints(x)), default=None,
                   help="task indices of each suite, e.g. 0,3-5 (default: all)")
    p.add_argument("--image-size", type=_positive, default=_default(LiberoEvalConfig, "image_size"), help="render size")
    p.add_argument("--max-steps", type=_positive, default=None,
                   help="episode step limit (default: the suite's: 280 spatial/object, 300 goal, 520 libero_10)")
    p.add_argument("--videos-per-task", type=_nonnegative, default=_default(LiberoEvalConfig, "videos_per_task"),
                   help="episodes per task saved as MP4")
    p.add_argument("--camera-map", type=_csv, default=(),
                   help="POLICY_CAMERA=LIBERO_CAMERA pairs (default: none; image=agentview_image, "
                        "wrist_image=robot0_eye_in_hand_image, image2=robot0_eye_in_hand_image)")
    _seed_arg(p, "seed of the environment and the policy's sampling (episode k uses seed + k)")
    p.add_argument("--server", default=None, help="ws://host:port: the policy behind a vidman/openpi server (default: RUN_DIR's in-process)")
    p.add_argument("--api-key", default=None,
                   help=f"the server's API key (default: ${API_KEY_ENV}, which keeps it out of `ps`)")
    p.add_argument("--out", default=None, help="output directory (default: RUN_DIR/eval_libero; required without RUN_DIR)")
    p = command(ev, "offline", _cmd_eval_offline, "Octo's offline action metrics on held-out episodes")
    p.add_argument("run_dir", help="stage-2 run directory (writes RUN_DIR/offline.json)")
    p.add_argument("--data", nargs="+", default=None, help="datasets (default: the run's data)")
    p.add_argument("--episodes", type=_ints, default=None, help="episode indices (default: the run's held-out episodes)")
    _seed_arg(p, "seed of the policy's sampling")
    p.add_argument("--checkpoint", type=int, default=None, help="evaluate the kept checkpoint of this step (its EMA weights; default: the final model)")
    _config_arg(p)

    p = command(sub, "curves", _cmd_curves, "learning curves from kept checkpoints: success and offline xyz accuracy "
                                            "against steps and wall-clock")
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR (stage-2 or BC runs); runs sharing a label are averaged")
    p.add_argument("--out", required=True, help="directory for curves.json and curves.png (required)")
    p.add_argument("--closed-loop", action=argparse.BooleanOptionalAction, default=True,
                   help="also score closed-loop success at each checkpoint (the expensive part)")
    p.add_argument("--episodes-per-task", type=_positive, default=10, help="held-out episodes per task and checkpoint")
    _workers_arg(p)
    p.add_argument("--max-steps", type=_positive, default=300, help="episode step limit")
    p.add_argument("--every", type=_positive, default=1, help="score every N-th kept checkpoint (the last always)")
    p.add_argument("--points", type=_positive, default=None,
                   help="at most N evenly spaced checkpoints per run, the last included (default: all)")
    p.add_argument("--closed-loop-points", type=int, default=None,
                   help="closed loop only at the last checkpoint and K evenly spaced others (default: all)")

    p = command(sub, "report", _cmd_report, "one self-contained HTML page for a run")
    p.add_argument("run_dir", help="run directory (writes RUN_DIR/report/index.html)")
    p.add_argument("--compare", nargs="*", default=(), help="LABEL=RUN_DIR runs to show beside it (default: none)")
    p.add_argument("--curves", default=None, help="a `vidman curves --out` directory to show as learning curves (default: none)")

    p = command(sub, "serve", _cmd_serve, "openpi-compatible websocket policy server")
    p.add_argument("run_dir", help="stage-2 run directory (or its model/ directory)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=8000, help="port to listen on (0: any free port)")
    p.add_argument("--api-key", default=None,
                   help=f"require 'Authorization: Api-Key KEY' (default: ${API_KEY_ENV}, which keeps it out of `ps`)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host without an API key (anyone on the network can drive the robot)")
    p.add_argument("--state-range", type=float, default=10.0,
                   help="states beyond this multiple of the training statistics are out of range (0: no check)")
    p.add_argument("--out-of-range", default="warn", choices=["warn", "error"],
                   help="an out-of-range state: 'warnings' in the reply, or a failed request")

    p = command(sub, "export-lerobot", _cmd_export_lerobot,
                "a stage-2 or BC run as a LeRobot policy directory (lerobot-eval --policy.path=DIR)")
    p.add_argument("run_dir", help="stage-2 or BC run directory (or its model/ directory)")
    p.add_argument("--out", required=True, help="the LeRobot policy directory to write")
    return ap


def _leave_process_group() -> None:
    """Under torchrun, destroy the process group before the interpreter exits: 2-process runs that
    left it to interpreter exit sometimes aborted with "terminate called without an active exception"
    (tests/training/dist_worker.py shuts down the same way). torch is not imported for this."""
    dist = sys.modules.get("torch.distributed")  # only a command that imported torch can have a group
    if dist is not None and dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand. A user error (``vidman.errors.UserError``: a bad flag value, file, dataset
    or run directory) is one line on stderr and status 2; any other exception is a bug and keeps its
    traceback. A torch.distributed process group is destroyed on the way out, whatever the outcome."""
    try:
        a = parse_args(argv)
        a.func(a)
        return 0
    except UserError as e:
        if os.environ.get("VIDMAN_DEBUG"):
            raise
        print(f"error: {e}\n(set VIDMAN_DEBUG=1 for the traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: completed phases and the last checkpoint are kept; run the same command again to resume",
              file=sys.stderr)
        return 130
    finally:
        _leave_process_group()


if __name__ == "__main__":
    sys.exit(main())
