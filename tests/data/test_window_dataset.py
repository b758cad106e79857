"""WindowDataset: VidMan windows at episode edges, and loading through worker processes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tests.helpers.lerobot_fixtures import TINY_LENGTHS, tiny_episode

from vidman.config import WindowConfig
from vidman.data.lerobot import DatasetError
from vidman.data.window_dataset import WindowDataset

STARTS = np.cumsum([0, *TINY_LENGTHS])
WINDOW = WindowConfig(history=2, future=2, interval=3, chunk=10, cameras=("corner", "gripperPOV"),
                      wrist_cameras=("gripperPOV",))


def level(ep: int, frame: int, cam: int = 0) -> float:
    return float((40 + 60 * ep + 6 * frame + 17 * cam) % 250)


def bright(x: torch.Tensor) -> list[float]:
    return x[..., 16:, 16:].float().mean(dim=(-1, -2, -3)).reshape(-1).tolist()


def test_window_at_episode_start_and_end(tiny_dataset: Path):
    ds = WindowDataset(tiny_dataset, WINDOW)
    assert len(ds) == sum(TINY_LENGTHS)
    first = ds[int(STARTS[1])]  # frame 0 of episode 1: offsets -3, 0, 3, 6
    assert first["frames"]["corner"].shape == (4, 3, 32, 32) and first["frames"]["corner"].dtype == torch.uint8
    assert first["frames_is_pad"].tolist() == [True, False, False, False]
    assert bright(first["frames"]["corner"]) == pytest.approx([level(1, f) for f in (0, 0, 3, 6)], abs=3)
    assert bright(first["frames"]["gripperPOV"]) == pytest.approx([level(1, f, 1) for f in (0, 0, 3, 6)], abs=3)
    assert first["wrist"]["gripperPOV"].shape == (3, 32, 32)
    acts = tiny_episode(1, TINY_LENGTHS[1])["action"]
    np.testing.assert_array_equal(first["action"].numpy(), acts[:10])
    assert not first["action_is_pad"].any()
    np.testing.assert_array_equal(first["state"].numpy(), tiny_episode(1, TINY_LENGTHS[1])["observation.state"][0])
    t = TINY_LENGTHS[1]
    last = ds[int(STARTS[2]) - 2]  # frame t-2 of episode 1
    assert last["frames_is_pad"].tolist() == [False, False, True, True]
    assert bright(last["frames"]["corner"]) == pytest.approx([level(1, f) for f in (t - 5, t - 2, t - 1, t - 1)],
                                                              abs=3)
    assert last["action_is_pad"].tolist() == [False, False] + [True] * 8
    np.testing.assert_array_equal(last["action"].numpy(), acts[[t - 2, t - 1] + [t - 1] * 8])
    assert (last["episode_index"].item(), last["index"].item(), last["task_index"].item()) == (1, STARTS[2] - 2, 1)


def test_window_dataloader_two_workers(tiny_dataset: Path):
    ds = WindowDataset(tiny_dataset, WINDOW, episodes=[0, 2])
    assert len(ds) == TINY_LENGTHS[0] + TINY_LENGTHS[2]
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(0))
    seen = []
    for batch in loader:
        assert batch["frames"]["corner"].shape[1:] == (4, 3, 32, 32)
        assert batch["action"].shape[1:] == (10, 4) and batch["state"].shape[1:] == (4,)
        for b in range(len(batch["index"])):
            ep, g = int(batch["episode_index"][b]), int(batch["index"][b])
            frame = g - STARTS[ep]
            cur = bright(batch["frames"]["corner"][b, 1])[0]  # offset 0 = newest history frame
            assert cur == pytest.approx(level(ep, frame), abs=3)
            assert batch["action"][b, 0, 1].item() == frame
        seen += batch["index"].tolist()
    assert sorted(seen) == sorted(list(range(STARTS[0], STARTS[1])) + list(range(STARTS[2], STARTS[3])))


def test_window_bad_camera(tiny_dataset: Path):
    with pytest.raises(DatasetError, match=r"info\.json: no camera 'top'\. Cameras here: corner \(observation\.images\.corner\)"):
        WindowDataset(tiny_dataset, WindowConfig(cameras=("top",)))
    with pytest.raises(DatasetError, match=r"unknown feature key 'observation\.joints'"):
        WindowDataset(tiny_dataset, WindowConfig(state_key="observation.joints"))
