"""`vidman quickstart`, `ablate` (the pipelines), `serve` and `export-lerobot` (deployment)."""

from __future__ import annotations

from vidman.cli.common import API_KEY_ENV, _api_key, _csv, _positive, _shift_args, _workers_arg, command
from vidman.errors import MissingInput
from vidman.pipelines.profiles import ABLATE_PROFILES, PROFILES, Profile



def _cmd_quickstart(a) -> None:
    from vidman.pipelines.quickstart import quickstart

    quickstart(a.out, a.budget, workers=a.workers, baseline=a.baseline)

def _cmd_ablate(a) -> None:
    from vidman.pipelines.ablate import ablate

    ablate(a.out, a.budget, a.variants, a.seeds, workers=a.workers, first_seed=a.first_seed, shift_views=a.shift_views,
           shift_pad=a.shift_pad)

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
