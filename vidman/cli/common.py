"""What every subcommand shares: argparse value types, the help formatter, the common options, --config
files, and the --data spec."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from vidman.config import WindowConfig
from vidman.data.spec import DataSpec
from vidman.errors import InvalidInput, MissingInput
from vidman.io import read_json
from vidman.training.configs import Stage1Config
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


CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"  # in a source checkout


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


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: X)" after an option's help, except where there is nothing to show (None,
    False, a positional) or the help already says what the default is."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or not action.option_strings:
            return text
        shown = ",".join(map(str, action.default)) if isinstance(action.default, (tuple, list)) else action.default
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


def _labelled(pairs, what: str) -> list[tuple[str, str]]:
    out = []
    for r in pairs:
        if "=" not in r:
            raise InvalidInput(f"{what}: {r!r} is not LABEL=RUN_DIR")
        out.append(tuple(r.split("=", 1)))
    return out


def _server_args(p: argparse.ArgumentParser, default_out: str) -> None:
    """--server, --api-key and --out of an evaluation that can drive a served policy."""
    p.add_argument("--server", default=None, help="ws://host:port: the policy behind a vidman/openpi server (default: RUN_DIR's in-process)")
    p.add_argument("--api-key", default=None,
                   help=f"the server's API key (default: ${API_KEY_ENV}, which keeps it out of `ps`)")
    p.add_argument("--out", default=None, help=f"output directory (default: RUN_DIR/{default_out}; required without RUN_DIR)")


def command(parent, name: str, func, help: str) -> argparse.ArgumentParser:
    """A subcommand parser whose handler is ``func`` (``set_defaults(func=...)``)."""
    p = parent.add_parser(name, help=help, description=help, formatter_class=_Help)
    p.set_defaults(func=func)
    return p
