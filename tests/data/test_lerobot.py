"""LeRobot v3.0 writer -> reader round trips and every bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from vidman.data.lerobot import (
    INCOMPLETE_MARKER,
    DatasetError,
    LeRobotMeta,
    LeRobotWriter,
    decode_video,
    read_columns,
)

from tests.helpers.lerobot_fixtures import TINY_FEATURES, TINY_FPS, TINY_LENGTHS, TINY_TASKS, tiny_episode, write_tiny_dataset

STARTS = np.cumsum([0, *TINY_LENGTHS])  # global index of each episode's first frame


def brightness(img: torch.Tensor | np.ndarray) -> float:
    """Mean of the bottom-right quarter (outside the fixed corner patch), on the 0..255 scale."""
    x = torch.as_tensor(img).float()
    if x.max() <= 1.0:
        x = x * 255
    if x.shape[-1] == 3:  # HWC
        return float(x[..., 16:, 16:, :].mean())
    return float(x[..., :, 16:, 16:].mean())


def level(ep: int, frame: int, cam: int = 0) -> float:
    return float((40 + 60 * ep + 6 * frame + 17 * cam) % 250)


def test_meta_layout_and_columns(tiny_dataset: Path):
    meta = LeRobotMeta.load(tiny_dataset)
    assert meta.fps == TINY_FPS and meta.total_episodes == 3 and meta.total_frames == sum(TINY_LENGTHS)
    assert meta.tasks == ["pick up the block", "open the drawer"]
    assert meta.camera_keys == ["observation.images.corner", "observation.images.gripperPOV"]
    for f in ["meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet", "videos/observation.images.corner/chunk-000/file-000.mp4"]:
        assert (tiny_dataset / f).is_file(), f
    assert not (tiny_dataset / INCOMPLETE_MARKER).exists() and not (tiny_dataset / ".staging").exists()
    info = json.loads((tiny_dataset / "meta/info.json").read_text())
    for k in ["codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
              "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path"]:
        assert k in info, k
    vinfo = info["features"]["observation.images.corner"]["info"]
    assert vinfo["video.codec"] == "h264" and vinfo["video.pix_fmt"] == "yuv420p" and vinfo["video.height"] == 32
    ep_cols = set(pq.read_schema(tiny_dataset / "meta/episodes/chunk-000/file-000.parquet").names)
    for c in ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
              "dataset_to_index", "videos/observation.images.corner/from_timestamp",
              "videos/observation.images.corner/to_timestamp", "stats/action/mean", "stats/action/count",
              "meta/episodes/chunk_index", "meta/episodes/file_index"]:
        assert c in ep_cols, c
    for e, ep in enumerate(meta.episodes):
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (STARTS[e], STARTS[e + 1])
        assert ep["videos/observation.images.corner/from_timestamp"] == pytest.approx(STARTS[e] / TINY_FPS)
        assert ep["tasks"] == [TINY_TASKS[e]]
    tasks = pq.read_table(tiny_dataset / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


def test_stats_match_numpy(tiny_dataset: Path):
    meta = LeRobotMeta.load(tiny_dataset)
    actions = np.concatenate([tiny_episode(e, t)["action"] for e, t in enumerate(TINY_LENGTHS)])
    st = meta.stats["action"]
    np.testing.assert_allclose(st["mean"], actions.mean(0), atol=1e-5)
    np.testing.assert_allclose(st["std"], actions.std(0), atol=1e-5)
    np.testing.assert_allclose(st["min"], actions.min(0))
    assert st["count"].tolist() == [sum(TINY_LENGTHS)]
    ep1 = meta.episode_stats[1]["action"]
    np.testing.assert_allclose(ep1["max"], tiny_episode(1, TINY_LENGTHS[1])["action"].max(0))
    img = meta.stats["observation.images.corner"]
    assert img["mean"].shape == (3, 1, 1) and 0 <= img["min"].min() and img["max"].max() <= 1
    assert meta.stats["index"]["max"].tolist() == [sum(TINY_LENGTHS) - 1]


def test_episode_subset(tiny_dataset: Path):
    cols = read_columns(tiny_dataset, ["index", "episode_index"], episodes=[2])
    assert cols["index"].tolist() == list(range(STARTS[2], STARTS[3])) and set(cols["episode_index"].tolist()) == {2}
    cols = read_columns(tiny_dataset, ["action", "episode_index"], episodes=[0, 2])
    assert cols["action"].shape == (TINY_LENGTHS[0] + TINY_LENGTHS[2], 4)
    assert set(cols["episode_index"].tolist()) == {0, 2}


def test_decode_video_bulk(tiny_dataset: Path):
    meta = LeRobotMeta.load(tiny_dataset)
    frames = decode_video(meta, "observation.images.corner")
    assert frames.shape == (sum(TINY_LENGTHS), 32, 32, 3) and frames.dtype == np.uint8
    levels = [level(e, i) for e, t in enumerate(TINY_LENGTHS) for i in range(t)]
    np.testing.assert_allclose([brightness(f) for f in frames], levels, atol=3)
    sub = decode_video(meta, "observation.images.corner", episodes=[2])
    assert len(sub) == TINY_LENGTHS[2] and brightness(sub[0]) == pytest.approx(level(2, 0), abs=3)


def test_av1_round_trip(tmp_path: Path):
    root = write_tiny_dataset(tmp_path / "av1", codec="av1", lengths=(12, 9))
    meta = LeRobotMeta.load(root)
    assert meta.features["observation.images.corner"]["info"]["video.codec"] == "av1"
    frames = decode_video(meta, "observation.images.corner")[[12 + 3, 12 + 4]]  # episode 1, frames 3 and 4
    assert [brightness(f) for f in frames] == pytest.approx([level(1, 3), level(1, 4)], abs=4)


# ---------------------------------------------------------------------------------------- bad input


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_info_json(tiny_dataset: Path, tmp_path: Path):
    root = _copy(tiny_dataset, tmp_path / "a")
    (root / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"corrupt JSON in .*info\.json"):
        LeRobotMeta.load(root)
    info = json.loads((tiny_dataset / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.0"}))
    with pytest.raises(DatasetError, match=r"info\.json.*'v2\.0' is not read here.*'v3\.0' and 'v2\.1'"):
        LeRobotMeta.load(root)
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))  # a v3.0 layout
    with pytest.raises(DatasetError, match=r"missing file .*meta/tasks\.jsonl"):
        LeRobotMeta.load(root)
    (root / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"missing file .*info\.json"):
        LeRobotMeta.load(root)


def test_bad_parquet_files(tiny_dataset: Path, tmp_path: Path):
    root = _copy(tiny_dataset, tmp_path / "b")
    ep = root / "meta/episodes/chunk-000/file-000.parquet"
    ep.write_bytes(b"garbage" * 10)
    with pytest.raises(DatasetError, match=r"corrupt parquet file .*episodes/chunk-000/file-000\.parquet"):
        LeRobotMeta.load(root)
    ep.unlink()
    with pytest.raises(DatasetError, match=r"no episodes parquet under .*meta/episodes"):
        LeRobotMeta.load(root)
    root = _copy(tiny_dataset, tmp_path / "c")
    data = root / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[: 100])
    with pytest.raises(DatasetError, match=r"corrupt parquet file .*data/chunk-000/file-000\.parquet"):
        read_columns(root, ["action"])
    data.unlink()
    with pytest.raises(DatasetError, match=r"missing file .*data/chunk-000/file-000\.parquet"):
        read_columns(root, ["action"])
    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(DatasetError, match=r"missing file .*tasks\.parquet"):
        LeRobotMeta.load(root)


def test_bad_videos(tiny_dataset: Path, tmp_path: Path):
    root = _copy(tiny_dataset, tmp_path / "d")
    mp4 = root / "videos/observation.images.corner/chunk-000/file-000.mp4"
    mp4.write_bytes(b"\x00" * 64)
    with pytest.raises(DatasetError, match=r"file-000\.mp4"):
        decode_video(LeRobotMeta.load(root), "observation.images.corner")
    mp4.unlink()
    with pytest.raises(DatasetError, match=r"video file not found: .*corner/chunk-000/file-000\.mp4"):
        decode_video(LeRobotMeta.load(root), "observation.images.corner")


def test_bad_keys(tiny_dataset: Path):
    with pytest.raises(DatasetError, match=r"unknown feature key 'observation\.images\.top'"):
        decode_video(LeRobotMeta.load(tiny_dataset), "observation.images.top")
    with pytest.raises(DatasetError, match=r"unknown feature key 'nope'"):
        read_columns(tiny_dataset, ["nope"])


def test_writer_refuses_existing_dataset_and_bad_episodes(tiny_dataset: Path, tmp_path: Path):
    with pytest.raises(DatasetError, match=r"already holds a finished dataset"):
        LeRobotWriter(tiny_dataset, fps=TINY_FPS, features=TINY_FEATURES)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    with pytest.raises(DatasetError, match=r"output directory .*junk is not empty"):
        LeRobotWriter(tmp_path / "junk", fps=TINY_FPS, features=TINY_FEATURES)
    w = LeRobotWriter(tiny_dataset, fps=TINY_FPS, features=TINY_FEATURES, overwrite=True)
    ep = tiny_episode(0, 5)
    with pytest.raises(ValueError, match=r"missing \['action'\]"):
        w.add_episode({k: v for k, v in ep.items() if k != "action"}, "t")
    with pytest.raises(ValueError, match=r"'action' must have shape \(T, 4\)"):
        w.add_episode({**ep, "action": ep["action"][:, :3]}, "t")
    with pytest.raises(ValueError, match=r"uint8"):
        w.add_episode({**ep, "observation.images.corner": ep["observation.images.corner"].astype(np.float32)}, "t")
    with pytest.raises(ValueError, match=r"same number"):
        w.add_episode({**ep, "action": ep["action"][:4]}, "t")
    with pytest.raises(ValueError, match=r"NaN"):
        w.add_episode({**ep, "action": np.full_like(ep["action"], np.nan)}, "t")


def test_interrupted_write_is_incomplete_and_resumable(tmp_path: Path):
    root = tmp_path / "crash"
    w = LeRobotWriter(root, fps=TINY_FPS, features=TINY_FEATURES)
    w.add_episode(tiny_episode(0, 8), "task a")
    w.add_episode(tiny_episode(1, 6), "task b")
    (root / ".staging" / "episode-000002").mkdir()  # a half-written third episode when the process died
    (root / ".staging" / "episode-000002" / "data.parquet").write_bytes(b"partial")
    del w
    with pytest.raises(DatasetError, match=r"incomplete"):
        LeRobotMeta.load(root)
    with pytest.raises(DatasetError, match=r"incomplete dataset .*resume=True"):
        LeRobotWriter(root, fps=TINY_FPS, features=TINY_FEATURES)
    with pytest.raises(DatasetError, match=r"cannot resume .*settings differ"):
        LeRobotWriter(root, fps=TINY_FPS + 1, features=TINY_FEATURES, resume=True)
    w = LeRobotWriter(root, fps=TINY_FPS, features=TINY_FEATURES, resume=True)
    assert w.num_episodes == 2 and w.num_frames == 14
    assert w.add_episode(tiny_episode(2, 7), "task a") == 2
    meta = w.finalize()
    assert meta.total_episodes == 3 and meta.total_frames == 21 and meta.tasks == ["task a", "task b"]
    cols = read_columns(root, ["episode_index", "task_index"])
    assert cols["episode_index"][14] == 2 and meta.tasks[cols["task_index"][14]] == "task a"
    frames = decode_video(meta, "observation.images.corner")
    assert brightness(frames[14]) == pytest.approx(level(2, 0), abs=3)
    assert brightness(frames[13]) == pytest.approx(level(1, 5), abs=3)
