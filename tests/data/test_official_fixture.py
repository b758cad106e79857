"""A dataset laid out byte-for-byte the way lerobot 0.4 writes v3.0, built here WITHOUT vidman's writer.

How the fixture is produced (mirrors lerobot ``LeRobotDataset.save_episode`` + ``finalize``):
- data/chunk-000/file-000.parquet: HF-datasets schema: vectors as ``fixed_size_list<float>[n]``, the
  (1,)-shaped defaults as plain scalars, an ``image`` feature as ``struct<bytes: binary, path: string>``
  holding PNG bytes, plus the ``huggingface`` schema metadata that datasets attaches.
- videos/<key>/chunk-000/file-000.mp4: AV1 via libsvtav1 with lerobot's encoder settings
  (``-g 2 -crf 30 -pix_fmt yuv420p``), the two episodes back to back in one file.
- meta/episodes/chunk-000/file-000.parquet: ``pa.Table.from_pydict`` of the per-episode dicts
  (episode_index, tasks, length, data/*, dataset_from/to_index, videos/<key>/*, stats/<key>/*,
  meta/episodes/*) as lerobot's ``_flush_metadata_buffer`` does.
- meta/tasks.parquet: what pandas writes for ``DataFrame({"task_index": [...]}, index=tasks)``.
- meta/info.json / stats.json: lerobot's ``create_empty_dataset_info`` fields and ``serialize_dict`` stats.
"""

from __future__ import annotations

import io
import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from vidman.data.lerobot import LeRobotMeta, decode_frames, read_columns

FPS, H, W = 15, 32, 48
LENGTHS = [11, 8]
TASKS = ["Pick the cube", "Stack the cubes"]


def _frames(t: int, ep: int) -> np.ndarray:
    lv = (30 + 80 * ep + 9 * np.arange(t)) % 250
    return np.broadcast_to(lv[:, None, None, None], (t, H, W, 3)).astype(np.uint8)


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _encode_av1(path: Path, frames: np.ndarray) -> None:
    with av.open(str(path), "w") as c:
        s = c.add_stream("libsvtav1", rate=FPS, options={"g": "2", "crf": "30", "preset": "12"})
        s.codec_context.width, s.codec_context.height, s.codec_context.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = Fraction(1, FPS)
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            c.mux(s.encode(f))
        c.mux(s.encode(None))


def _stats(x: np.ndarray, image: bool = False) -> dict:
    if image:
        x = x.transpose(0, 3, 1, 2).astype(np.float64)  # (T, 3, H, W)
        st = {k: f(x, axis=(0, 2, 3), keepdims=True)[0] / 255 for k, f in
              [("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)]}
    else:
        keep = x.ndim == 1
        st = {k: f(x, axis=0, keepdims=keep) for k, f in
              [("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)]}
    return {**st, "count": np.array([len(x)])}


def build_official_fixture(root: Path) -> dict:
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    vdir = root / "videos/observation.images.top/chunk-000"
    vdir.mkdir(parents=True)
    n = sum(LENGTHS)
    video = np.concatenate([_frames(t, e) for e, t in enumerate(LENGTHS)])
    wrist = 255 - video
    _encode_av1(vdir / "file-000.mp4", video)
    ep_index = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    frame_index = np.concatenate([np.arange(t) for t in LENGTHS])
    rng = np.random.default_rng(0)
    state = rng.normal(size=(n, 6)).astype(np.float32)
    action = rng.normal(size=(n, 6)).astype(np.float32)
    cols = {
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), 6),
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 6),
        "observation.images.wrist": pa.array([{"bytes": _png(im), "path": f"frame_{i:06d}.png"}
                                              for i, im in enumerate(wrist)],
                                             pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        "timestamp": pa.array((frame_index / FPS).astype(np.float32)),
        "frame_index": pa.array(frame_index.astype(np.int64)),
        "episode_index": pa.array(ep_index.astype(np.int64)),
        "index": pa.array(np.arange(n, dtype=np.int64)),
        "task_index": pa.array(ep_index.astype(np.int64)),
    }
    hf = {"info": {"features": {
        "action": {"feature": {"dtype": "float32", "_type": "Value"}, "length": 6, "_type": "Sequence"},
        "observation.state": {"feature": {"dtype": "float32", "_type": "Value"}, "length": 6, "_type": "Sequence"},
        "observation.images.wrist": {"_type": "Image"},
        **{k: {"dtype": "int64" if k != "timestamp" else "float32", "_type": "Value"}
           for k in ["timestamp", "frame_index", "episode_index", "index", "task_index"]}}}}
    table = pa.table(cols).replace_schema_metadata({b"huggingface": json.dumps(hf).encode()})
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")

    rows, start, ep_stats = [], 0, []
    for e, t in enumerate(LENGTHS):
        sl = slice(start, start + t)
        st = {"action": _stats(action[sl]), "observation.state": _stats(state[sl]),
              "observation.images.top": _stats(video[sl], image=True),
              "observation.images.wrist": _stats(wrist[sl], image=True),
              "timestamp": _stats(frame_index[sl] / FPS), "frame_index": _stats(frame_index[sl]),
              "episode_index": _stats(ep_index[sl]), "index": _stats(np.arange(n)[sl]),
              "task_index": _stats(ep_index[sl])}
        ep_stats.append(st)
        row = {"episode_index": e, "tasks": [TASKS[e]], "length": t, "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": start, "dataset_to_index": start + t,
               "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": 0,
               "videos/observation.images.top/from_timestamp": start / FPS,
               "videos/observation.images.top/to_timestamp": (start + t) / FPS}
        row |= {f"stats/{k}/{s}": v.tolist() for k, d in st.items() for s, v in d.items()}
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        rows.append(row)
        start += t
    pq.write_table(pa.Table.from_pydict({k: [r[k] for r in rows] for k in rows[0]}),
                   root / "meta/episodes/chunk-000/file-000.parquet")

    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
         "metadata": None}], "pandas_version": "2.3.3"}
    tasks = pa.table({"task_index": [0, 1], "__index_level_0__": TASKS})
    pq.write_table(tasks.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}),
                   root / "meta/tasks.parquet")

    stats = {k: {s: np.mean([ep[k][s] for ep in ep_stats], axis=0).tolist() for s in ep_stats[0][k]}
             for k in ep_stats[0]}
    (root / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    video_info = {"video.height": H, "video.width": W, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                  "video.is_depth_map": False, "video.fps": FPS, "video.channels": 3, "has_audio": False}
    info = {
        "codebase_version": "v3.0", "robot_type": "so100_follower", "total_episodes": 2, "total_frames": n,
        "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "fps": FPS, "splits": {"train": "0:2"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "action": {"dtype": "float32", "shape": [6], "names": [f"j{i}.pos" for i in range(6)]},
            "observation.state": {"dtype": "float32", "shape": [6], "names": [f"j{i}.pos" for i in range(6)]},
            "observation.images.top": {"dtype": "video", "shape": [H, W, 3],
                                       "names": ["height", "width", "channels"], "info": video_info},
            "observation.images.wrist": {"dtype": "image", "shape": [H, W, 3],
                                         "names": ["height", "width", "channels"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return {"video": video, "wrist": wrist, "state": state, "action": action}


@pytest.fixture
def official(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "official"
    return root, build_official_fixture(root)


def test_official_meta(official):
    root, _ = official
    meta = LeRobotMeta.load(root)
    assert meta.tasks == TASKS and meta.total_frames == sum(LENGTHS) and meta.fps == FPS
    assert meta.camera_keys == ["observation.images.top", "observation.images.wrist"]
    assert meta.image_size("observation.images.top") == (H, W)
    assert meta.stats["observation.images.top"]["mean"].shape == (3, 1, 1)
    assert meta.episodes[1]["videos/observation.images.top/from_timestamp"] == pytest.approx(LENGTHS[0] / FPS)


def test_official_frames_av1_and_png(official):
    root, src = official
    meta = LeRobotMeta.load(root)
    g = LENGTHS[0] + 1  # second frame of episode 1
    top = decode_frames(meta, "observation.images.top")  # AV1 video: lossy
    assert top.shape == (sum(LENGTHS), H, W, 3) and top.dtype == np.uint8
    np.testing.assert_allclose(top[[LENGTHS[0], g]].astype(np.float64), src["video"][[LENGTHS[0], g]], atol=4)
    wrist = decode_frames(meta, "observation.images.wrist")  # PNG: lossless
    np.testing.assert_array_equal(wrist[[g, g + 1]], src["wrist"][[g, g + 1]])
    cols = read_columns(root, ["action", "task_index"])
    np.testing.assert_array_equal(cols["action"][g : g + 3], src["action"][g : g + 3])
    assert meta.tasks[cols["task_index"][g]] == TASKS[1]
    cols = read_columns(root, ["observation.state", "task_index"])
    np.testing.assert_array_equal(cols["observation.state"], src["state"])
