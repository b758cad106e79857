"""The latent cache keys on the content identity of the files it encodes (issue #12 item 7)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from vidman.data.lerobot import DatasetError, LeRobotMeta, LeRobotWriter
from vidman.models.vae import FrameTokenizer, VAEConfig
from vidman.training.data import encode_camera

from tests.data.lerobot_fixtures import TINY_FEATURES, TINY_FPS, TINY_LENGTHS, TINY_TASKS, tiny_episode

VIDEO = "videos/observation.images.corner/chunk-000/file-000.mp4"


def _write(root: Path, invert: bool = False) -> Path:
    w = LeRobotWriter(root, fps=TINY_FPS, features=TINY_FEATURES, robot_type="sawyer")
    for ep, t in enumerate(TINY_LENGTHS):
        d = tiny_episode(ep, t)
        if invert:
            d = {k: 255 - v if k.startswith("observation.images") else v for k, v in d.items()}
        w.add_episode(d, TINY_TASKS[ep % len(TINY_TASKS)])
    w.finalize()
    return root


@pytest.fixture
def tok():
    torch.manual_seed(0)
    return FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))


def test_a_replaced_video_is_encoded_again(tmp_path, tok):
    a, b = _write(tmp_path / "a"), _write(tmp_path / "b", invert=True)
    old = encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    other = encode_camera(LeRobotMeta.load(b), "corner", tok, 16)
    shutil.copyfile(b / VIDEO, a / VIDEO)  # same frame count and timestamps, other pixels; info.json unchanged
    new = encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    assert not torch.allclose(new, old) and torch.equal(new, other)


def test_a_touched_video_gets_a_new_key_and_an_unchanged_one_hits(tmp_path, tok, monkeypatch):
    a = _write(tmp_path / "a")
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    calls = []
    orig = tok.encode
    monkeypatch.setattr(tok, "encode", lambda *x, **k: calls.append(1) or orig(*x, **k))
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    assert not calls  # cache hit
    st = os.stat(a / VIDEO)
    os.utime(a / VIDEO, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    assert calls  # re-encoded
    calls.clear()
    encode_camera(LeRobotMeta.load(a), "corner", tok, 32)  # another image size is another entry
    assert calls


def test_a_missing_video_is_an_error_even_when_cached(tmp_path, tok):
    a = _write(tmp_path / "a")
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    (a / VIDEO).unlink()
    with pytest.raises(DatasetError, match=r"missing file .*observation\.images\.corner/chunk-000/file-000\.mp4"):
        encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
