"""The ``vidman`` command line: the README's examples parse to the intended configs, every option
has help, bad values fail with one clear line, and only user errors are turned into that line."""
import argparse
import json
import re
import shlex
from pathlib import Path

import pytest

from vidman import cli
from vidman.cli import build_parser, config_of
from vidman.errors import InvalidInput
from vidman.training.configs import Stage2Config

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs" / "guide").glob("*.md"))]  # what a user copies commands from


def readme_commands() -> list[str]:
    """The `vidman ...` lines of the README's and the guides' ```bash blocks (comments and anything after
    `&&` dropped), each once, in order."""
    blocks = [b for f in DOCS for b in re.findall(r"```bash\n(.*?)```", f.read_text(), re.S)]
    lines = [line.split("  #")[0].split(" && ")[0].strip() for b in blocks for line in b.splitlines()
             if line.startswith("vidman ")]
    return list(dict.fromkeys(lines))


# What each example means: its handler and the settings it resolves to (the rest are defaults).
README_EXPECTED = {
    "vidman dataset info DS": ("_cmd_dataset_info", {"root": "DS"}),
    "vidman train-vae --data DS": ("_cmd_train_vae", {"steps": 2000, "cameras": None, "out": None}),
    "vidman pretrain --data DS --out s1 --cameras image":
        ("_cmd_pretrain", {"steps": 1500, "window": {"history": 2, "interval": 3, "cameras": ("image",), "chunk": 10}}),
    "vidman finetune --data DS --out s2 --init s1 --wrist-cameras wrist":
        ("_cmd_finetune", {"steps": 1500, "lr": 3e-4, "schedule": "constant", "gate_init": 6.0, "chunk": None,
                           "wrist_cameras": ("wrist",), "history": None, "interval": None, "cameras": None, "init": "s1"}),
    "vidman train-bc --data DS --out bc --steps 10000 --shift-views 8":
        ("_cmd_train_bc", {"steps": 10000, "shift_views": 8, "out": "bc"}),
    "vidman export-lerobot RUN --out DIR": ("_cmd_export_lerobot", {"run_dir": "RUN", "out": "DIR"}),
    "vidman convert calvin task_ABC_D/training --out calvin_abc --all-frames-video calvin_abc_video":
        ("_cmd_convert_calvin", {"split": "task_ABC_D/training", "out": "calvin_abc", "all_frames_video": "calvin_abc_video",
                                 "cameras": ("rgb_static", "rgb_gripper"), "max_episode_frames": 1000, "limit": None}),
    "vidman eval calvin RUN --calvin-data task_ABC_D --camera-map primary=rgb_static":
        ("_cmd_eval_calvin", {"run_dir": "RUN", "calvin_data": "task_ABC_D", "camera_map": ("primary=rgb_static",),
                              "sequences": 1000, "ep_len": 360, "videos": 5, "server": None}),
    "vidman train-bc --data IPEC-COMMUNITY/libero_spatial_no_noops_lerobot --out bc_libero --steps 20000 --cameras image "
    "--wrist-cameras wrist_image":
        ("_cmd_train_bc", {"data": ["IPEC-COMMUNITY/libero_spatial_no_noops_lerobot"], "steps": 20000, "cameras": ("image",),
                           "wrist_cameras": ("wrist_image",)}),
    "vidman eval libero RUN --suites libero_spatial,libero_object,libero_goal,libero_10 --episodes-per-task 50":
        ("_cmd_eval_libero", {"run_dir": "RUN", "episodes_per_task": 50, "task_ids": None, "max_steps": None,
                              "suites": ("libero_spatial", "libero_object", "libero_goal", "libero_10")}),
    "vidman pretrain --data DS --out s1 --cameras image --interval 2":
        ("_cmd_pretrain", {"steps": 1500, "window": {"history": 2, "interval": 2, "cameras": ("image",), "chunk": 10}}),
    "vidman finetune --data DS --out s2 --init s1 --wrist-cameras wrist --chunk 4":
        ("_cmd_finetune", {"steps": 1500, "lr": 3e-4, "schedule": "constant", "gate_init": 6.0, "chunk": 4,
                           "wrist_cameras": ("wrist",), "history": None, "interval": None, "cameras": None, "init": "s1"}),
    "vidman eval offline s2": ("_cmd_eval_offline", {"run_dir": "s2", "seed": 0}),
    "vidman serve s2": ("_cmd_serve", {"run_dir": "s2", "host": "127.0.0.1", "port": 8000}),
    "vidman dataset info footage/videos.jsonl": ("_cmd_dataset_info", {"root": "footage/videos.jsonl"}),
    "vidman train-vae --data footage/videos.jsonl": ("_cmd_train_vae", {"steps": 2000, "out": None}),
    "vidman pretrain --data footage/videos.jsonl --out s1":
        ("_cmd_pretrain", {"data": ["footage/videos.jsonl"], "steps": 1500, "window": {"cameras": ("corner",)}}),
    "vidman pretrain --data footage/videos.jsonl:0.3 DS:0.7 --out s1 --cameras image --vae footage/vae":
        ("_cmd_pretrain", {"data": ["footage/videos.jsonl:0.3", "DS:0.7"], "vae": "footage/vae",
                           "window": {"cameras": ("image",)}}),
    "vidman collect metaworld --tasks mt50 --episodes-per-task 5 --cameras corner --video-only --out mw_videos":
        ("_cmd_collect_metaworld", {"tasks": "mt50", "episodes_per_task": 5, "cameras": ("corner",),
                                    "video_only": True, "out": "mw_videos"}),
    "vidman finetune --data DS --out s2 --init s1 --variant cotrain --cotrain-data mw_videos footage/videos.jsonl":
        ("_cmd_finetune", {"variant": "cotrain", "cotrain_data": ["mw_videos", "footage/videos.jsonl"], "init": "s1"}),
    "vidman pretrain --data DS --out s1 --cameras front":
        ("_cmd_pretrain", {"steps": 1500, "window": {"cameras": ("front",)}}),
    "vidman serve vidman_quickstart/stage2 --host 127.0.0.1 --port 8000":
        ("_cmd_serve", {"run_dir": "vidman_quickstart/stage2", "host": "127.0.0.1", "port": 8000}),
    "vidman eval metaworld vidman_quickstart/stage2 --server ws://127.0.0.1:8000":
        ("_cmd_eval_metaworld", {"run_dir": "vidman_quickstart/stage2", "server": "ws://127.0.0.1:8000"}),
}


def test_the_readme_has_the_examples_this_test_knows():
    assert readme_commands() == list(README_EXPECTED), "a README example changed: say here what it should resolve to"


@pytest.mark.parametrize("line", list(README_EXPECTED))
def test_each_readme_example_parses_to_its_handler_and_settings(line):
    func, want = README_EXPECTED[line]
    a = build_parser().parse_args(shlex.split(line)[1:])
    assert a.func is getattr(cli, func)
    cfg = config_of(a) if a.cmd in ("pretrain", "finetune", "train-vae") else None
    for key, value in want.items():
        if key == "window":
            assert {k: getattr(cfg.window, k) for k in value} == value
        else:
            got = getattr(cfg, key) if cfg is not None and hasattr(cfg, key) else getattr(a, key)
            assert got == value, (key, got)


def _subparsers(p: argparse.ArgumentParser, path=()):
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, p
    for s in subs:
        for name, child in s.choices.items():
            yield from _subparsers(child, (*path, name))


SUBCOMMANDS = [path for path, _ in _subparsers(build_parser())]


def test_every_subcommand_is_listed_and_dispatches():
    assert {" ".join(p) for p in SUBCOMMANDS} == {
        "quickstart", "ablate", "dataset info", "collect metaworld", "train-vae", "pretrain", "finetune", "predict-video",
        "eval metaworld", "eval offline", "curves", "report", "serve", "train-bc", "export-lerobot",
        "convert calvin", "eval calvin", "eval libero", "data-efficiency"}
    for path, p in _subparsers(build_parser()):
        assert callable(p.get_default("func")), path


def test_the_cli_guide_lists_every_subcommand():
    guide = (Path(__file__).resolve().parents[1] / "docs" / "guide" / "cli.md").read_text()
    missing = [" ".join(p) for p in SUBCOMMANDS if f"| `vidman {' '.join(p)}" not in guide]
    assert not missing, f"docs/guide/cli.md has no row for: {missing}"


@pytest.mark.parametrize("path", SUBCOMMANDS, ids=" ".join)
def test_help_of_every_subcommand_explains_every_option_and_shows_defaults(path, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([*path, "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    p = dict(_subparsers(build_parser()))[path]
    for action in p._actions:
        if action.help == argparse.SUPPRESS or isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"vidman {' '.join(path)}: {action.option_strings or action.dest} has no help"
        name = action.option_strings[0] if action.option_strings else action.dest
        assert name in text
        shown = p.formatter_class(prog="vidman")._get_help_string(action)
        if action.option_strings and action.default not in (None, False):
            assert "default" in shown, f"vidman {' '.join(path)} {name}: the default ({action.default!r}) is not shown"
        if action.default is None and action.option_strings:  # what "not given" means is said in words
            assert "default" in shown or "required" in shown or action.required, f"vidman {' '.join(path)} {name}"


def test_preset_and_budget_take_only_known_names(capsys):
    for argv, needle in ((["pretrain", "--data", "d", "--out", "o", "--preset", "huge"], "invalid choice: 'huge'"),
                         (["quickstart", "--budget", "ablate"], "invalid choice: 'ablate'"),
                         (["ablate", "--budget", "nope"], "invalid choice: 'nope'")):
        with pytest.raises(SystemExit):
            build_parser().parse_args(argv)
        assert needle in capsys.readouterr().err
    assert build_parser().parse_args(["ablate", "--budget", "quick"]).budget == "quick"  # the quickstart's are accepted


@pytest.mark.parametrize("cmd", ["pretrain", "finetune"])
@pytest.mark.parametrize("flag, value", [("--steps", "0"), ("--batch-size", "0"), ("--steps", "-5"), ("--ckpt-every", "0")])
def test_zero_and_negative_counts_are_errors_and_unset_is_none(cmd, flag, value, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([cmd, "--data", "d", "--out", "o", flag, value])
    assert f"argument {flag}: must be a positive integer" in capsys.readouterr().err
    a = build_parser().parse_args([cmd, "--data", "d", "--out", "o"])
    assert a.steps is None and a.batch_size is None


@pytest.mark.parametrize("argv, needle", [
    (["train-vae", "--data", "d", "--block-out", "8,x"], "expected comma-separated channel widths such as 8,16,32,64, got '8,x'"),
    (["train-vae", "--data", "d", "--lr", "fast"], "argument --lr: invalid float value: 'fast'"),
    (["finetune", "--data", "d", "--out", "o", "--variant", "big"], "argument --variant: invalid choice: 'big'"),
    (["eval", "metaworld", "--episodes-per-task", "0"], "argument --episodes-per-task: must be a positive integer"),
])
def test_bad_values_are_one_clear_line_from_the_parser(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2 and needle in capsys.readouterr().err


def test_training_settings_resolve_once_with_the_presets_values():
    a = build_parser().parse_args(["finetune", "--data", "d", "--out", "o", "--preset", "paper", "--gate-init", "0"])
    cfg = config_of(a)
    assert (cfg.steps, cfg.lr, cfg.schedule, cfg.warmup_steps, cfg.warmup, cfg.gate_init) == (300_000, 1e-4, "inverse_sqrt", 1000, 1000, 0.0)
    cfg = config_of(build_parser().parse_args(["pretrain", "--data", "d", "--out", "o", "--preset", "paper", "--residual"]))
    assert (cfg.prediction_type, cfg.residual, cfg.lr, cfg.batch_size) == ("epsilon", True, 2e-5, 384)
    with pytest.raises(TypeError, match="Stage2Config has no setting"):
        Stage2Config.resolve("tiny", stepz=3)


def test_the_frame_size_is_image_size_everywhere_and_size_still_works(capsys):
    ap = build_parser()
    assert ap.parse_args(["collect", "metaworld", "--out", "o", "--image-size", "64"]).image_size == 64
    assert ap.parse_args(["collect", "metaworld", "--out", "o"]).image_size == 128
    assert ap.parse_args(["collect", "metaworld", "--out", "o", "--size", "32"]).image_size == 32
    assert "--size is deprecated; use --image-size" in capsys.readouterr().err
    assert ap.parse_args(["train-vae", "--data", "d", "--image-size", "32"]).image_size == 32
    with pytest.raises(SystemExit):
        ap.parse_args(["collect", "metaworld", "--help"])
    assert "--size" not in capsys.readouterr().out.replace("--image-size", "")  # hidden


def test_main_turns_user_errors_into_one_line_and_keeps_the_traceback_of_bugs(monkeypatch, tmp_path, capsys):
    from vidman.evaluation import report

    assert cli.main(["pretrain", "--data", f"{tmp_path}:0.5", str(tmp_path), "--out", "o"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --data: give a weight to every dataset or to none") and len(err.splitlines()) == 2
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "run directory not found" in capsys.readouterr().err

    def bug(*a, **k):
        raise KeyError("a library bug")

    monkeypatch.setattr(report, "build_report", bug)
    with pytest.raises(KeyError, match="a library bug"):
        cli.main(["report", str(tmp_path)])

    def user(*a, **k):
        raise InvalidInput("bad.json: no 'tasks'")

    monkeypatch.setattr(report, "build_report", user)
    assert cli.main(["report", str(tmp_path)]) == 2
    monkeypatch.setenv("VIDMAN_DEBUG", "1")
    with pytest.raises(InvalidInput):
        cli.main(["report", str(tmp_path)])


def _one_line_error(argv, capsys) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.splitlines()[1:] == ["(set VIDMAN_DEBUG=1 for the traceback)"], err
    return err


def test_a_bad_model_directory_is_one_line(tmp_path, capsys):
    """load_policy's faults in the user's model directory (no config.json, an unknown policy type) and a
    malformed run.json are user errors, not tracebacks."""
    run = tmp_path / "run"
    (run / "model").mkdir(parents=True)
    (run / "run.json").write_text('{"stage": "stage2", "data": []}')
    err = _one_line_error(["serve", str(run), "--insecure"], capsys)
    assert f"{run / 'model' / 'config.json'}: not a policy directory (no config.json)" in err
    (run / "model" / "config.json").write_text('{"policy_type": "transformer"}')
    for argv in (["serve", str(run), "--insecure"], ["eval", "offline", str(run)]):
        assert "not a saved policy (policy_type 'transformer'" in _one_line_error(argv, capsys)
    (run / "run.json").write_text("{not json")
    assert f"{run / 'run.json'}: cannot read JSON" in _one_line_error(["eval", "offline", str(run)], capsys)


def test_a_bad_dataset_path_is_one_line(tmp_path, capsys):
    missing = tmp_path / "no_such_dataset"
    for argv in (["dataset", "info", str(missing)], ["train-vae", "--data", str(missing)],
                 ["pretrain", "--data", str(missing), "--out", str(tmp_path / "s1"), "--vae", str(tmp_path / "vae")]):
        assert f"{missing}: no such dataset directory" in _one_line_error(argv, capsys)
    # a run whose dataset has no Meta-World collection record cannot say which configurations are held out
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"stage": "stage2", "data": [str(tmp_path)]}))
    err = _one_line_error(["eval", "metaworld", str(run)], capsys)
    assert "vidman_collection.json not found" in err and "was not written by collect_metaworld" in err


@pytest.mark.parametrize("outcome", ["done", "user error"])
def test_main_destroys_the_process_group_it_ran_in(monkeypatch, tmp_path, outcome):
    """Under torchrun the process group ends with the command (an abort at exit was seen without it)."""
    import torch.distributed as dist

    from vidman.evaluation import report

    def build(*a, **k):
        if outcome == "user error":
            raise InvalidInput("bad run")
        return "report.html"

    monkeypatch.setattr(report, "build_report", build)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        assert cli.main(["report", str(tmp_path)]) == (0 if outcome == "done" else 2)
        assert not dist.is_initialized()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
