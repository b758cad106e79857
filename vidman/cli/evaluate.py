"""`vidman predict-video`, `eval metaworld|offline|calvin|libero`, `curves`, `report`."""

from __future__ import annotations

import argparse
from pathlib import Path

from vidman.cli.common import (API_KEY_ENV, _api_key, _config_arg, _csv, _default, _Help, _ints, _labelled,
                               _nonnegative, _positive, _print_json, _resolve_data, _seed_arg, _server_args,
                               _workers_arg, command)
from vidman.evaluation.calvin import CalvinEvalConfig
from vidman.evaluation.libero import LiberoEvalConfig



def _cmd_predict_video(a) -> None:
    from vidman.evaluation.runs import PredictConfig, predict_video

    _resolve_data(a)
    cfg = PredictConfig(a.episodes, a.samples, a.steps, a.guidance, a.seed, a.out, a.fid_weights, a.fvd_weights)
    _print_json(predict_video(a.run_dir, a.data, cfg))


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


def add_commands(sub) -> None:
    # long only as a flat list of option declarations, one add_argument each; no logic lives here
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
    _server_args(p, "eval_calvin")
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
    _server_args(p, "eval_libero")
    p = command(ev, "offline", _cmd_eval_offline, "Octo's offline action metrics on held-out episodes")
    p.add_argument("run_dir", help="stage-2 run directory (writes RUN_DIR/offline.)")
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
