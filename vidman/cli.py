"""The ``vidman`` command: argument parsing only; every subcommand calls one library function.

argparse rather than a typed-config CLI library: the subcommands are few and flat, and the
library-side functions carry the typed configs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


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


def _positive(s: str) -> int:
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (leave it out for the default), got {n}")
    return n


def _ints(s: str) -> list[int]:
    out = []
    for part in s.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _window_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("window (m history, n future frames every s steps, h-step chunk)")
    g.add_argument("--history", type=int, default=None, help="m history frames (default 2)")
    g.add_argument("--future", type=int, default=None, help="n future frames (default 2)")
    g.add_argument("--interval", type=int, default=None, help="s frame interval, in frames of the dataset (default 3)")
    g.add_argument("--chunk", type=int, default=None, help="h action-chunk length (default 10)")
    g.add_argument("--cameras", type=_csv, default=None,
                   help="cameras the video model sees, comma list of full keys or short names (default corner; "
                        "`vidman dataset info DATA` lists them)")


def _window(a, keys=("history", "future", "interval", "chunk", "cameras")) -> "object | None":
    from vidman.config import WindowConfig

    given = {k: getattr(a, k) for k in keys if getattr(a, k, None) is not None}
    return WindowConfig(**given) if given else None


def _train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tiny", help="tiny | small | paper (default tiny)")
    p.add_argument("--steps", type=_positive, default=None, help="optimizer steps (overrides the preset)")
    p.add_argument("--batch-size", type=_positive, default=None, help="global batch of an optimizer step, split over the processes (overrides the preset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=_positive, default=500, help="steps between checkpoints")
    p.add_argument("--text-encoder-path", default=None, help="local path / hub id of a CLIP or T5 text encoder")
    p.add_argument("--val-every", type=int, default=5, help="hold out every k-th episode per task (0: none)")
    p.add_argument("--latent-dtype", default="float32", choices=["float32", "float16"],
                   help="latent cache on disk (float16 halves it; batches are float32 either way)")
    p.add_argument("--grad-accum", type=_positive, default=None,
                   help="micro-batches per step: each process runs batch-size / (processes x grad-accum) at once")
    p.add_argument("--compile", action="store_true", help="train under torch.compile")
    p.add_argument("--fsdp", action="store_true",
                   help="multi-process runs: shard weights, gradients, optimizer state and EMA over the processes "
                        "(FSDP2, one unit per STDiT block) instead of copying them; checkpoints are unchanged")
    _config_arg(p)


def _vae_home(spec: str, root: str) -> Path:
    """Where train-vae puts a dataset's VAE by default: DATA/vae, or for a hub id (whose snapshot
    huggingface_hub owns) $VIDMAN_CACHE/vae/<org>--<name>."""
    if Path(spec).exists():
        return Path(root) / "vae"
    from vidman.data.latents import cache_root
    return cache_root() / "vae" / spec.split("@")[0].replace("/", "--")


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None,
                   help="JSON file of this command's option defaults, or a name under configs/ (e.g. paper/stage1); "
                        "flags given on the command line win")


CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"  # in a source checkout


def load_config(name_or_path: str) -> dict:
    """The "args" of a config file: a path, or a name such as ``paper/stage1`` under ``configs/``."""
    path = Path(name_or_path)
    if not path.exists():
        path = CONFIG_DIR / (name_or_path if name_or_path.endswith(".json") else f"{name_or_path}.json")
    if not path.exists():
        names = sorted(str(q.relative_to(CONFIG_DIR).with_suffix("")) for q in CONFIG_DIR.rglob("*.json")) if CONFIG_DIR.is_dir() else []
        raise FileNotFoundError(f"--config {name_or_path}: no such file, nor a config name (known: {names})")
    cfg = json.loads(path.read_text())
    if not isinstance(cfg, dict) or not isinstance(cfg.get("args"), dict):
        raise ValueError(f"{path}: a config is a JSON object with an \"args\" object of option names and values")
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
        raise ValueError(f"--config {a.config}: unknown option(s) {unknown} for `vidman {a.cmd}`")
    sub.set_defaults(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    return ap.parse_args(argv)


def _default_vae(a) -> str:
    if a.vae:
        return a.vae
    guess = _vae_home(a.data_specs[0], a.data[0])
    if not (guess / "vidman_vae.json").exists() and not (guess / "config.json").exists():
        sys.exit(f"error: no VAE at {guess}. Run `vidman train-vae --data {a.data[0]}` first, or pass --vae DIR "
                 "(a vidman VAE dir or a diffusers AutoencoderKL dir such as sd-vae-ft-ema).")
    return str(guess)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vidman", description="VidMan: robot policies from video diffusion models")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("quickstart", help="collect -> VAE -> stage 1 -> stage 2 -> eval -> report, on a CPU")
    p.add_argument("--out", default="vidman_quickstart", help="output directory (re-run to resume)")
    p.add_argument("--budget", default="quick", help="profile: smoke | quick (default, ~30 min CPU) | full | gpu")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--baseline", action="store_true",
                   help="also train and evaluate the no-video-pretraining variant for the same total steps")

    p = sub.add_parser("ablate", help="the paper's ablation table at a small budget")
    p.add_argument("--out", default="vidman_ablate")
    p.add_argument("--budget", default="ablate", help="profile (default ablate)")
    p.add_argument("--variants", type=_csv, default=None, help="comma list of variant names (default: all)")
    p.add_argument("--seeds", type=int, default=1, help="repeat each variant with this many seeds")
    p.add_argument("--first-seed", type=int, default=0,
                   help="offset of the first seed (run seeds in separate processes, e.g. --seeds 1 --first-seed 2)")
    p.add_argument("--workers", type=int, default=2)

    ds = sub.add_parser("dataset", help="dataset tools").add_subparsers(dest="dcmd", required=True)
    p = ds.add_parser("info", help="print episodes, frames, fps, features, tasks and stats")
    p.add_argument("root")

    col = sub.add_parser("collect", help="collect scripted-expert demonstrations").add_subparsers(dest="ccmd", required=True)
    p = col.add_parser("metaworld", help="Meta-World scripted experts -> LeRobot v3.0 dataset")
    p.add_argument("--tasks", default="mt10", help="mt10 | mt50 | comma list of task names")
    p.add_argument("--episodes-per-task", type=int, default=25)
    p.add_argument("--cameras", type=_csv, default=("corner", "gripperPOV"))
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=500)

    p = sub.add_parser("train-vae", help="train a small AutoencoderKL on a dataset's frames")
    p.add_argument("--data", required=True)
    p.add_argument("--out", default=None, help="default: DATA/vae")
    p.add_argument("--cameras", type=_csv, default=None, help="cameras whose frames to train on (default all)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=_positive, default=2000,
                   help="held-out PSNR on the quickstart's 64 px frames: 26.4 dB after 800, 29.2 after 2000, 30.8 after 4000")
    p.add_argument("--batch-size", type=_positive, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latent-channels", type=int, default=4, help="latent channels (more keep the same 8x8 grid)")
    p.add_argument("--block-out", type=_widths, default=None,
                   help="encoder widths, e.g. 8,16,32,64 (the default; n widths = 2^(n-1) downsampling); "
                        "8,16,32 gives 4x, 16x16 latents at 64 px, and stage 1 then uses patch 4 to keep the "
                        "preset's token grid")

    data_help = ("datasets: local dirs or hub ids (org/name[@revision]), each optionally :WEIGHT, e.g. "
                 "A:0.6 B:0.4 (the probability of drawing each dataset; default: frames uniformly); or one "
                 'mixture file MIX.json: {"datasets": [{"data": A, "weight": 0.6, "cameras": {"primary": KEY}}]}')
    p = sub.add_parser("pretrain", help="stage 1: video diffusion pretraining")
    p.add_argument("--data", nargs="+", required=True, help=data_help)
    p.add_argument("--out", required=True)
    p.add_argument("--vae", default=None, help="VAE dir (default DATA/vae from `vidman train-vae`)")
    p.add_argument("--loss-frames", default="future", choices=["future", "all"])
    p.add_argument("--prediction-type", default=None, choices=["epsilon", "v_prediction", "sample"],
                   help="what the STDiT predicts (default: the preset's; epsilon is the paper's)")
    p.add_argument("--residual", action=argparse.BooleanOptionalAction, default=None,
                   help="diffuse each future frame's change from the last history frame (default: the preset's)")
    _train_args(p)
    _window_args(p)

    p = sub.add_parser("finetune", help="stage 2: action fine-tuning (from --init, or from scratch)")
    p.add_argument("--data", nargs="+", required=True, help=data_help)
    p.add_argument("--out", required=True)
    p.add_argument("--init", default=None, help="stage-1 RUN_DIR (omit for 'no video pretraining')")
    p.add_argument("--vae", default=None, help="VAE dir when training from scratch (default DATA/vae)")
    p.add_argument("--variant", default="adapter", choices=["adapter", "no_adapter", "cotrain"])
    p.add_argument("--future-input", default="noise", choices=["noise", "zeros", "clean"])
    p.add_argument("--freeze-backbone", action="store_true")
    p.add_argument("--gate-init", type=float, default=None,
                   help="adapter gate init (default: the preset's, 6 = open as the released code; 0 = Flamingo's closed gate)")
    p.add_argument("--schedule", default=None, choices=["constant", "inverse_sqrt", "cosine"],
                   help="stage-2 LR after warm-up (default: the preset's; tiny/small constant, paper inverse_sqrt)")
    p.add_argument("--head-state", action=argparse.BooleanOptionalAction, default=True,
                   help="feed proprioception to the action head as a token, besides the adapters (released code)")
    p.add_argument("--wrist-history", action="store_true",
                   help="wrist-camera tokens of the m history frames too, not only of the current frame")
    p.add_argument("--keep-checkpoints", type=_positive, default=2,
                   help="checkpoints to keep (more for learning curves: `vidman eval ... --checkpoint STEP`)")
    p.add_argument("--wrist-cameras", type=_csv, default=None, help="extra stage-2 cameras (full keys or short names), e.g. gripperPOV")
    p.add_argument("--head-prediction", default="sample", choices=["sample", "epsilon"])
    _train_args(p)
    _window_args(p)

    p = sub.add_parser("predict-video", help="sample future frames with a stage-1 run; PNG grid + PSNR/SSIM")
    p.add_argument("run_dir")
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", type=_ints, default=None, help="episode indices, e.g. 0,4,8-9 (default: held-out)")
    p.add_argument("--samples", type=int, default=8, help="windows to predict")
    p.add_argument("--steps", type=int, default=50, help="DDIM steps")
    p.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance scale")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="default RUN_DIR/video_pred")
    p.add_argument("--fid-weights", default=None, help="TorchScript Inception feature extractor for FID")
    p.add_argument("--fvd-weights", default=None, help="TorchScript I3D feature extractor for FVD")

    ev = sub.add_parser("eval", help="evaluation").add_subparsers(dest="ecmd", required=True)
    p = ev.add_parser("metaworld", help="closed-loop success on held-out Meta-World configurations")
    p.add_argument("run_dir", nargs="?", default=None)
    p.add_argument("--tasks", default=None, help="default: the tasks the policy was trained on")
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--videos-per-task", type=int, default=2)
    p.add_argument("--server", default=None, help="ws://host:port: evaluate the policy behind a vidman/openpi server")
    p.add_argument("--api-key", default=os.environ.get("VIDMAN_API_KEY"),
                   help="the server's API key (default $VIDMAN_API_KEY, which keeps it out of `ps`)")
    p.add_argument("--out", default=None, help="default RUN_DIR/eval")
    p.add_argument("--checkpoint", type=int, default=None,
                   help="evaluate the kept checkpoint of this step (its EMA weights) instead of the final model; "
                        "results go to RUN_DIR/curve/step-XXXXXXX")
    p = ev.add_parser("offline", help="Octo's offline action metrics on held-out episodes")
    p.add_argument("run_dir")
    p.add_argument("--data", nargs="+", default=None, help="default: the run's data")
    p.add_argument("--episodes", type=_ints, default=None, help="default: the run's held-out episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", type=int, default=None, help="as for `eval metaworld`")
    _config_arg(p)

    p = sub.add_parser("curves", help="learning curves from kept checkpoints: success and offline xyz accuracy "
                                      "against steps and wall-clock")
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR (stage-2 or BC runs); runs sharing a label are averaged")
    p.add_argument("--out", required=True, help="directory for curves.json and curves.png")
    p.add_argument("--closed-loop", action=argparse.BooleanOptionalAction, default=True,
                   help="also score closed-loop success at each checkpoint (the expensive part)")
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--every", type=int, default=1, help="score every N-th kept checkpoint (the last always)")
    p.add_argument("--points", type=int, default=None, help="at most N evenly spaced checkpoints per run (the last included)")
    p.add_argument("--closed-loop-points", type=int, default=None,
                   help="closed loop only at the last checkpoint and K evenly spaced others (default: all)")

    p = sub.add_parser("report", help="one self-contained HTML page for a run")
    p.add_argument("run_dir")
    p.add_argument("--compare", nargs="*", default=(), help="LABEL=RUN_DIR runs to show beside it")
    p.add_argument("--curves", default=None, help="a `vidman curves --out` directory to show as learning curves")

    p = sub.add_parser("serve", help="openpi-compatible websocket policy server")
    p.add_argument("run_dir")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key", default=os.environ.get("VIDMAN_API_KEY"),
                   help="require 'Authorization: Api-Key KEY' (default $VIDMAN_API_KEY, which keeps it out of `ps`)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host without an API key (anyone on the network can drive the robot)")
    p.add_argument("--state-range", type=float, default=10.0,
                   help="states beyond this multiple of the training statistics are out of range (0: no check)")
    p.add_argument("--out-of-range", default="warn", choices=["warn", "error"],
                   help="an out-of-range state: 'warnings' in the reply, or a failed request")
    return ap


def main(argv: list[str] | None = None) -> int:
    try:
        a = parse_args(argv)
        return _run(a)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        if os.environ.get("VIDMAN_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {type(e).__name__}: {msg}\n(set VIDMAN_DEBUG=1 for the traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: completed phases and the last checkpoint are kept; run the same command again to resume",
              file=sys.stderr)
        return 130


def _data_specs(specs: list[str]) -> tuple[list[str], list[float] | None]:
    """``--data`` entries as local paths plus optional weights: ``DIR``, ``org/name[@rev]`` (a hub
    dataset, resolved through the hub cache), each optionally ``:WEIGHT``. Weights go all or none."""
    from vidman.data.hub import resolve_dataset

    roots, weights = [], []
    for spec in specs:
        head, sep, tail = spec.rpartition(":")
        try:
            w = float(tail) if sep and head else None
        except ValueError:
            w = None
        roots.append(str(resolve_dataset(head if w is not None else spec)))
        weights.append(w)
    if all(w is None for w in weights):
        return roots, None
    if any(w is None for w in weights):
        raise ValueError(f"--data: give a weight to every dataset or to none (DIR:0.6 DIR2:0.4), got {specs}")
    return roots, weights


def _mixture_file(path: str) -> tuple[list[str], list[str], list[float] | None, list[dict], list[dict | None]]:
    """A mixture file: {"datasets": [{"data": DIR or org/name, "weight": 0.6, "cameras": {ROLE: KEY},
    "gripper": {"index": 6, "open": 1.0, "closed": 0.0}}]}. Returns (specs, roots, weights, camera maps, grippers)."""
    try:
        entries = json.loads(Path(path).read_text())["datasets"]
        specs = [str(e["data"]) for e in entries]
        weights = [e.get("weight") for e in entries]
        maps = [dict(e.get("cameras") or {}) for e in entries]
        grippers = [dict(e["gripper"]) if e.get("gripper") else None for e in entries]
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: a mixture file is {{\"datasets\": [{{\"data\": DIR, \"weight\": W, \"cameras\": "
                         f"{{ROLE: KEY}}}}, ...]}} ({type(e).__name__}: {e})") from None
    if any(w is None for w in weights) and not all(w is None for w in weights):
        raise ValueError(f"{path}: give a weight to every dataset or to none")
    roots, _ = _data_specs(specs)
    if any(grippers) and weights[0] is None:
        raise ValueError(f"{path}: gripper conventions apply to a weighted mixture (each dataset its own statistics)")
    return specs, roots, (None if weights[0] is None else [float(w) for w in weights]), maps, grippers


def _run(a) -> int:
    weights, maps, grippers = None, None, None
    if getattr(a, "data", None) is not None:
        a.data_specs = a.data if isinstance(a.data, list) else [a.data]
        if len(a.data_specs) == 1 and a.data_specs[0].endswith(".json") and Path(a.data_specs[0]).is_file():
            if a.cmd not in ("pretrain", "finetune"):
                raise ValueError(f"a mixture file is for pretrain and finetune; {a.cmd} takes a dataset")
            a.data_specs, roots, weights, maps, grippers = _mixture_file(a.data_specs[0])
        else:
            roots, weights = _data_specs(a.data_specs)
            if weights is not None:  # the specs as given, without their weights
                a.data_specs = [x.rpartition(":")[0] for x in a.data_specs]
        if weights is not None and a.cmd not in ("pretrain", "finetune"):
            raise ValueError(f"--data weights are for pretrain and finetune; {a.cmd} takes plain datasets")
        a.data = roots if isinstance(a.data, list) else roots[0]
    if a.cmd == "dataset":
        from vidman.data.hub import resolve_dataset
        from vidman.data.info import dataset_info

        print(dataset_info(resolve_dataset(a.root)))
    elif a.cmd == "collect":
        from vidman.sim.collect import collect_metaworld
        from vidman.sim.metaworld import resolve_tasks

        summary = collect_metaworld(resolve_tasks(a.tasks), a.episodes_per_task, a.cameras, a.size, a.seed, a.out,
                                    workers=a.workers, max_steps=a.max_steps)
        print(json.dumps(summary, indent=2, default=str))
    elif a.cmd == "train-vae":
        from vidman.pipelines.steps import train_vae_on_dataset
        from vidman.training.configs import VAETrainConfig

        cfg = VAETrainConfig.resolve(image_size=a.image_size, steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed,
                                     latent_channels=a.latent_channels, block_out_channels=a.block_out, cameras=a.cameras)
        print(json.dumps(train_vae_on_dataset(a.data, a.out or str(_vae_home(a.data_specs[0], a.data)), cfg), indent=2))
    elif a.cmd == "pretrain":
        from vidman.training.configs import Stage1Config
        from vidman.training.stages import pretrain

        cfg = Stage1Config.resolve(a.preset, steps=a.steps, batch_size=a.batch_size, seed=a.seed, window=_window(a),
                                   loss_frames=a.loss_frames, text_encoder_path=a.text_encoder_path, val_every=a.val_every,
                                   ckpt_every=a.ckpt_every, prediction_type=a.prediction_type, residual=a.residual,
                                   latent_dtype=a.latent_dtype, grad_accum=a.grad_accum, compile=a.compile, fsdp=a.fsdp)
        pretrain(a.data, a.out, cfg, vae=_default_vae(a), weights=weights, camera_maps=maps)
        print(f"stage-1 model: {Path(a.out) / 'model'}")
    elif a.cmd == "finetune":
        from vidman.training.configs import Stage2Config
        from vidman.training.stages import finetune

        cfg = Stage2Config.resolve(a.preset, **{k: getattr(a, k) for k in (
            "steps", "batch_size", "seed", "history", "future", "interval", "chunk", "cameras", "wrist_cameras", "variant",
            "future_input", "freeze_backbone", "gate_init", "text_encoder_path", "val_every", "head_prediction", "ckpt_every",
            "schedule", "head_state", "keep_checkpoints", "wrist_history", "latent_dtype", "grad_accum", "compile", "fsdp")})
        finetune(a.data, a.out, cfg, init=a.init, vae=None if a.init else _default_vae(a), weights=weights, camera_maps=maps,
                 grippers=grippers if grippers and any(grippers) else None)
        print(f"policy: {Path(a.out) / 'model'}")
    elif a.cmd == "predict-video":
        from vidman.evaluation.runs import predict_video

        print(json.dumps(predict_video(a.run_dir, a.data, a.episodes, a.samples, a.steps, a.guidance, a.seed, a.out,
                                       a.fid_weights, a.fvd_weights), indent=2))
    elif a.cmd == "eval" and a.ecmd == "metaworld":
        from vidman.evaluation.runs import eval_metaworld
        from vidman.pipelines.steps import checkpoint_run

        if a.checkpoint is not None:
            a.run_dir = str(checkpoint_run(a.run_dir, a.checkpoint))
        res = eval_metaworld(a.run_dir, a.tasks, a.episodes_per_task, a.seed, a.workers, a.max_steps,
                             a.videos_per_task, a.server, a.api_key, a.out)
        print(json.dumps({"tasks": res["tasks"], "mean_success": res["mean_success"], **({"groups": res["groups"]} if "groups" in res else {})}, indent=2))
    elif a.cmd == "eval" and a.ecmd == "offline":
        from vidman.evaluation.runs import eval_offline
        from vidman.pipelines.steps import checkpoint_run

        if a.checkpoint is not None:
            a.run_dir = str(checkpoint_run(a.run_dir, a.checkpoint))
        print(json.dumps(eval_offline(a.run_dir, a.data, a.episodes, a.seed), indent=2))
    elif a.cmd == "curves":
        from vidman.pipelines.curves import learning_curves

        runs = []
        for r in a.runs:
            if "=" not in r:
                raise ValueError(f"curves: {r!r} is not LABEL=RUN_DIR")
            runs.append(tuple(r.split("=", 1)))
        res = learning_curves(runs, a.out, a.closed_loop, a.episodes_per_task, a.workers, a.max_steps, a.every,
                              a.closed_loop_points, a.points)
        print(json.dumps(res["curves"], indent=2))
        print(f"figure: {Path(a.out) / 'curves.png'}")
    elif a.cmd == "report":
        from vidman.evaluation.report import build_report

        compare = dict(c.split("=", 1) for c in a.compare) if a.compare else None
        print(build_report(a.run_dir, compare=compare, curves=a.curves))
    elif a.cmd == "serve":
        from vidman.serving.server import serve

        serve(a.run_dir, host=a.host, port=a.port, api_key=a.api_key, insecure=a.insecure, state_range=a.state_range,
              out_of_range=a.out_of_range)
    elif a.cmd == "quickstart":
        from vidman.pipelines.quickstart import quickstart

        quickstart(a.out, a.budget, workers=a.workers, baseline=a.baseline)
    elif a.cmd == "ablate":
        from vidman.pipelines.ablate import ablate

        ablate(a.out, a.budget, a.variants, a.seeds, workers=a.workers, first_seed=a.first_seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
