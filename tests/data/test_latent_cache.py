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
from vidman.data.latents import encode_camera
from tests.helpers.lerobot_fixtures import TINY_FEATURES, TINY_FPS, TINY_LENGTHS, TINY_TASKS, tiny_episode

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


def test_an_interrupted_encode_continues_after_its_last_chunk(tmp_path, tok, monkeypatch):
    a = _write(tmp_path / "a")  # 60 frames: chunks of 16 -> 16, 16, 16, 12
    meta = LeRobotMeta.load(a)
    whole = encode_camera(meta, "corner", tok, 16, chunk=16).clone()
    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "fresh"))
    orig, calls = tok.encode, []

    def dies_on_third(x, *k, **kw):
        calls.append(len(x))
        if len(calls) == 3:
            raise KeyboardInterrupt
        return orig(x, *k, **kw)

    monkeypatch.setattr(tok, "encode", dies_on_third)
    with pytest.raises(KeyboardInterrupt):
        encode_camera(meta, "corner", tok, 16, chunk=16)
    (prog,) = (tmp_path / "fresh").rglob("progress.json")
    assert '"frames": 32' in prog.read_text()
    calls.clear()
    monkeypatch.setattr(tok, "encode", lambda x, *k, **kw: calls.append(len(x)) or orig(x, *k, **kw))
    resumed = encode_camera(meta, "corner", tok, 16, chunk=16)
    assert calls == [16, 12] and torch.equal(resumed, whole)  # only the missing chunks, same latents
    assert not list((tmp_path / "fresh").rglob("progress.json")) and list((tmp_path / "fresh").rglob("latents.npy"))


def test_float16_latents_halve_the_cache_and_batches_stay_float32(tmp_path, tok):
    from vidman.config import WindowConfig
    from vidman.data.latents import encode_datasets
    from vidman.data.windows import WindowSource
    class Text:
        def encode(self, texts):
            return torch.zeros(len(texts), 1, 8), torch.ones(len(texts), 1, dtype=torch.bool)

    a, b = _write(tmp_path / "a"), _write(tmp_path / "b", invert=True)
    d32 = encode_datasets([str(a), str(b)], ("corner",), tok, Text(), 16, with_actions=False)
    d16 = encode_datasets([str(a), str(b)], ("corner",), tok, Text(), 16, with_actions=False, latent_dtype="float16")
    assert len(d16.latents["corner"]) == 120 and d16.latents["corner"].parts[0].dtype == torch.float16
    w = WindowConfig(cameras=("corner",))
    idx = np.array([0, 59, 60, 119])  # both datasets, episode edges
    v32, v16 = (WindowSource(d, w, with_actions=False).batch(idx)["video"] for d in (d32, d16))
    assert v16.dtype == torch.float32 and torch.allclose(v16, v32, atol=2e-3 * v32.abs().max())
    lat = d32.latents["corner"]  # ConcatLatents: global frame 61 is frame 1 of the second dataset
    assert torch.equal(lat[torch.tensor([[0, 61]])], torch.stack([lat.parts[0][0], lat.parts[1][1]])[None])


def test_concurrent_encodes_of_one_camera_write_it_once(tmp_path, tok, monkeypatch):
    """Two runs (or ranks) sharing a cache: one encodes, the other waits for its file."""
    import threading
    import time

    a = _write(tmp_path / "a")
    orig, calls = tok.encode, []

    def slow(x, *k, **kw):
        calls.append(len(x))
        time.sleep(0.05)
        return orig(x, *k, **kw)

    monkeypatch.setattr(tok, "encode", slow)
    out = [None, None]

    def run(i):
        out[i] = encode_camera(LeRobotMeta.load(a), "corner", tok, 16, chunk=16)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [16, 16, 16, 12] and torch.equal(out[0], out[1])


def test_unchanged_files_are_not_read_again_to_key_the_cache(tmp_path, tok, monkeypatch):
    import vidman.data.latents as data_mod

    a = _write(tmp_path / "a")
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    reads = []
    orig = data_mod.file_identity
    monkeypatch.setattr(data_mod, "file_identity", lambda p, *k: reads.append(p) or orig(p, *k))
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    assert reads == []  # stat only
    shutil.copyfile(a / VIDEO, tmp_path / "copy.mp4")
    os.replace(tmp_path / "copy.mp4", a / VIDEO)  # same bytes, but a new file (inode, mtime): read again
    encode_camera(LeRobotMeta.load(a), "corner", tok, 16)
    assert reads == [a / VIDEO]


def test_unreadable_leftovers_of_an_encode_start_it_again(tmp_path, tok, monkeypatch):
    a = _write(tmp_path / "a")
    whole = encode_camera(LeRobotMeta.load(a), "corner", tok, 16, chunk=16).clone()
    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "fresh"))
    import vidman.data.latents as data_mod

    root = data_mod.cache_root() / "latents" / data_mod.camera_fingerprint(LeRobotMeta.load(a), "observation.images.corner")
    entry = root / tok.identity / "16-float32"
    entry.mkdir(parents=True)
    (entry / "latents.partial.npy").write_bytes(b"truncated")
    (entry / "progress.json").write_text('{"frames": 32, "chunk": 16}')
    assert torch.equal(encode_camera(LeRobotMeta.load(a), "corner", tok, 16, chunk=16), whole)
