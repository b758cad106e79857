"""`vidman quickstart`, `ablate` (the pipelines), `serve` and `export-lerobot` (deployment)."""

from __future__ import annotations

import argparse

from vidman.cli.common import API_KEY_ENV, _api_key, _csv, _positive, _shift_args, _workers_arg, command
from vidman.errors import MissingInput
from vidman.pipelines.profiles import ABLATE_PROFILES, ARMS, PROFILES, EfficiencyConfig as E, Profile



def _cmd_quickstart(a) -> None:
    from vidman.pipelines.quickstart import quickstart

    quickstart(a.out, a.budget, workers=a.workers, baseline=a.baseline)

def _cmd_ablate(a) -> None:
    from vidman.pipelines.ablate import ablate

    ablate(a.out, a.budget, a.variants, a.seeds, workers=a.workers, first_seed=a.first_seed, shift_views=a.shift_views,
           shift_pad=a.shift_pad)

def _cmd_data_efficiency(a) -> None:
    from vidman.pipelines.efficiency import data_efficiency

    cfg = E(a.tasks, demos=a.demos, videos=a.videos, arms=a.arms, seeds=a.seeds, first_seed=a.first_seed,
                           stage1_steps=a.stage1_steps, stage2_steps=a.stage2_steps, eval_episodes=a.eval_episodes,
                           shift_views=a.shift_views, shift_pad=a.shift_pad, workers=a.workers)
    data_efficiency(a.out, cfg, adopt=a.adopt)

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


def add_pipeline_commands(sub) -> None:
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


    p = command(sub, "data-efficiency", _cmd_data_efficiency,
                "few labelled demos x many action-free videos: VidMan, co-training, VidMan-GPT, stage 2 from scratch, BC")
    p.add_argument("--out", required=True, help="study directory (required; re-run to resume or to add seeds)")
    p.add_argument("--tasks", type=_csv, required=True, help="target tasks, comma list (chosen before any VidMan run)")
    p.add_argument("--demos", type=_ints, default=E.demos, help="N: labelled demos a target task, comma list")
    p.add_argument("--videos", type=_ints, default=E.videos, help="M: action-free videos a target task, comma list")
    p.add_argument("--arms", type=_csv, default=ARMS, help=f"comma list of {', '.join(ARMS)} (default: all)")
    p.add_argument("--seeds", type=_positive, default=E.seeds, help="seeds of every arm")
    p.add_argument("--first-seed", type=int, default=0, help="offset of the first seed")
    p.add_argument("--stage1-steps", type=_positive, default=E.stage1_steps, help="stage-1 optimizer steps")
    p.add_argument("--stage2-steps", type=_positive, default=E.stage2_steps,
                   help="stage-2 optimizer steps of the VidMan arms (stage 2 from scratch: stage 1 + stage 2)")
    p.add_argument("--eval-episodes", type=_positive, default=E.eval_episodes, help="held-out episodes a task and seed")
    p.add_argument("--shift-views", type=int, default=E.shift_views, help="shifted views of every arm (0: none)")
    p.add_argument("--shift-pad", type=_positive, default=E.shift_pad, help="the most pixels a view moves each way")
    p.add_argument("--workers", type=_positive, default=E.workers, help="simulator processes")
    p.add_argument("--adopt", default=None, metavar="RESULTS_JSON",
                   help="an earlier study's results.json (same settings): its scored runs count as done here (default: none)")


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from None


def add_deploy_commands(sub) -> None:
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
