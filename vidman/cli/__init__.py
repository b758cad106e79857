"""The ``vidman`` command: argument parsing only; every subcommand calls one library function.

argparse rather than a typed-config CLI library: the subcommands are few and flat, and the
library-side functions carry the typed configs (``training.configs``, ``EvalConfig``,
``CollectConfig``, ``ServerConfig``). The subcommands live by concern: ``cli.data`` (dataset, collect,
convert), ``cli.train`` (train-vae, pretrain, finetune, train-bc), ``cli.evaluate`` (predict-video,
eval, curves, report), ``cli.run`` (quickstart, ablate, serve, export-lerobot); ``cli.common`` holds
what they share. Each subcommand's parser names its handler with ``set_defaults(func=...)``.
"""

from __future__ import annotations

import argparse
import os
import sys

from vidman.cli import data, evaluate, run, train
# the names tests and scripts reach as vidman.cli.X: the handlers (a parser's func) and their helpers
from vidman.cli.common import _api_key, _Help, _vae_home, load_config  # noqa: F401
from vidman.cli.data import _cmd_collect_metaworld, _cmd_convert_calvin, _cmd_dataset_info  # noqa: F401
from vidman.cli.evaluate import (_cmd_curves, _cmd_eval_calvin, _cmd_eval_libero, _cmd_eval_metaworld,  # noqa: F401
                                 _cmd_eval_offline, _cmd_predict_video, _cmd_report)
from vidman.cli.run import _cmd_ablate, _cmd_export_lerobot, _cmd_quickstart, _cmd_serve  # noqa: F401
from vidman.cli.train import _cmd_finetune, _cmd_pretrain, _cmd_train_bc, _cmd_train_vae, bc_config_of, config_of  # noqa: F401
from vidman.errors import InvalidInput, UserError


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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vidman", description="VidMan: robot policies from video diffusion models",
                                 formatter_class=_Help)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for add in (run.add_pipeline_commands, data.add_commands, train.add_commands, evaluate.add_commands,
                run.add_deploy_commands):  # the order of `vidman --help`
        add(sub)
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

