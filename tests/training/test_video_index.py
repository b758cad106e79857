"""Stage 1 on raw footage: `vidman train-vae` and `vidman pretrain --data INDEX.jsonl`, alone and mixed by
weight with a LeRobot dataset (issue #29 item 1)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.lerobot_fixtures import write_tiny_dataset
from vidman.cli import main
from vidman.data.latents import cache_root
from vidman.data.video import encode_frames
from vidman.data.video_folder import VideoFolder


def write_footage(root: Path) -> Path:
    """Two small mp4 files (12 frames at 48x64, 9 at 32x32, 10 fps) and their index."""
    rng = np.random.default_rng(0)
    (root / "clips").mkdir(parents=True)
    encode_frames(root / "clips" / "pour.mp4", rng.integers(0, 256, (12, 48, 64, 3), dtype=np.uint8), 10)
    encode_frames(root / "clips" / "wipe.mp4", rng.integers(0, 256, (9, 32, 32, 3), dtype=np.uint8), 10)
    index = root / "videos.jsonl"
    index.write_text(json.dumps({"path": "clips/pour.mp4", "instruction": "pour the water"}) + "\n" +
                     json.dumps({"path": "clips/wipe.mp4", "instruction": "wipe the table"}) + "\n")
    return index


def _latent_rows(index: Path) -> list[int]:
    root = cache_root() / "latents" / VideoFolder.load(index).identity
    return [np.load(p, mmap_mode="r").shape[0] for p in root.rglob("latents.npy")]


@pytest.fixture(scope="module")
def footage(tmp_path_factory) -> Path:
    """The index of two videos, with the VAE `vidman train-vae --data INDEX` writes beside it."""
    index = write_footage(tmp_path_factory.mktemp("footage"))
    assert main(["train-vae", "--data", str(index), "--steps", "2", "--batch-size", "4"]) == 0
    assert (index.parent / "vae").is_dir()  # the default VAE home of an index: beside it
    return index


def test_pretrain_on_a_folder_of_videos(footage, tmp_path, capsys):
    assert main(["dataset", "info", str(footage)]) == 0
    assert "episodes  2 videos   frames 21   fps 10" in capsys.readouterr().out
    s1 = tmp_path / "s1"  # the index's videos stand for the default camera, "corner"; its VAE is the default
    assert main(["pretrain", "--data", str(footage), "--out", str(s1), "--steps", "2", "--batch-size", "4"]) == 0
    run = json.loads((s1 / "run.json").read_text())
    assert run["data"] == [str(footage.resolve())] and (s1 / "model").is_dir()
    assert _latent_rows(footage) == [21]  # the cache holds every frame of both videos
    from vidman.evaluation.runs import PredictConfig, predict_video

    pred = predict_video(str(s1), str(footage), PredictConfig(episodes=[0, 1], samples=2, steps=1, out=str(tmp_path / "pred")))
    assert pred["psnr"] is not None  # its real frames: both videos, 48x64 and 32x32, resized alike


@pytest.mark.slow
def test_pretrain_on_videos_mixed_by_weight_with_a_lerobot_dataset(footage, tmp_path):
    ds = write_tiny_dataset(tmp_path / "ds")  # a LeRobot dataset, 10 fps, camera "corner"
    mix = tmp_path / "mix"
    assert main(["pretrain", "--data", f"{footage}:0.3", f"{ds}:0.7", "--out", str(mix), "--steps", "2",
                 "--batch-size", "4", "--vae", str(footage.parent / "vae")]) == 0
    run = json.loads((mix / "run.json").read_text())
    assert run["weights"] == [0.3, 0.7] and run["data"] == [str(footage.resolve()), str(ds.resolve())]
    assert _latent_rows(footage) == [21]


def test_a_bad_index_is_refused_in_one_line(tmp_path, capsys):
    index = write_footage(tmp_path / "footage")
    index.write_text(index.read_text() + '{"path": "clips/gone.mp4", "instruction": "x"}\n')
    assert main(["train-vae", "--data", str(index), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "videos.jsonl line 3: \"path\" 'clips/gone.mp4': no such file" in err
    assert main(["pretrain", "--data", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "s1")]) == 2
    assert "none.jsonl: no such video index file" in capsys.readouterr().err  # not looked up on the hub
