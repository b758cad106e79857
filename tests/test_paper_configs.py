"""configs/paper: the paper's runs by name, with the paper's numbers (docs/METHOD.md)."""
import subprocess
from pathlib import Path

import pytest

from vidman import cli
from vidman.training.presets import run_preset

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "paper"


def test_stage1_config_by_name_carries_the_papers_numbers_and_flags_win():
    a = cli.parse_args(["pretrain", "--config", "paper/stage1", "--data", "d", "--out", "o"])
    assert (a.preset, a.steps, a.batch_size, a.grad_accum) == ("paper", 100_000, 384, 1)
    assert (a.history, a.future, a.interval, a.prediction_type, a.residual) == (2, 2, 3, "epsilon", False)
    p = run_preset(a.preset)
    assert (p.stage1_lr, p.dropout, p.stage2_lr, p.stage2_schedule) == (2e-5, 0.1, 1e-4, "inverse_sqrt")
    assert p.stdit_overrides["grad_checkpointing"] and p.image_size == 256 and p.text_encoder == "t5"
    a = cli.parse_args(["pretrain", "--config", str(CONFIGS / "stage1.json"), "--data", "d", "--out", "o",
                        "--steps", "7", "--grad-accum", "4"])
    assert (a.steps, a.grad_accum, a.batch_size) == (7, 4, 384)


def test_stage2_and_offline_configs():
    a = cli.parse_args(["finetune", "--config", "paper/stage2", "--data", "d", "--out", "o", "--init", "s1"])
    assert (a.steps, a.batch_size, a.grad_accum, a.chunk, a.schedule) == (300_000, 1440, 5, 12, "inverse_sqrt")
    assert (a.variant, a.future_input, a.freeze_backbone) == ("adapter", "noise", False)
    a = cli.parse_args(["eval", "offline", "run", "--config", "paper/offline_eval"])
    assert a.seed == 0


def test_a_config_with_an_unknown_option_or_name_is_refused(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"args": {"stepz": 3}}')
    with pytest.raises(ValueError, match="stepz"):
        cli.parse_args(["pretrain", "--config", str(bad), "--data", "d", "--out", "o"])
    with pytest.raises(FileNotFoundError, match="paper/stage1"):
        cli.parse_args(["pretrain", "--config", "paper/stage3", "--data", "d", "--out", "o"])
    assert cli.main(["pretrain", "--config", "nope", "--data", "d", "--out", "o"]) == 2


def test_the_cli_passes_grad_accum_compile_and_fsdp_to_the_stage(monkeypatch, tmp_path):
    import vidman.training.stages as stages

    seen = {}
    monkeypatch.setattr(stages, "pretrain", lambda *a, **k: seen.update(args=a, **k))
    vae = tmp_path / "vae"
    vae.mkdir()
    (vae / "config.json").write_text("{}")
    data = tmp_path / "d"  # --data is resolved (a local directory or a hub id) before the stage runs
    data.mkdir()
    assert cli.main(["pretrain", "--config", "paper/stage1", "--data", str(data), "--out", str(tmp_path / "o"),
                     "--vae", str(vae), "--grad-accum", "8", "--compile", "--fsdp"]) in (0, None)
    cfg = seen["args"][2]  # the Stage1Config: the config file's values, the flags over them
    assert (cfg.preset, cfg.steps, cfg.batch_size, cfg.grad_accum, cfg.compile, cfg.fsdp) == ("paper", 100_000, 384, 8, True, True)


def test_launcher_files():
    from accelerate.commands.config.config_args import load_config_from_file

    acc = load_config_from_file(str(CONFIGS / "accelerate_8gpu.yaml"))
    assert (acc.distributed_type.value, acc.num_processes, acc.mixed_precision) == ("MULTI_GPU", 8, "bf16")
    sbatch = CONFIGS / "slurm_stage1.sbatch"
    assert subprocess.run(["bash", "-n", str(sbatch)]).returncode == 0
    text = sbatch.read_text()
    assert "--nodes=2" in text and "--nproc_per_node 8" in text and "--config paper/stage1" in text


def test_calvin_abc_d_config_carries_the_papers_calvin_settings():
    a = cli.parse_args(["finetune", "--config", "paper/calvin_abc_d", "--data", "d", "--out", "o", "--init", "s1"])
    assert (a.preset, a.chunk, a.batch_size, a.grad_accum, a.wrist_cameras) == ("paper", 10, 400, 1, ("rgb_gripper",))
    assert (a.variant, a.future_input, a.freeze_backbone, a.schedule, a.steps) == ("adapter", "noise", False, "inverse_sqrt", 58000)
    assert a.cameras is None  # stage 1's camera (a mixture file maps rgb_static to its name)
    cfg = cli.config_of(a)
    assert (cfg.chunk, cfg.batch_size, cfg.wrist_cameras) == (10, 400, ("rgb_gripper",))
