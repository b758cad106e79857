"""BC baseline training (vidman/training/bc.py): its window source, the shared trainer, the policy
round trip, and the wall-clock budget."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import vidman.training.bc as bcmod
from vidman.data.pixels import PixelSource, pixel_window
from vidman.config import WindowConfig
from vidman.data.latents import EncodedData
from vidman.data.normalize import Normalizer, action_stats
from vidman.data.windows import episode_bounds
from vidman.models import load_policy
from vidman.models.bc import BC_PRESETS, BCPolicy, BCPolicyConfig, BCPolicyNet
from vidman.training.configs import BCTrainConfig
from vidman.training.trainer import TrainConfig, train


def _pixel_data(lengths=(7, 5), size=16, cams=("corner", "gripperPOV")) -> EncodedData:
    g = torch.Generator().manual_seed(0)
    n = sum(lengths)
    ep, lo, hi = episode_bounds(np.asarray(lengths))
    idx = torch.arange(n, dtype=torch.uint8)
    return EncodedData(
        latents={c: idx[:, None, None, None].expand(n, 3, size, size).clone() + 100 * j for j, c in enumerate(cams)},
        state=torch.randn(n, 4, generator=g), action=torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 4),
        task=torch.as_tensor(ep), episode=ep, ep_from=lo, ep_to=hi, tasks=["a", "b"],
        text=torch.randn(2, 3, 8, generator=g), text_mask=torch.tensor([[1, 1, 0], [1, 0, 0]], dtype=torch.bool), fps=20.0)


def _source(data, history=2, interval=3, chunk=4):
    w = pixel_window(WindowConfig(history=history, interval=interval, chunk=chunk, wrist_cameras=("gripperPOV",)))
    norm = Normalizer(action_stats(data, np.arange(len(data))), bcmod.NORMALIZATION)
    return PixelSource(data, w, norm), w, norm


def test_bc_source_gathers_history_frames_and_pads_chunks():
    data = _pixel_data()
    src, w, norm = _source(data)
    assert w.cameras == ("corner", "gripperPOV") and w.future == 0 and w.frame_offsets == [-3, 0]
    b = src.batch(np.array([0, 4, 6, 8]))
    assert b["frames"]["corner"].shape == (4, 2, 3, 16, 16) and b["frames"]["corner"].dtype == torch.uint8
    assert b["frames"]["corner"][:, :, 0, 0, 0].tolist() == [[0, 0], [1, 4], [3, 6], [7, 8]]  # clamped at episode starts
    assert b["frames"]["gripperPOV"][1, 1, 0, 0, 0].item() == 104
    assert b["action_is_pad"][2].tolist() == [False, True, True, True]  # frame 6 is its episode's last
    raw = norm.unnormalize("action", b["action"])[:, :, 0]
    assert raw[1].tolist() == pytest.approx([4, 5, 6, 6])
    assert torch.allclose(b["text"][0], data.text[0, :2].mean(0)) and torch.allclose(b["text"][3], data.text[1, 0])


def test_bc_trains_with_shared_trainer_and_policy_round_trips(tmp_path):
    data = _pixel_data()
    src, w, norm = _source(data)
    cfg = bcmod.dataclasses.replace(BC_PRESETS["tiny"], image_size=16, cameras=2, history=2, state_dim=4, text_dim=8,
                                    action_dim=4, chunk=4, channels=(4, 8))
    torch.manual_seed(0)
    obj = BCPolicyNet(cfg)
    first = obj(src.batch(np.arange(len(src))))[0].item()
    res = train(obj, src, TrainConfig(steps=60, batch_size=12, lr=3e-3, ema_decay=0, progress=False, log_every=20), tmp_path / "run")
    assert res["loss"] < first / 3
    pol = BCPolicy(BCPolicyConfig(bc=cfg, window=w, instructions=list(data.tasks), fps=20.0), norm, net=obj, seed=0)
    pol.load_text(src.text[:, None], torch.ones(len(data.tasks), 1, dtype=torch.bool))
    pol.save_pretrained(tmp_path / "model")
    back = load_policy(str(tmp_path / "model"))
    assert isinstance(back, BCPolicy)
    assert back.metadata["cameras"] == ["corner", "gripperPOV"] and back.metadata["n_action_steps"] == 3
    img = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)  # resized to 16 inside
    obs = {"images": {"corner": img, "gripperPOV": img}, "state": np.zeros(4, np.float32), "instruction": "b"}
    chunk = back.predict_action_chunk(obs)
    assert chunk.shape == (4, 4) and np.allclose(chunk, pol.predict_action_chunk(obs), atol=1e-6)
    back.reset()
    acts = [back.select_action(obs) for _ in range(4)]  # 3 from the first chunk, then a new prediction
    assert np.allclose(acts[:3], chunk[:3], atol=1e-6) and back.t == 4
    with pytest.raises(KeyError, match="lacks camera"):
        back.predict_action_chunk({**obs, "images": {"corner": img}})
    with pytest.raises(KeyError, match="unknown instruction 'zzz'"):
        back.predict_action_chunk({**obs, "instruction": "zzz"})
    (tmp_path / "model" / "config.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="is not 'vidman-bc-policy/2'"):
        BCPolicy.from_pretrained(tmp_path / "model")


def test_budget_steps():
    assert bcmod.budget_steps(0.5, 100.0) == 200 and bcmod.budget_steps(10.0, 5.0) == bcmod.PROBE_STEPS
    with pytest.raises(ValueError, match="positive times"):
        bcmod.budget_steps(0.0, 10.0)
    with pytest.raises(ValueError, match="exactly one of steps"):
        BCTrainConfig.resolve(steps=10, seconds=5.0)
    with pytest.raises(ValueError, match="seconds must be > 0"):
        BCTrainConfig.resolve(seconds=0.0)


def test_train_bc_from_the_cli_with_shifted_views_then_evaluate_offline(tmp_path, capsys, monkeypatch):
    """``vidman train-bc``: the baseline on a dataset from the command line, with the same shifted views
    VidMan's stage 2 takes; the run records them, resumes with them only, and evaluates as a run."""
    from vidman import cli
    from vidman.evaluation.runs import eval_offline
    from tests.helpers.lerobot_fixtures import write_tiny_dataset

    root, run = write_tiny_dataset(tmp_path / "tiny"), tmp_path / "bc"
    sizes, real_train = [], bcmod.train
    monkeypatch.setattr(bcmod, "train", lambda obj, source, *k, **kw: sizes.append((len(source), len(source.frames)))
                        or real_train(obj, source, *k, **kw))
    argv = ["train-bc", "--data", str(root), "--out", str(run), "--steps", "4", "--model", "tiny", "--image-size", "16",
            "--batch-size", "4", "--shift-views", "3", "--shift-pad", "2", "--chunk", "4", "--ckpt-every", "2"]
    assert cli.main(argv) == 0 and f"policy: {run / 'model'}" in capsys.readouterr().out
    assert sizes[-1][0] == 4 * sizes[-1][1]  # the frames themselves and three shifted views
    rec = json.loads((run / "run.json").read_text())
    assert {k: v for k, v in rec["config"]["augment"].items() if k != "shifts"} == {"shift_views": 3, "shift_pad": 2}
    assert rec["config"]["window"]["cameras"] == ["corner", "gripperPOV"] and rec["config"]["train"]["steps"] == 4
    assert isinstance(load_policy(str(run / "model")), BCPolicy)
    assert eval_offline(str(run))["mse"] >= 0
    assert cli.main([*argv[:-4], "--shift-views", "1", "--chunk", "4"]) == 2  # another augmentation: refused
    assert "augment" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one budget: argparse refuses both
        cli.main(["train-bc", "--data", str(root), "--out", str(run), "--steps", "4", "--seconds", "9"])
    assert "--seconds: not allowed with argument --steps" in capsys.readouterr().err


def test_a_seconds_budget_counts_the_timing_probe_once(tmp_path):
    """--seconds: 20 timed steps set the step count, the budgeted run resumes from them, and the seconds it
    reports are one clock over both (the probe's counted once), as its metrics' last time says."""
    from vidman import cli
    from tests.helpers.lerobot_fixtures import write_tiny_dataset

    root, run = write_tiny_dataset(tmp_path / "tiny"), tmp_path / "bc"
    assert cli.main(["train-bc", "--data", str(root), "--out", str(run), "--seconds", "2", "--model", "tiny", "--image-size",
                     "16", "--batch-size", "4", "--chunk", "4"]) == 0
    budget = json.loads((run / "budget.json").read_text())
    result = json.loads((run / "train_result.json").read_text())
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert result["step"] == budget["steps"] > bcmod.PROBE_STEPS
    assert rows[0]["step"] <= bcmod.PROBE_STEPS < rows[-1]["step"]
    times = [r["time"] for r in rows]
    assert times == sorted(times)  # the budgeted run's clock goes on from the probe's
    assert result["seconds"] > budget["probe_seconds"] and abs(result["seconds"] - times[-1]) < 0.5


def test_train_bc_flags_resolve_to_vidmans_window_with_what_is_given():
    from vidman.cli import bc_config_of, build_parser

    parse = lambda *x: bc_config_of(build_parser().parse_args(["train-bc", "--data", "D", "--out", "O", *x]))  # noqa: E731
    cfg = parse("--steps", "5")
    assert cfg.window.cameras == ("corner",) and cfg.window.wrist_cameras == ("gripperPOV",) and cfg.seconds is None
    cfg = parse("--seconds", "60", "--cameras", "top", "--wrist-cameras", "", "--history", "3", "--model", "tiny")
    assert (cfg.window.cameras, cfg.window.wrist_cameras, cfg.window.history, cfg.model, cfg.steps, cfg.seconds) == (
        ("top",), (), 3, "tiny", None, 60.0)
    assert pixel_window(cfg.window).cameras == ("top",)


def test_train_bc_takes_a_config_file_and_needs_one_budget(tmp_path):
    """``vidman train-bc --config FILE``, like the stages: the file's values are defaults, flags win; the
    budget may come from either, and a command without one is refused naming both flags."""
    from vidman.cli import bc_config_of, parse_args
    from vidman.errors import InvalidInput

    f = tmp_path / "bc.json"
    f.write_text(json.dumps({"args": {"steps": 7, "model": "tiny", "shift_views": 2, "wrist_cameras": []}}))
    cfg = bc_config_of(parse_args(["train-bc", "--data", "D", "--out", "O", "--config", str(f), "--shift-views", "3"]))
    assert (cfg.steps, cfg.model, cfg.shift_views, cfg.window.wrist_cameras) == (7, "tiny", 3, ())
    with pytest.raises(InvalidInput, match="needs one budget, --steps N or --seconds S"):
        bc_config_of(parse_args(["train-bc", "--data", "D", "--out", "O"]))
    f.write_text(json.dumps({"args": {"stepz": 7}}))
    with pytest.raises(InvalidInput, match=r"unknown option\(s\) \['stepz'\] for `vidman train-bc`"):
        parse_args(["train-bc", "--data", "D", "--out", "O", "--config", str(f), "--steps", "1"])
