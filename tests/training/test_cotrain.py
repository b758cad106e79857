"""Stage 2's co-training on action-free video (`vidman finetune --variant cotrain --cotrain-data`, issue #29)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import vidman.models.world_model as world_model
from tests.helpers.lerobot_fixtures import write_tiny_dataset
from tests.training.test_video_index import write_footage
from vidman.cli import main
from vidman.data.video import encode_frames
from vidman.errors import InvalidInput
from vidman.training.configs import Stage2Config, VAETrainConfig
from vidman.training.stages import finetune
from vidman.training.vae import train_vae_on_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = write_tiny_dataset(tmp_path_factory.mktemp("demos") / "tiny")
    videos = write_tiny_dataset(tmp_path_factory.mktemp("videos") / "tiny", lengths=(15, 11))  # read without actions
    vae = tmp_path_factory.mktemp("vae") / "vae"
    train_vae_on_dataset(str(root), str(vae), VAETrainConfig.resolve(steps=2, batch_size=4), progress=False)
    return root, videos, vae


def _cfg(steps: int = 3, variant: str = "cotrain") -> Stage2Config:
    return Stage2Config.resolve(steps=steps, batch_size=4, seed=1, ckpt_every=2, val_every=0, variant=variant)


def test_cotrain_videos_join_every_batch_of_the_video_loss_alone(data, tmp_path, monkeypatch):
    root, videos, vae = data
    seen = []  # the video loss's batch size, every step
    real = world_model.VideoWorldModel.forward

    def recording(self, batch):
        seen.append(batch["video"].shape[0])
        return real(self, batch)

    monkeypatch.setattr(world_model.VideoWorldModel, "forward", recording)
    run = finetune([str(root)], tmp_path / "co", _cfg(), vae=str(vae), progress=False, cotrain=[str(videos)])
    assert seen == [8, 8, 8]  # the 4 demo windows and 4 action-free windows, every step
    rec = json.loads((run / "run.json").read_text())
    assert rec["cotrain_data"] == [str(videos.resolve())]
    losses = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert all("video_loss" in r and np.isfinite(r["video_loss"]) for r in losses)
    seen.clear()
    plain = finetune([str(root)], tmp_path / "plain", _cfg(), vae=str(vae), progress=False)
    assert seen == [4, 4, 4]  # without cotrain data the video loss reads the demo windows alone
    a, b = load_file(run / "model" / "model.safetensors"), load_file(plain / "model" / "model.safetensors")
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the videos changed what was learnt


def test_a_cotrain_run_resumes_bit_identically(data, tmp_path):
    root, videos, vae = data
    kw = dict(vae=str(vae), progress=False, cotrain=[str(videos)])
    finetune([str(root)], tmp_path / "a", _cfg(4), **kw)
    finetune([str(root)], tmp_path / "b", _cfg(2), **kw)  # the "killed" run
    finetune([str(root)], tmp_path / "b", _cfg(4), **kw)  # resumed from its step-2 checkpoint
    a, b = load_file(tmp_path / "a" / "model" / "model.safetensors"), load_file(tmp_path / "b" / "model" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_cotrain_data_is_refused_where_no_video_loss_reads_it(data, tmp_path):
    root, videos, vae = data
    with pytest.raises(InvalidInput, match="read by the video loss of variant 'cotrain' alone, not by 'adapter'"):
        finetune([str(root)], tmp_path / "x", _cfg(variant="adapter"), vae=str(vae), progress=False, cotrain=[str(videos)])
    index = write_footage(tmp_path / "footage")  # 10 fps, as the demos: accepted by the CLI, from a video index
    assert main(["finetune", "--data", str(root), "--out", str(tmp_path / "cli"), "--vae", str(vae), "--steps", "1",
                 "--batch-size", "4", "--variant", "cotrain", "--cotrain-data", str(index), "--val-every", "0"]) == 0
    assert json.loads((tmp_path / "cli" / "run.json").read_text())["cotrain_data"] == [str(index.resolve())]
    slow = tmp_path / "slow"
    (slow / "clips").mkdir(parents=True)
    encode_frames(slow / "clips" / "a.mp4", np.zeros((8, 32, 32, 3), np.uint8), 5)
    (slow / "v.jsonl").write_text(json.dumps({"path": "clips/a.mp4", "instruction": "wait"}) + "\n")
    with pytest.raises(InvalidInput, match="fps 5 differs from the demos' 10"):
        finetune([str(root)], tmp_path / "y", _cfg(), vae=str(vae), progress=False, cotrain=[str(slow / "v.jsonl")])
