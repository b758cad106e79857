"""MixtureDataset: sampling frequencies, gripper convention, per-dataset normalisation, camera padding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tests.helpers.lerobot_fixtures import TINY_FEATURES, TINY_FPS, tiny_episode, write_tiny_dataset

from vidman.config import WindowConfig
from vidman.data.lerobot import LeRobotMeta, LeRobotWriter
from vidman.data.mixture import OXE_MAGIC_SOUP, MixtureDataset
from vidman.data.normalize import Normalizer
from vidman.data.window_dataset import WindowDataset


def _second_dataset(root: Path) -> Path:
    """Only the corner camera, a 6-d action whose gripper (dim 5) is 0 = open, 10 = closed."""
    feats = {"observation.images.corner": TINY_FEATURES["observation.images.corner"],
             "observation.state": TINY_FEATURES["observation.state"],
             "action": {"dtype": "float32", "shape": [6]}}
    w = LeRobotWriter(root, fps=TINY_FPS, features=feats)
    for ep, t in enumerate([15, 15]):
        e = tiny_episode(ep, t)
        act = np.zeros((t, 6), np.float32)
        act[:, :3] = e["action"][:, :3]
        act[:, 5] = np.linspace(0, 10, t)
        w.add_episode({"observation.images.corner": e["observation.images.corner"],
                       "observation.state": e["observation.state"], "action": act}, "push")
    w.finalize()
    return root


@pytest.fixture
def mixture(tmp_path: Path):
    a = write_tiny_dataset(tmp_path / "a", lengths=(20, 20))
    b = _second_dataset(tmp_path / "b")
    wa = WindowDataset(a, WindowConfig(cameras=("corner", "gripperPOV"), chunk=4))
    wb = WindowDataset(b, WindowConfig(cameras=("corner",), chunk=4))
    norms = [Normalizer.from_meta(LeRobotMeta.load(r), ["action", "observation.state"]) for r in (a, b)]
    grippers = [{"index": 3, "open": 1.0, "closed": -1.0}, {"index": 5, "open": 0.0, "closed": 10.0}]
    return MixtureDataset([(wa, 1.0), (wb, 3.0)], normalizers=norms, grippers=grippers), norms


def test_oxe_table():
    assert len(OXE_MAGIC_SOUP) == 25 and OXE_MAGIC_SOUP["nyu_franka_play"] == 3.0
    assert OXE_MAGIC_SOUP["fractal20220817_data"] == pytest.approx(0.54087)


def test_sampling_frequencies_follow_weights(mixture):
    mix, _ = mixture
    assert mix.sizes.tolist() == [40, 30]
    np.testing.assert_allclose(mix.probabilities, [40 / 130, 90 / 130])  # Octo: weight * size
    idx = torch.tensor(list(mix.sampler(20000, generator=torch.Generator().manual_seed(0))))
    freq = (idx >= 40).float().mean().item()
    assert freq == pytest.approx(90 / 130, abs=0.015)
    flat = MixtureDataset([(d, w) for d, w in zip(mix.datasets, [1.0, 3.0])], balance_by_size=False)
    idx = torch.tensor(list(flat.sampler(20000, generator=torch.Generator().manual_seed(1))))
    assert (idx >= 40).float().mean().item() == pytest.approx(0.75, abs=0.015)


def test_items_gripper_normalisation_and_padding(mixture):
    mix, norms = mixture
    a = mix[1]  # dataset 0, episode 0, frame 1: gripper command -1 (closed) then +1 ...
    assert a["dataset_index"].item() == 0 and a["action"].shape == (4, 6)
    assert a["action"][:, 3].tolist() == [0.0, 1.0, 0.0, 1.0]  # -1 -> 0 closed, +1 -> 1 open
    raw = torch.from_numpy(tiny_episode(0, 20)["action"][1:5])
    torch.testing.assert_close(a["action"][:, :3], torch.as_tensor(norms[0].normalize("action", raw))[:, :3])
    assert a["action_dim_is_pad"].tolist() == [False] * 4 + [True] * 2
    assert (a["action"][:, 4:] == 0).all()
    assert a["frames_is_missing"] == {"corner": torch.tensor(False), "gripperPOV": torch.tensor(False)}
    b = mix[40 + 14]  # dataset 1, last frame of episode 0: gripper 10 = closed
    assert b["dataset_index"].item() == 1
    assert b["action"][0, 5].item() == 0.0 and mix[40]["action"][0, 5].item() == 1.0
    assert b["frames_is_missing"]["gripperPOV"].item() is True
    assert b["frames"]["gripperPOV"].shape == (4, 3, 32, 32) and b["frames"]["gripperPOV"].sum() == 0
    batch = torch.utils.data.default_collate([mix[0], mix[45]])
    assert batch["frames"]["gripperPOV"].shape == (2, 4, 3, 32, 32)
    assert batch["frames_is_missing"]["gripperPOV"].tolist() == [False, True]


def test_mixture_rejects_bad_input(mixture):
    mix, _ = mixture
    with pytest.raises(ValueError, match=r"weights"):
        MixtureDataset([(mix.datasets[0], 0.0)])
    with pytest.raises(ValueError, match=r"one normalizer"):
        MixtureDataset([(mix.datasets[0], 1.0)], normalizers=[None, None])
    with pytest.raises(ValueError, match=r"open and closed"):
        MixtureDataset([(mix.datasets[0], 1.0)], grippers=[{"index": 0, "open": 1.0, "closed": 1.0}])
