"""The training path on datasets vidman did not write (official-lerobot fixtures): cameras of any
name, video and PNG features, non-square frames, any state/action width, no state, several tasks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vidman.config import WindowConfig
from vidman.data.frames import resize_frames
from vidman.data.latents import encode_datasets
from vidman.data.lerobot import LeRobotMeta, decode_frames
from vidman.data.normalize import Normalizer, action_stats
from vidman.data.windows import WindowSource
from vidman.data.spec import DataSpec
from vidman.models.vae import FrameTokenizer, VAEConfig
from vidman.training.configs import Stage1Config, Stage2Config, VAETrainConfig

FIXTURES = Path(__file__).parents[1] / "fixtures" / "lerobot"
WRIST = FIXTURES / "v30_image_wrist"
BIMANUAL = FIXTURES / "v30_bimanual_nostate"


class FakeText:
    def encode(self, texts):
        g = torch.Generator().manual_seed(len(texts))
        return torch.randn(len(texts), 1, 8, generator=g), torch.ones(len(texts), 1, dtype=torch.bool)


@pytest.fixture(scope="module")
def tok():
    torch.manual_seed(0)
    return FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))


def test_resize_policy_stretches_non_square_frames_keeping_every_pixel_column():
    frames = torch.zeros(1, 48, 64, 3, dtype=torch.uint8)
    frames[:, :, :32] = 200  # left half bright
    x = resize_frames(frames, 16)  # (1, 3, 16, 16)
    assert x.shape == (1, 3, 16, 16)
    assert torch.allclose(x[0, :, :, :8], torch.tensor(200 / 255)) and torch.all(x[0, :, :, 8:] == 0)


def test_encode_any_camera_names_image_features_and_widths(tok):
    data = encode_datasets([str(WRIST)], ("image", "observation.wrist"), tok, FakeText(), 16)
    assert sorted(data.latents) == ["image", "observation.wrist"] and data.latents["image"].shape == (46, 4, 4, 4)
    assert data.frame_sizes == {"image": (48, 64), "observation.wrist": (48, 64)}
    assert data.state.shape == (46, 8) and data.action.shape == (46, 7) and data.has_state and data.fps == 10
    # per-frame task indices survive, with a task repeated across episodes
    assert data.tasks == ["pick the cube", "open the drawer", "push the button"]
    assert data.task.tolist() == [0] * 14 + [1] * 11 + [0] * 12 + [2] * 9
    assert torch.allclose(data.action[14], torch.tensor(10 + 1 + np.arange(7) / 1000, dtype=torch.float32))


def test_training_and_serving_encode_a_frame_identically(tok):
    """One frame policy (``resize_frames``): the latents training caches for a 48x64 frame are the
    ones the deployed policy computes from the same raw frame."""
    from vidman.models.vidman import VidManPolicy

    data = encode_datasets([str(WRIST)], ("image",), tok, FakeText(), 16, with_actions=False)
    raw = decode_frames(LeRobotMeta.load(WRIST), "image")[[0, 20]]
    pol = VidManPolicy.__new__(VidManPolicy)  # only _encode is exercised
    pol.tokenizer, pol.device = tok, torch.device("cpu")
    pol.cfg = type("C", (), {"image_size": 16})()
    for i, frame in zip((0, 20), raw):
        assert torch.allclose(pol._encode(frame), data.latents["image"][i], atol=1e-5)


def test_dataset_without_state_gives_zero_width_state_and_a_flag(tok):
    data = encode_datasets([str(BIMANUAL)], ("top",), tok, FakeText(), 16)
    assert not data.has_state and data.state.shape == (31, 0) and data.action.shape == (31, 14)
    stats = action_stats(data, np.arange(len(data)))
    assert sorted(stats) == ["action"]
    norm = Normalizer(stats, {"action": "min_max"})
    w = WindowConfig(cameras=("top",), wrist_cameras=("top",), chunk=4)
    b = WindowSource(data, w, normalizer=norm).batch(np.array([0, 30]))
    assert b["state"].shape == (2, 0) and b["action"].shape == (2, 4, 14) and b["wrist"].shape == (2, 1, 4, 4, 4)


def test_mixed_fps_fails_with_one_line(tok):
    with pytest.raises(ValueError, match=r"v30_bimanual_nostate: fps 15 differs from 10 of .*v30_image_wrist; one run "
                                         r"trains on one fps, because the window's interval s counts dataset frames"):
        encode_datasets([str(WRIST), str(BIMANUAL)], ("image",), tok, FakeText(), 16)
    from vidman.data.latents import cache_root
    assert not list(cache_root().rglob("latents.npy"))  # refused before encoding the first dataset


def test_state_or_action_widths_that_differ_fail(tok, tmp_path):
    from tests.helpers.lerobot_fixtures import write_tiny_dataset  # 4-D state and action, 10 fps

    tiny = write_tiny_dataset(tmp_path / "tiny")
    with pytest.raises(ValueError, match=r"\(state, action\) widths \(4, 4\) differ from \(8, 7\)"):
        encode_datasets([str(WRIST), str(tiny)], (), tok, FakeText(), 16)


@pytest.fixture(scope="module")
def vae(tmp_path_factory):
    from vidman.training.vae import train_vae_on_dataset

    out = tmp_path_factory.mktemp("vae") / "vae"
    train_vae_on_dataset(str(WRIST), str(out), VAETrainConfig.resolve(steps=2, batch_size=4), progress=False)  # video + PNG frames
    return str(out)


def test_stage1_and_stage2_on_a_non_square_image_feature_dataset(vae, tmp_path):
    from vidman.models.vidman import VidManPolicy
    from vidman.evaluation.runs import eval_offline
    from vidman.training.stages import finetune, pretrain

    w = WindowConfig(cameras=("image",), interval=2)
    s1 = pretrain([str(WRIST)], tmp_path / "s1", Stage1Config.resolve("tiny", steps=2, batch_size=4, window=w), vae=vae,
                  progress=False)
    s2 = finetune([str(WRIST)], tmp_path / "s2", Stage2Config.resolve(steps=2, batch_size=4, wrist_cameras=("wrist",), chunk=4),
                  init=str(s1), progress=False)
    pol = VidManPolicy.from_pretrained(s2 / "model")
    meta = pol.metadata
    assert meta["image_size"] == [48, 64] and meta["state_dim"] == 8 and meta["action_dim"] == 7 and meta["fps"] == 10
    assert meta["cameras"] == ["image", "wrist"]
    rng = np.random.default_rng(0)
    obs = {"images": {c: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for c in ("image", "wrist")},
           "state": np.zeros(8, np.float32), "instruction": "push the button"}
    assert pol.predict_action_chunk(obs).shape == (4, 7)
    off = eval_offline(str(s2))
    assert off["windows"] > 0 and np.isfinite(off["mse"])


def test_stage2_without_proprioception(vae, tmp_path):
    """No observation.state: the policy has no proprio token, needs no state statistic, ignores any state sent."""
    from vidman.models.vidman import VidManPolicy
    from vidman.training.stages import finetune

    # BIMANUAL's 32x48 top camera and 32x32 wrist: the VAE is WRIST's (a VAE is not tied to one dataset)
    s2 = finetune([str(BIMANUAL)], tmp_path / "s2", Stage2Config.resolve(steps=2, batch_size=4, chunk=4, cameras=("observation.images.top",),
                  wrist_cameras=("left_wrist",)), vae=vae, progress=False)
    pol = VidManPolicy.from_pretrained(s2 / "model")
    assert pol.cfg.state_dim == 0 and pol.net.proprio_embed is None and "observation.state" not in pol.normalizer.modes
    assert pol.metadata["image_size"] == {"observation.images.top": [32, 48], "left_wrist": 32}
    obs = {"images": {"observation.images.top": np.zeros((32, 48, 3), np.uint8), "left_wrist": np.zeros((32, 32, 3), np.uint8)},
           "state": np.zeros(0, np.float32), "instruction": "fold the towel"}
    assert pol.predict_action_chunk(obs).shape == (4, 14)
    from vidman.serving.protocol import validate_observation  # the server accepts what the policy describes

    assert validate_observation(obs, pol.metadata)["images"]["observation.images.top"].shape == (32, 48, 3)
    from vidman.serving.client import Client
    from vidman.serving.server import ServerThread

    with ServerThread(pol) as st, Client(st.uri) as client:  # no state statistics: no state-range check
        assert "state_range" not in client.metadata and client.predict_action_chunk(obs).shape == (4, 14)
    from vidman.evaluation.runs import eval_offline

    off = eval_offline(str(s2))  # 14-D actions: rotation dims 3..5 scored, the last dim as gripper
    assert off["windows"] > 0 and np.isfinite(off["mse"])
    assert json.loads((s2 / "run.json").read_text())["config"]["policy"]["state_dim"] == 0


def test_cli_finetune_chunk_alone_keeps_the_stage1_window():
    """`vidman finetune --init RUN --chunk 4` used to build a default window (corner, s=3) and was refused."""
    from vidman.cli import build_parser, config_of

    cfg = config_of(build_parser().parse_args(["finetune", "--data", "DS", "--out", "o", "--init", "s1", "--chunk", "4"]))
    assert (cfg.history, cfg.future, cfg.interval, cfg.cameras, cfg.chunk) == (None, None, None, None, 4)
    cfg = config_of(build_parser().parse_args(["pretrain", "--data", "DS", "--out", "o", "--cameras", "observation.image,wrist"]))
    assert cfg.window.cameras == ("observation.image", "wrist")


def test_a_v21_dataset_trains_on_the_same_latents_as_its_v30_conversion(tok):
    a = encode_datasets([str(FIXTURES / "v21_image_wrist")], ("image", "wrist"), tok, FakeText(), 16)
    b = encode_datasets([str(FIXTURES / "v21_image_wrist_converted_v30")], ("image", "wrist"), tok, FakeText(), 16)
    assert all(torch.equal(a.latents[c], b.latents[c]) for c in ("image", "wrist"))
    assert torch.equal(a.action, b.action) and torch.equal(a.state, b.state) and torch.equal(a.task, b.task)


def test_weighted_mixture_draws_datasets_by_weight_deterministically(tok, tmp_path):
    from tests.helpers.lerobot_fixtures import write_tiny_dataset
    from vidman.training.sampling import sample_weights_of, step_indices

    big = write_tiny_dataset(tmp_path / "big", lengths=(40, 37, 43))  # 120 frames
    small = write_tiny_dataset(tmp_path / "small", lengths=(6, 5))  # 11 frames
    data = encode_datasets([str(big), str(small)], ("corner",), tok, FakeText(), 16, with_actions=False)
    w = WindowConfig(cameras=("corner",))

    def drawn(src, steps=200):  # the positions the trainer draws, as train() does
        p = sample_weights_of(src)
        pos = np.concatenate([src.frames[step_indices(len(src), 32, 0, s, weights=p)] for s in range(steps)])
        return data.dataset[pos], pos

    uniform, _ = drawn(WindowSource(data, w, with_actions=False))
    assert abs((uniform == 1).mean() - 11 / 131) < 0.02  # without weights: in proportion to size
    src = WindowSource(data, w, with_actions=False, weights=[0.4, 0.6])
    owner, pos = drawn(src)
    assert abs((owner == 1).mean() - 0.6) < 0.02 and set(pos[owner == 1]) == set(range(120, 131))  # every frame
    again, _ = drawn(WindowSource(data, w, with_actions=False, weights=[0.4, 0.6]), steps=3)
    assert np.array_equal(again, owner[: len(again)])  # a pure function of (seed, step): resumable
    b = src.batch(step_indices(len(src), 4, 0, 0))
    assert b["video"].shape == (4, 4, 4, 4, 4)
    with pytest.raises(ValueError, match="must be 2 non-negative numbers, one per dataset"):
        WindowSource(data, w, with_actions=False, weights=[1.0])


def test_pretrain_with_weights_records_them(vae, tmp_path):
    from vidman.training.stages import pretrain

    data = [str(WRIST), str(FIXTURES / "v21_image_wrist")]  # one v3.0 and one v2.1 dataset, both 10 fps
    cfg = Stage1Config.resolve("tiny", steps=1, batch_size=4, window=WindowConfig(cameras=("image",), interval=2))
    s1 = pretrain(DataSpec.of(data, weights=[0.25, 0.75]), tmp_path / "s1", cfg, vae=vae, progress=False)
    assert json.loads((s1 / "run.json").read_text())["weights"] == [0.25, 0.75]
    with pytest.raises(ValueError, match="weights"):  # resuming with other weights is refused, naming them
        pretrain(DataSpec.of(data, weights=[0.5, 0.5]), s1, cfg, vae=vae, progress=False)


def test_an_action_of_unsupported_dtype_names_the_file_and_the_key(tok, tmp_path):
    import shutil

    root = Path(shutil.copytree(WRIST, tmp_path / "ds"))
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["dtype"] = "string"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"ds/meta/info\.json: 'action' must be a 1-D numeric vector, got dtype 'string'"):
        encode_datasets([str(root)], ("image",), tok, FakeText(), 16)


def test_a_weighted_mixture_normalises_each_dataset_with_its_own_statistics(tmp_path):
    """finetune with weights: dataset k's actions use its own min/max (saved as action@k beside the first
    dataset's plain "action", the space a deployed policy acts in); offline eval unnormalises the same way."""
    from tests.helpers.lerobot_fixtures import write_tiny_dataset
    from vidman.models.vidman import VidManPolicy
    from vidman.data.normalize import norm_key
    from vidman.evaluation.runs import eval_offline
    from vidman.training.stages import finetune
    from vidman.training.vae import train_vae_on_dataset

    big = write_tiny_dataset(tmp_path / "big", lengths=(40, 37, 43, 30, 35))  # action[1] = frame index: 0..42
    small = write_tiny_dataset(tmp_path / "small", lengths=(6, 5, 7))  # 0..6
    vae = tmp_path / "vae"
    train_vae_on_dataset(str(big), str(vae), VAETrainConfig.resolve(steps=1, batch_size=4), progress=False)
    cfg = Stage2Config.resolve(steps=1, batch_size=4, chunk=4, cameras=("corner",), val_every=2)
    spec = DataSpec.of([str(big), str(small)], weights=[0.5, 0.5], grippers=[None, {"index": 3, "open": -1.0, "closed": 1.0}])
    run = finetune(spec, tmp_path / "s2", cfg, vae=str(vae), progress=False)
    norm = VidManPolicy.from_pretrained(run / "model").normalizer
    assert sorted(norm.modes) == ["action", "action@1", "observation.state", "observation.state@1"]
    assert norm.stats["action"]["max"][1] > 30 and norm.stats[norm_key("action", 1)]["max"][1] <= 6
    assert norm.stats["action@1"]["min"][3] == 1 and norm.stats["action@1"]["max"][3] == -1  # its gripper convention
    assert json.loads((run / "run.json").read_text())["grippers"][1] == {"index": 3, "open": -1.0, "closed": 1.0}
    off = eval_offline(str(run))
    assert off["windows"] > 0 and np.isfinite(off["mse"])


def test_per_dataset_statistics_map_each_dataset_onto_the_full_range(tok, tmp_path):
    from tests.helpers.lerobot_fixtures import write_tiny_dataset
    from vidman.data.normalize import per_dataset_stats
    big = write_tiny_dataset(tmp_path / "big", lengths=(40, 37, 43))
    small = write_tiny_dataset(tmp_path / "small", lengths=(6, 5))
    data = encode_datasets([str(big), str(small)], ("corner",), tok, FakeText(), 16)
    stats = per_dataset_stats(data, np.arange(len(data)))
    norm = Normalizer(stats, {k: "min_max" for k in stats})
    src = WindowSource(data, WindowConfig(cameras=("corner",), chunk=1), normalizer=norm)
    a = src.batch(np.arange(120, 131))["action"][:, 0, 1]  # the small dataset's frame index, 0..5
    assert a.min() == pytest.approx(-1, abs=1e-5) and a.max() == pytest.approx(1, abs=1e-5)
    a = src.batch(np.arange(0, 120))["action"][:, 0, 1]  # the big one's, 0..42
    assert a.min() == pytest.approx(-1, abs=1e-5) and a.max() == pytest.approx(1, abs=1e-5)


def test_encode_a_dataset_spread_over_chunks_and_files(tok):
    data = encode_datasets([str(FIXTURES / "v30_multifile")], ("front", "side"), tok, FakeText(), 16)
    assert data.latents["front"].shape == (30, 4, 4, 4) and data.latents["side"].shape == (30, 4, 4, 4)
    assert data.ep_from.tolist()[:8] == [0] * 7 + [7] and data.task.tolist()[:17] == [0] * 7 + [1] * 9 + [0]


def test_a_mixture_file_maps_each_datasets_cameras_to_roles(vae, tmp_path):
    """Two datasets whose main cameras have different names ("image", "front") train as role "primary"."""
    from vidman.cli import main
    from vidman.evaluation.runs import PredictConfig, predict_video

    mix = tmp_path / "mix.json"
    mix.write_text(json.dumps({"datasets": [
        {"data": str(WRIST), "weight": 0.7, "cameras": {"primary": "observation.image"}},
        {"data": str(FIXTURES / "v30_multifile"), "weight": 0.3, "cameras": {"primary": "front"}}]}))
    s1 = tmp_path / "s1"
    assert main(["pretrain", "--data", str(mix), "--out", str(s1), "--vae", vae, "--cameras", "primary",
                 "--interval", "2", "--steps", "1", "--batch-size", "4"]) == 0
    run = json.loads((s1 / "run.json").read_text())
    assert run["weights"] == [0.7, 0.3] and run["camera_maps"][1] == {"primary": "front"}
    assert run["config"]["world"]["window"]["cameras"] == ["primary"]
    pred = predict_video(str(s1), str(FIXTURES / "v30_multifile"), PredictConfig(samples=1, steps=1))  # re-reads the map
    assert pred["psnr"] is not None
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"datasets": [{"weight": 1}]}))
    assert main(["pretrain", "--data", str(bad), "--out", str(tmp_path / "x"), "--vae", vae]) == 2


def test_float16_latent_cache_from_the_cli(vae, tmp_path, monkeypatch):
    from vidman.cli import main

    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "cache"))
    s1 = tmp_path / "s1"
    assert main(["pretrain", "--data", str(WRIST), "--out", str(s1), "--vae", vae, "--cameras", "image",
                 "--steps", "1", "--batch-size", "4", "--latent-dtype", "float16"]) == 0
    assert json.loads((s1 / "run.json").read_text())["latent_dtype"] == "float16"
    (lat,) = (tmp_path / "cache").rglob("latents.npy")
    assert lat.parent.name == "64-float16" and np.load(lat, mmap_mode="r").dtype == np.float16


def test_gripper_conventions_map_every_datasets_open_gripper_to_plus_one(tok, tmp_path):
    """Dataset 0 opens at +1, dataset 1 (inverted convention) at -1: normalised, open is +1 in both, and
    unnormalising with dataset 0's statistics (the deployed policy) gives dataset 0's raw values."""
    from tests.helpers.lerobot_fixtures import write_tiny_dataset

    from vidman.data.normalize import per_dataset_stats
    a = write_tiny_dataset(tmp_path / "a", lengths=(20, 17))  # action[3] alternates +1 (even frames), -1
    b = write_tiny_dataset(tmp_path / "b", lengths=(9, 8))
    mix = tmp_path / "mix.json"
    mix.write_text(json.dumps({"datasets": [
        {"data": str(a), "weight": 0.5, "gripper": {"index": 3, "open": 1, "closed": -1}},
        {"data": str(b), "weight": 0.5, "gripper": {"index": -1, "open": -1, "closed": 1}}]}))
    grippers = DataSpec.parse([str(mix)]).grippers
    data = encode_datasets([str(a), str(b)], ("corner",), tok, FakeText(), 16)
    stats = per_dataset_stats(data, np.arange(len(data)), grippers)
    norm = Normalizer(stats, {k: "min_max" for k in stats})
    src = WindowSource(data, WindowConfig(cameras=("corner",), chunk=1), normalizer=norm)
    g = src.batch(np.array([0, 1, 37, 38]))["action"][:, 0, 3]  # even frames: raw +1 in both datasets
    assert torch.allclose(g, torch.tensor([1.0, -1.0, -1.0, 1.0]), atol=1e-5)  # b's raw +1 is its closed
    assert torch.allclose(norm.unnormalize("action", torch.tensor([[0, 0, 0, 1.0]]))[0, 3], torch.tensor(1.0))
    mix.write_text(json.dumps({"datasets": [{"data": str(a), "gripper": {"index": 3, "open": 1, "closed": -1}}]}))
    with pytest.raises(ValueError, match="gripper conventions apply to a weighted mixture"):
        DataSpec.parse([str(mix)])
