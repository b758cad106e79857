"""Stage 1 and stage 2 through their library entry points on a tiny LeRobot dataset."""
import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from vidman.models.vidman import VidManPolicy
from vidman.evaluation.runs import PredictConfig, eval_offline, predict_video
from vidman.training.configs import Stage1Config, Stage2Config, VAETrainConfig
from vidman.training.stages import finetune, pretrain
from vidman.training.vae import train_vae_on_dataset

from tests.helpers.lerobot_fixtures import write_tiny_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = write_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")
    vae = tmp_path_factory.mktemp("vae") / "vae"
    res = train_vae_on_dataset(str(root), str(vae), VAETrainConfig.resolve(steps=3, batch_size=4), progress=False)
    assert res["psnr_val"] > 0
    assert (vae / "vidman_vae.json").exists() and (vae / "config.json").exists()  # ours and diffusers' config
    return root, vae


def _losses(run):
    return {r["step"]: r["loss"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())}


def test_pretrain_resume_is_bit_identical_to_an_uninterrupted_run(data, tmp_path):
    root, vae = data
    cfg = lambda steps: Stage1Config.resolve("tiny", steps=steps, batch_size=4, seed=3, ckpt_every=2, val_every=0)  # noqa: E731
    kw = dict(vae=str(vae), progress=False)
    pretrain([str(root)], tmp_path / "a", cfg(6), **kw)
    pretrain([str(root)], tmp_path / "b", cfg(4), **kw)  # the "killed" run: only its checkpoint survives
    pretrain([str(root)], tmp_path / "b", cfg(6), **kw)  # resumed from step 4
    a, b = load_file(tmp_path / "a" / "model" / "model.safetensors"), load_file(tmp_path / "b" / "model" / "model.safetensors")
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert list(la) == [6] and lb[6] == la[6]  # the killed run also logged its own last step, 4
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["stage"] == "stage1" and run["config"]["world"]["stdit"]["depth"] == 4


def test_finetune_from_stage1_and_from_scratch_then_evaluate(data, tmp_path, monkeypatch):
    import vidman.training.stages as stages

    root, vae = data
    s1 = pretrain([str(root)], tmp_path / "s1", Stage1Config.resolve("tiny", steps=2, batch_size=4), vae=str(vae), progress=False)
    pred = predict_video(str(s1), str(root), PredictConfig(samples=2, steps=2))
    assert (s1 / "video_pred" / "grid.png").exists() and pred["psnr_copy_last_frame"] is not None
    assert "not computed" in pred["fid"]
    started = []  # the stage-2 world model's weights when training begins

    def recording_train(net, *args, **kw):
        started.append({k: v.detach().clone() for k, v in net.world.state_dict().items()})
        return real_train(net, *args, **kw)

    real_train = stages.train
    monkeypatch.setattr(stages, "train", recording_train)
    s2 = finetune([str(root)], tmp_path / "s2", Stage2Config.resolve(steps=3, batch_size=4, wrist_cameras=("gripperPOV",), chunk=5),
                  init=str(s1), progress=False)
    monkeypatch.setattr(stages, "train", real_train)
    pol = VidManPolicy.from_pretrained(s2 / "model")
    assert pol.cfg.world.window.chunk == 5 and pol.metadata["image_size"] == 32
    # stage 2 started from stage 1's backbone weights (its exported EMA weights), every tensor exactly
    s1_weights = load_file(s1 / "model" / "model.safetensors")
    assert started[0].keys() == s1_weights.keys()
    assert all(torch.equal(started[0][k], s1_weights[k]) for k in s1_weights)
    trained = {k[len("net.world."):]: v for k, v in load_file(s2 / "model" / "model.safetensors").items() if k.startswith("net.world.")}
    assert any(not torch.equal(trained[k], s1_weights[k]) for k in s1_weights)  # and then trained them
    cfg = json.loads((s2 / "run.json").read_text())
    assert cfg["init"] == str(s1.resolve())
    off = eval_offline(str(s2))
    assert {"mse", "xyz_accuracy", "angle_accuracy", "gripper_accuracy"} <= set(off)
    assert off["baseline_mean_action"]["mse"] >= 0 and (s2 / "offline_episode.npz").exists()
    scratch = finetune([str(root)], tmp_path / "s0", Stage2Config.resolve(steps=2, batch_size=4), vae=str(vae), progress=False)
    assert (scratch / "model" / "config.json").exists()
    with pytest.raises(ValueError, match="must keep stage 1's m, n, s and cameras; interval=2 here, 3 in stage 1"):
        finetune([str(root)], tmp_path / "bad", Stage2Config.resolve(interval=2, steps=1), init=str(s1), progress=False)


def test_predict_video_scores_dynamics_apart_from_the_vae(data, tmp_path, monkeypatch):
    """A world model that predicts "no change" (the last history latent copied forward) scores exactly
    the copy baseline in latent space and under history-anchored decoding; a v-prediction run records
    its parametrisation and residual scale."""

    from vidman.models.world_model import VideoWorldModel

    root, vae = data
    cfg = Stage1Config.resolve("tiny", steps=2, batch_size=4, prediction_type="v_prediction", residual=True)
    s1 = pretrain([str(root)], tmp_path / "s1", cfg, vae=str(vae), progress=False)
    world = json.loads((s1 / "run.json").read_text())["config"]["world"]
    assert world["prediction_type"] == "v_prediction" and world["residual"] and world["residual_scale"] > 0

    def no_change(self, video, *a, **k):
        m = self.cfg.window.history
        return torch.cat([video[:, :, :m], video[:, :, m - 1:m].expand_as(video[:, :, m:])], dim=2)

    monkeypatch.setattr(VideoWorldModel, "sample", no_change)
    pred = predict_video(str(s1), str(root), PredictConfig(samples=2, steps=2))
    assert pred["latent_mse"] == pytest.approx(pred["latent_mse_copy_last_frame"])
    assert pred["psnr_anchored"] == pytest.approx(pred["psnr_copy_last_frame"], abs=1e-4)
    saved = json.loads((s1 / "video_pred" / "metrics.json").read_text())
    assert len(saved["latent_mse"]["model"]) == 2 and "anchored" in saved


def test_the_preset_token_grid_sets_the_patch_whatever_the_vae_downsampling(data, tmp_path):
    """A 4x VAE gives the tiny preset 16x16 latents: patch 4 keeps its 4x4 token grid (and cost)."""
    root, _ = data
    vae4 = tmp_path / "vae4"
    train_vae_on_dataset(str(root), str(vae4), VAETrainConfig.resolve(steps=1, batch_size=2, block_out_channels=(8, 16, 32)),
                         progress=False)
    kw = dict(steps=1, batch_size=2, val_every=0)
    s1 = pretrain([str(root)], tmp_path / "s1", Stage1Config.resolve("tiny", **kw), vae=str(vae4), progress=False)
    stdit = json.loads((s1 / "run.json").read_text())["config"]["world"]["stdit"]
    assert stdit["input_size"][1:] == [16, 16] and stdit["patch_size"] == [1, 4, 4]
    s2 = finetune([str(root)], tmp_path / "s2", Stage2Config.resolve(wrist_cameras=("gripperPOV",), **kw), init=str(s1),
                  progress=False)
    pol = VidManPolicy.from_pretrained(s2 / "model")
    assert pol.cfg.wrist_patch == 4  # wrist tokens follow the backbone's patch: 16 of them, as with an 8x VAE


def test_a_latent_grid_the_token_grid_does_not_divide_is_refused():
    from vidman.training.presets import run_preset
    from vidman.training.stages import _patch_for

    assert _patch_for(run_preset("tiny"), 8, 8) == (1, 2, 2) and _patch_for(run_preset("paper"), 32, 32) == (1, 2, 2)
    with pytest.raises(ValueError, match="6x6 latents do not divide into a 4x4 token grid"):
        _patch_for(run_preset("tiny"), 6, 6)
    assert _patch_for(run_preset("tiny"), 8, 8, token_grid=8) == (1, 1, 1)


def test_a_token_grid_flag_sets_both_stages_and_stage2_keeps_stage1s(data, tmp_path):
    """``--token-grid 8`` on the tiny preset's 8x8 latents: patch 1, 64 tokens a frame, in stage 1
    and in the stage 2 built on it (wrist tokens too); stage 2 cannot change it, and from scratch
    takes it as given."""
    from vidman.cli import build_parser, config_of

    root, vae = data
    a = build_parser().parse_args(["pretrain", "--data", str(root), "--out", str(tmp_path / "s1"), "--token-grid", "8",
                                   "--steps", "1", "--batch-size", "2", "--val-every", "0"])
    cfg = config_of(a)
    assert cfg.token_grid == 8 and Stage1Config.resolve("tiny").token_grid == 4
    s1 = pretrain([str(root)], tmp_path / "s1", cfg, vae=str(vae), progress=False)
    assert json.loads((s1 / "run.json").read_text())["config"]["world"]["stdit"]["patch_size"] == [1, 1, 1]
    kw = dict(steps=1, batch_size=2, val_every=0, wrist_cameras=("gripperPOV",))
    s2 = finetune([str(root)], tmp_path / "s2", Stage2Config.resolve(**kw), init=str(s1), progress=False)
    pol = VidManPolicy.from_pretrained(s2 / "model")
    assert pol.cfg.world.stdit.patch_size == (1, 1, 1) and pol.cfg.wrist_patch == 1
    with pytest.raises(ValueError, match="--token-grid 4: the stage-1 run .* was trained with 8x8 tokens per frame"):
        finetune([str(root)], tmp_path / "bad", Stage2Config.resolve(token_grid=4, **kw), init=str(s1), progress=False)
    s0 = finetune([str(root)], tmp_path / "s0", Stage2Config.resolve(token_grid=8, **kw), vae=str(vae), progress=False)
    assert VidManPolicy.from_pretrained(s0 / "model").cfg.world.stdit.patch_size == (1, 1, 1)
    with pytest.raises(ValueError, match="token_grid must be a positive integer"):
        Stage2Config.resolve(token_grid=0)


@pytest.mark.parametrize("kw, needle", [({"steps": 0}, "steps must be a positive integer"),
                                         ({"steps": -3}, "steps must be a positive integer"),
                                         ({"batch_size": 0}, "batch_size must be a positive integer")])
def test_zero_or_negative_steps_and_batch_are_errors_not_the_preset(kw, needle):
    for cls in (Stage1Config, Stage2Config):  # refused when the config is built, before any work
        with pytest.raises(ValueError, match=needle):
            cls.resolve("tiny", **kw)


def test_a_run_directory_refuses_other_settings(data, tmp_path):
    root, vae = data
    cfg = lambda preset="tiny", **k: Stage1Config.resolve(preset, **{"batch_size": 4, "ckpt_every": 2, "val_every": 0, **k})  # noqa: E731
    kw = dict(vae=str(vae), progress=False)
    run = pretrain([str(root)], tmp_path / "s1", cfg(steps=2), **kw)
    before = (run / "run.json").read_text(), (run / "model" / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match=r"config.train.seed=0 there, 1 now|train.seed=0 there, 1 now"):
        pretrain([str(root)], run, cfg(steps=2, seed=1), **kw)
    with pytest.raises(ValueError, match="already taken 2 steps"):  # would export step 2's model as step 1's
        pretrain([str(root)], run, cfg(steps=1), **kw)
    with pytest.raises(ValueError, match=r"config.preset='tiny' there, 'small' now"):
        pretrain([str(root)], run, cfg("small", steps=2), **kw)
    assert ((run / "run.json").read_text(), (run / "model" / "model.safetensors").read_bytes()) == before
    pretrain([str(root)], run, cfg(steps=3), **kw)  # a longer run whose past schedule is unchanged (constant lr)
    assert json.loads((run / "run.json").read_text())["config"]["train"]["steps"] == 3


def test_a_kept_checkpoint_evaluates_as_a_run(data, tmp_path):
    """Learning curves: `--checkpoint STEP` gives a run directory whose policy has that step's EMA weights."""
    from vidman.runs import checkpoint_run

    root, vae = data
    s2 = finetune([str(root)], tmp_path / "s2", Stage2Config.resolve(steps=4, batch_size=4, ckpt_every=2, keep_checkpoints=10),
                  vae=str(vae), progress=False)
    run2 = checkpoint_run(s2, 2)
    ema2 = load_file(s2 / "checkpoints" / "step-0000002" / "ema.safetensors")
    got = load_file(run2 / "model" / "model.safetensors")
    assert got.keys() == load_file(s2 / "model" / "model.safetensors").keys()
    assert all((got["net." + k] == v).all() for k, v in ema2.items())  # the policy's state holds its network as net.*
    final = load_file(s2 / "model" / "model.safetensors")
    assert any(not (got["net." + k] == final["net." + k]).all() for k in ema2)  # step 2 is not the final (step 4) model
    assert all((got[k] == final[k]).all() for k in ("text.emb", "text.mask"))  # the text state is the export's
    assert json.loads((run2 / "run.json").read_text())["checkpoint"] == 2
    off = eval_offline(str(run2))
    assert (run2 / "offline.json").exists() and off["mse_normalization"].startswith("min-max")
    with pytest.raises(FileNotFoundError, match=r"kept steps: \[2, 4\]"):
        checkpoint_run(s2, 3)


def test_learning_curves_from_kept_checkpoints(data, tmp_path):
    from vidman.evaluation.report import build_report
    from vidman.pipelines.curves import learning_curves, wallclock

    root, vae = data
    cfg = lambda seed: Stage2Config.resolve(steps=4, batch_size=4, seed=seed, ckpt_every=2, keep_checkpoints=10)  # noqa: E731
    runs = [("scratch", finetune([str(root)], tmp_path / f"s{seed}", cfg(seed), vae=str(vae), progress=False)) for seed in (0, 1)]
    res = learning_curves(runs, tmp_path / "curves", closed_loop=False)
    pts = res["curves"]["scratch"]
    assert [p["step"] for p in pts] == [2, 4] and all(p["seeds"] == 2 for p in pts)
    assert pts[0]["seconds"] < pts[1]["seconds"] and pts[0]["success"] is None
    assert all(0 <= p["xyz_accuracy"] <= 1 and p["xyz_accuracy_std"] is not None for p in pts)
    assert (tmp_path / "curves" / "curves.png").stat().st_size > 10_000
    html = build_report(runs[0][1], curves=tmp_path / "curves").read_text()
    assert "Learning curves" in html and "data:image/png;base64" in html
    # a resumed run's clock restarts; its segments are chained
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "run.json").write_text(json.dumps({"init": None}))
    (tmp_path / "r" / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "time": t}) + "\n"
                                                          for s, t in ((10, 5.0), (20, 10.0), (30, 4.0))))
    assert wallclock(tmp_path / "r") == {0: 0.0, 10: 5.0, 20: 10.0, 30: 14.0}


def test_closed_loop_points_pick_the_last_and_evenly_spaced_checkpoints():
    from vidman.pipelines.curves import closed_loop_steps

    steps = [250, 500, 750, 1000, 1200]
    assert closed_loop_steps(steps, None) == set(steps)
    assert closed_loop_steps(steps, 0) == {1200}
    assert closed_loop_steps(steps, 1) == {500, 1200}
    assert closed_loop_steps(steps, 3) == {250, 500, 750, 1200}
    assert closed_loop_steps(steps, 10) == set(steps)


def test_finetune_chunk_on_a_stage1_run_with_a_non_default_window(data, tmp_path, capsys):
    """`vidman finetune --init RUN --chunk 5` (and the same with stage 1's cameras spelled out) keeps
    stage 1's m, n, s: a window given in part used to take WindowConfig's defaults for the rest (s=3)
    and then failed its own consistency check. A window that does differ is refused, naming the field."""
    from vidman.cli import main
    from vidman.config import WindowConfig

    root, vae = data
    s1 = pretrain([str(root)], tmp_path / "s1", Stage1Config.resolve(steps=1, batch_size=2, val_every=0,
                                                                      window=WindowConfig(history=1, interval=2)),
                  vae=str(vae), progress=False)
    common = ["finetune", "--data", str(root), "--init", str(s1), "--steps", "1", "--batch-size", "2", "--val-every", "0"]
    assert main([*common, "--out", str(tmp_path / "s2"), "--chunk", "5", "--cameras", "corner"]) == 0
    w = VidManPolicy.from_pretrained(tmp_path / "s2" / "model").cfg.world.window
    assert (w.history, w.future, w.interval, w.chunk, w.cameras) == (1, 2, 2, 5, ("corner",))
    capsys.readouterr()
    assert main([*common, "--out", str(tmp_path / "bad"), "--chunk", "5", "--interval", "3"]) == 2
    assert "must keep stage 1's m, n, s and cameras; interval=3 here, 2 in stage 1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_shifted_views_train_stage2_from_the_cli_and_a_run_keeps_its_augmentation(data, tmp_path, monkeypatch):
    """``vidman finetune --shift-views 2 --shift-pad 3``: two shifted copies of every frame of every
    camera go into the latent cache, training draws from all three views, and run.json records it; a
    run directory refuses to resume with other shifts."""
    from vidman.cli import build_parser, config_of

    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "cache"))
    root, vae = data
    a = build_parser().parse_args(["finetune", "--data", str(root), "--out", str(tmp_path / "s2"), "--vae", str(vae),
                                   "--shift-views", "2", "--shift-pad", "3", "--steps", "2", "--batch-size", "4",
                                   "--val-every", "0", "--wrist-cameras", "gripperPOV"])
    import vidman.training.stages as stages

    cfg = config_of(a)
    assert (cfg.shift_views, cfg.shift_pad) == (2, 3) and Stage2Config.resolve().shift_views == 0
    sizes, real_train = [], stages.train
    monkeypatch.setattr(stages, "train", lambda net, source, *k, **kw: sizes.append((len(source), len(source.frames)))
                        or real_train(net, source, *k, **kw))
    run = finetune([str(root)], tmp_path / "s2", cfg, vae=str(vae), progress=False)
    assert sizes and sizes[0][0] == 3 * sizes[0][1]  # the frames themselves and two shifted views
    from vidman.data.frames import shift_offsets
    assert json.loads((run / "run.json").read_text())["config"]["augment"] == {
        "shift_views": 2, "shift_pad": 3, "shifts": [list(s) for s in shift_offsets(2, 3)[1:]]}
    views = sorted(p.parent.name for p in (tmp_path / "cache").glob("latents/*/*/*/latents.npy"))
    assert len(views) == 6 and sum("shift" in v for v in views) == 4  # 2 cameras x (frame + 2 shifts)
    assert VidManPolicy.from_pretrained(run / "model").metadata["cameras"] == ["corner", "gripperPOV"]
    monkeypatch.setattr(stages, "encode_datasets", lambda *k, **kw: pytest.fail("encoded before refusing"))
    with pytest.raises(ValueError, match=r"config.augment.shift_views=2 there, 1 now"):
        finetune([str(root)], run, dataclasses.replace(cfg, shift_views=1), vae=str(vae), progress=False)


def test_shifted_views_train_stage1_from_the_cli_and_stage2_reuses_its_cached_views(data, tmp_path, monkeypatch):
    """``vidman pretrain --shift-views 2 --shift-pad 3``: stage 1 samples windows from the frames and two
    shifted views (one view for all frames of a window), run.json records the shifts, a run directory
    refuses other ones, and a stage 2 with the same views on that run finds the video camera's views cached."""
    from vidman.cli import build_parser, config_of
    import vidman.training.stages as stages

    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "cache"))
    root, vae = data
    a = build_parser().parse_args(["pretrain", "--data", str(root), "--out", str(tmp_path / "s1"), "--vae", str(vae),
                                   "--shift-views", "2", "--shift-pad", "3", "--steps", "2", "--batch-size", "4",
                                   "--val-every", "0"])
    cfg = config_of(a)
    assert (cfg.shift_views, cfg.shift_pad) == (2, 3) and Stage1Config.resolve().shift_views == 0
    sizes, real_train = [], stages.train
    monkeypatch.setattr(stages, "train", lambda net, source, *k, **kw: sizes.append((len(source), len(source.frames)))
                        or real_train(net, source, *k, **kw))
    s1 = pretrain([str(root)], tmp_path / "s1", cfg, vae=str(vae), progress=False)
    assert sizes == [(3 * sizes[0][1], sizes[0][1])]
    assert json.loads((s1 / "run.json").read_text())["config"]["augment"] == {
        "shift_views": 2, "shift_pad": 3, "shifts": [list(s) for s in cfg.shifts[1:]]}
    cache = tmp_path / "cache"
    stage1_views = {p.parent for p in cache.glob("latents/*/*/*/latents.npy")}
    assert len(stage1_views) == 3 and sum("shift" in p.name for p in stage1_views) == 2  # corner only: frame + 2 shifts
    before = {p: p.stat().st_mtime_ns for p in cache.glob("latents/*/*/*/latents.npy")}
    s2cfg = Stage2Config.resolve("tiny", steps=1, batch_size=4, val_every=0, shift_views=2, shift_pad=3,
                                 wrist_cameras=("gripperPOV",))
    finetune([str(root)], tmp_path / "s2", s2cfg, init=s1, progress=False)
    after = {p: p.stat().st_mtime_ns for p in cache.glob("latents/*/*/*/latents.npy")}
    assert len(after) == 6 and all(after[p] == t for p, t in before.items())  # gripperPOV's 3 views are new
    monkeypatch.setattr(stages, "encode_datasets", lambda *k, **kw: pytest.fail("encoded before refusing"))
    with pytest.raises(ValueError, match=r"config.augment=.*'shift_views': 2.* there, None now"):
        pretrain([str(root)], s1, dataclasses.replace(cfg, shift_views=0), vae=str(vae), progress=False)


def test_a_wrist_token_grid_gives_the_wrist_camera_finer_tokens_than_the_backbone(data, tmp_path):
    """``vidman finetune --wrist-token-grid 8`` on the tiny preset (4 x 4 backbone tokens on 8x8 latents):
    64 wrist tokens (patch 1) with their 2D positions, the backbone unchanged; the saved policy acts on
    raw frames, and a grid that does not divide the latents is refused naming the flag."""
    from vidman.cli import build_parser, config_of
    from tests.helpers.tiny import random_obs

    root, vae = data
    a = build_parser().parse_args(["finetune", "--data", str(root), "--out", str(tmp_path / "s2"), "--vae", str(vae),
                                   "--wrist-token-grid", "8", "--wrist-cameras", "gripperPOV", "--steps", "2",
                                   "--batch-size", "4", "--val-every", "0"])
    cfg = config_of(a)
    assert cfg.wrist_token_grid == 8 and Stage2Config.resolve().wrist_token_grid is None
    run = finetune([str(root)], tmp_path / "s2", cfg, vae=str(vae), progress=False)
    pol = VidManPolicy.from_pretrained(run / "model")
    assert pol.cfg.wrist_patch == 1 and pol.cfg.world.stdit.patch_size == (1, 2, 2)
    assert tuple(pol.net.wrist_pos.shape[:2]) == (1, 64)
    pos = pol.net.wrist_pos[0]
    assert not torch.allclose(pos[0], pos[1])  # each token its own position
    pol.reset()
    assert torch.isfinite(torch.as_tensor(pol.select_action(random_obs(seed=1)))).all()
    with pytest.raises(ValueError, match="--wrist-token-grid 3: the 8x8 latents do not divide"):
        finetune([str(root)], tmp_path / "bad", dataclasses.replace(cfg, wrist_token_grid=3), vae=str(vae), progress=False)
