"""A folder of video files and its JSON Lines index as a stage-1 dataset (vidman/data/video_folder.py)."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
import torch

import vidman.data.video_folder as video_folder
from vidman.data.frames import resize_frames
from vidman.data.latents import cache_root, encode_datasets
from vidman.data.lerobot import DatasetError
from vidman.data.video import decode_all, encode_frames
from vidman.data.video_folder import VideoFolder
from vidman.models.vae import FrameTokenizer, VAEConfig

FPS = 10  # the tiny LeRobot fixtures' rate, so the two kinds mix


class FakeText:
    def encode(self, texts):
        return torch.ones(len(texts), 1, 8), torch.ones(len(texts), 1, dtype=torch.bool)


@pytest.fixture
def tok():
    torch.manual_seed(0)
    return FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))


def clip(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """(n, h, w, 3) uint8: a smooth gradient that moves, so H.264 keeps it close."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([np.stack([(x * 7 + t * 11 + seed * 40) % 256, (y * 5 + seed * 90) % 256,
                               np.full_like(x, 60 + 10 * t)], -1) for t in range(n)]).astype(np.uint8)


def write_index(root: Path, rows: list[dict | str]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    index = root / "index.jsonl"
    index.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return index


@pytest.fixture
def folder(tmp_path) -> Path:
    """Two clips of different sizes (12 frames 24x32, 9 frames 32x32) and their index."""
    (tmp_path / "clips").mkdir()
    encode_frames(tmp_path / "clips" / "a.mp4", clip(12, 24, 32, 0), FPS)
    encode_frames(tmp_path / "clips" / "b.mp4", clip(9, 32, 32, 1), FPS)
    return write_index(tmp_path, [{"path": "clips/a.mp4", "instruction": "open the drawer"}, "",
                                  {"path": "clips/b.mp4", "instruction": "close the drawer"}])


def test_an_index_reads_its_videos_in_order_in_blocks(folder, monkeypatch):
    v = VideoFolder.load(folder)
    assert [e["length"] for e in v.episodes] == [12, 9] and v.sizes == [(24, 32), (32, 32)]
    assert v.fps == FPS and v.tasks == ["open the drawer", "close the drawer"] and v.lines == [1, 3]
    cols = v.read_columns(["episode_index", "task_index", "frame_index"])
    assert cols["episode_index"].tolist() == [0] * 12 + [1] * 9 and cols["task_index"].tolist() == [0] * 12 + [1] * 9
    assert cols["frame_index"].tolist() == list(range(12)) + list(range(9))
    monkeypatch.setattr(video_folder, "BLOCK", 5)  # long videos are read a block at a time
    blocks = list(v.iter_frames())
    assert [(e, len(f)) for e, f in blocks] == [(0, 5), (0, 5), (0, 2), (1, 5), (1, 4)]
    for e, name in enumerate(("a", "b")):
        got = np.concatenate([f for k, f in blocks if k == e])
        np.testing.assert_array_equal(got, decode_all(folder.parent / "clips" / f"{name}.mp4"))
    with pytest.raises(DatasetError, match="no \\['action'\\]"):
        v.read_columns(["action"])


def test_the_latent_cache_holds_every_frame_of_the_videos(folder, tok):
    data = encode_datasets([str(folder)], ("primary",), tok, FakeText(), 16, with_actions=False)
    lat = data.latents["primary"]
    assert lat.shape[0] == 21 and data.tasks == ["open the drawer", "close the drawer"]
    assert data.ep_from.tolist() == [0] * 12 + [12] * 9 and data.fps == FPS
    with torch.inference_mode():  # each video's frames, resized by the one frame policy and encoded
        want = torch.cat([tok.encode(resize_frames(torch.from_numpy(decode_all(folder.parent / "clips" / n)), 16))
                          for n in ("a.mp4", "b.mp4")])
    torch.testing.assert_close(torch.as_tensor(np.asarray(lat)), want, rtol=1e-5, atol=1e-5)
    (npy,) = (cache_root() / "latents" / VideoFolder.load(folder).identity).rglob("latents.npy")
    assert np.load(npy, mmap_mode="r").shape[0] == 21


def test_a_changed_video_changes_the_key_and_its_latents(folder, tok):
    before = VideoFolder.load(folder)
    old = np.asarray(encode_datasets([str(folder)], ("primary",), tok, FakeText(), 16, with_actions=False).latents["primary"])
    encode_frames(folder.parent / "clips" / "b.mp4", 255 - clip(9, 32, 32, 1), FPS)  # same length and size
    after = VideoFolder.load(folder)
    assert after.identity != before.identity and after.episodes == before.episodes
    new = np.asarray(encode_datasets([str(folder)], ("primary",), tok, FakeText(), 16, with_actions=False).latents["primary"])
    np.testing.assert_allclose(new[:12], old[:12], rtol=1e-5, atol=1e-5)  # video a: the same frames
    assert not np.allclose(new[12:], old[12:])  # video b: encoded again


def test_an_index_mixes_with_a_lerobot_dataset(folder, tok, tiny_dataset):
    data = encode_datasets([str(tiny_dataset), str(folder)], ("corner",), tok, FakeText(), 16, with_actions=False)
    assert len(data) == 60 + 21 and data.dataset.tolist() == [0] * 60 + [1] * 21
    assert data.episode[-21:].tolist() == [3] * 12 + [4] * 9  # after the LeRobot dataset's 3 episodes
    assert data.tasks == ["pick up the block", "open the drawer", "close the drawer"]  # one table, keyed by text
    assert data.task[-21:].tolist() == [1] * 12 + [2] * 9


def test_an_index_is_one_view_for_stage_1(folder, tok, tmp_path):
    with pytest.raises(ValueError, match="not stage 2"):
        encode_datasets([str(folder)], ("primary",), tok, FakeText(), 16, with_actions=True)
    with pytest.raises(ValueError, match="one camera, not the 2 cameras"):
        encode_datasets([str(folder)], ("a", "b"), tok, FakeText(), 16, with_actions=False)
    named = write_index(folder.parent / "named", [{"path": "../clips/a.mp4", "instruction": "x", "camera": "wrist"}])
    assert VideoFolder.load(named).camera_key("wrist") == "wrist"
    with pytest.raises(DatasetError, match="camera 'wrist'.*not 'corner'.*--cameras wrist"):
        encode_datasets([str(named)], ("corner",), tok, FakeText(), 16, with_actions=False)


def _ts(path: Path, sizes: list[tuple[int, int]]) -> None:
    """An MPEG-TS file whose frame size changes mid-stream (segments appended, each with its own SPS)."""
    data = b""
    for i, (h, w) in enumerate(sizes):
        part = path.with_suffix(f".{i}.ts")
        with av.open(str(part), "w", format="mpegts") as c:
            s = c.add_stream("libx264", rate=FPS)
            s.codec_context.width, s.codec_context.height, s.codec_context.pix_fmt = w, h, "yuv420p"
            s.codec_context.time_base = Fraction(1, FPS)
            for t, img in enumerate(clip(4, h, w, i)):
                f = av.VideoFrame.from_ndarray(img, format="rgb24")
                f.pts = t
                c.mux(s.encode(f))
            c.mux(s.encode(None))
        data += part.read_bytes()
    path.write_bytes(data)


BAD_INDEXES = {  # lines after a good first line -> what the error names
    "not json": (['{"path": "clips/a.mp4", instruction'], r"index.jsonl line 2: not valid JSON"),
    "not an object": (['["clips/a.mp4"]'], r"line 2: a JSON list, not an object"),
    "unknown key": ([{"path": "clips/a.mp4", "instruction": "x", "instrution": "y"}], r"line 2: unknown key 'instrution'"),
    "no path": ([{"instruction": "x"}], r"line 2: no 'path'"),
    "no instruction": ([{"path": "clips/a.mp4"}], r"line 2: no 'instruction'"),
    "empty instruction": ([{"path": "clips/a.mp4", "instruction": "  "}], r"line 2: an empty instruction"),
    "bad camera": ([{"path": "clips/a.mp4", "instruction": "x", "camera": 3}], r"line 2: 'camera' 3"),
    "missing file": ([{"path": "clips/nope.mp4", "instruction": "x"}], r"line 2: \"path\" 'clips/nope.mp4': no such file"),
    "unreadable": ([{"path": "clips/junk.mp4", "instruction": "x"}], r"line 2: \"path\" 'clips/junk.mp4': cannot open video"),
    "other fps": ([{"path": "clips/fast.mp4", "instruction": "x"}], r"line 2: \"path\" 'clips/fast.mp4' runs at 25 fps, line 1's"),
    "size changes": ([{"path": "clips/resized.ts", "instruction": "x"}], r"line 2: .*frame 4 is 16x16, the frames before it 24x32"),
    "two cameras": ([{"path": "clips/a.mp4", "instruction": "x", "camera": "wrist"}], r"line 2: camera 'wrist', but line 1"),
}


@pytest.mark.parametrize("case", list(BAD_INDEXES))
def test_a_bad_index_names_the_file_the_line_and_the_key(folder, case):
    clips = folder.parent / "clips"
    (clips / "junk.mp4").write_bytes(b"not a video at all" * 10)
    encode_frames(clips / "fast.mp4", clip(4, 24, 32, 0), 25)
    _ts(clips / "resized.ts", [(24, 32), (16, 16)])
    lines, match = BAD_INDEXES[case]
    bad = write_index(folder.parent, [{"path": "clips/a.mp4", "instruction": "open the drawer"}, *lines])
    with pytest.raises(DatasetError, match=match):
        VideoFolder.load(bad)


def test_an_empty_or_missing_index_says_what_an_index_is(tmp_path):
    with pytest.raises(DatasetError, match="lists no videos.*instruction"):
        VideoFolder.load(write_index(tmp_path, ["", "  "]))
    with pytest.raises(DatasetError, match="no such video index"):
        VideoFolder.load(tmp_path / "none.jsonl")
