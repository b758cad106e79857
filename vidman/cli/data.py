"""`vidman dataset info`, `vidman collect metaworld`, `vidman convert calvin`."""

from __future__ import annotations

from vidman.cli.common import (_csv, _default, _Help, _image_size_arg, _positive, _print_json, _seed_arg,
                               _workers_arg, command)
from vidman.data.calvin import CalvinConvertConfig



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


def add_commands(sub) -> None:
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
