"""Datasets vidman did not write: the committed fixtures made by the official lerobot 0.6.1
(tests/fixtures/make_lerobot_fixtures.py), read through vidman only."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vidman.data.info import dataset_info
from vidman.data.lerobot import DatasetError, LeRobotMeta, camera_name, decode_frames, iter_frames, read_columns

FIXTURES = Path(__file__).parents[1] / "fixtures" / "lerobot"
WRIST = FIXTURES / "v30_image_wrist"  # video observation.image + PNG observation.wrist, 48x64, state 8, action 7
BIMANUAL = FIXTURES / "v30_bimanual_nostate"  # observation.images.{top (32x48 video), left_wrist (32x32 PNG)}, action 14
MULTIFILE = FIXTURES / "v30_multifile"  # one data file and one mp4 per episode, 2 files per chunk directory


def level(ep: int, i: int, cam: int) -> int:  # as make_lerobot_fixtures.level
    return (40 + 50 * ep + 7 * i + 30 * cam) % 200 + 20


def copy(src: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(src, tmp_path / src.name))


def test_fixture_metadata_as_lerobot_wrote_it():
    m = LeRobotMeta.load(WRIST)
    assert m.fps == 10 and m.tasks == ["pick the cube", "open the drawer", "push the button"]
    assert m.camera_keys == ["observation.image", "observation.wrist"] and m.image_size("observation.image") == (48, 64)
    assert [e["length"] for e in m.episodes] == [14, 11, 12, 9]
    task = read_columns(m, ["task_index"])["task_index"]  # per-frame task indices, task 0 twice
    assert task.tolist() == [0] * 14 + [1] * 11 + [0] * 12 + [2] * 9
    b = LeRobotMeta.load(BIMANUAL)
    assert "observation.state" not in b.features and b.shape("action") == (14,) and b.fps == 15


@pytest.mark.parametrize("root", [WRIST, BIMANUAL, MULTIFILE])
def test_video_and_image_cameras_decode_episode_by_episode(root):
    m = LeRobotMeta.load(root)
    for cam, key in enumerate(m.camera_keys):
        seen = []
        for ep, frames in iter_frames(m, key):
            h, w = m.image_size(key)
            assert frames.dtype == np.uint8 and frames.shape == (m.episodes[ep]["length"], h, w, 3)
            left = frames[:, :, : w // 2].mean((1, 2, 3))
            right = frames[:, :, w // 2 + 2 :].mean((1, 2, 3))
            want = np.array([level(ep, i, cam) for i in range(len(frames))])
            tol = 0 if m.features[key]["dtype"] == "image" else 6  # PNG is lossless, AV1 is not
            assert np.abs(left - want).max() <= tol + 0.5 and np.abs(right - (255 - want)).max() <= tol + 3
            seen.append(ep)
        assert seen == list(range(m.total_episodes))
        assert len(decode_frames(m, key)) == m.total_frames


def test_cameras_by_short_name_or_full_key():
    m = LeRobotMeta.load(WRIST)
    assert m.camera_key("image") == m.camera_key("observation.image") == "observation.image"
    assert m.camera_key("wrist") == "observation.wrist"
    assert camera_name("observation.images.left_wrist") == "left_wrist" and camera_name("observation.image") == "image"
    assert LeRobotMeta.load(BIMANUAL).camera_key("top") == "observation.images.top"
    with pytest.raises(DatasetError, match=r"v30_image_wrist/meta/info\.json: no camera 'top'\. Cameras here: "
                                           r"image \(observation\.image\), wrist \(observation\.wrist\)"):
        m.camera_key("top")
    with pytest.raises(DatasetError, match=r"info\.json: feature 'action' has dtype 'float32'; a camera must be"):
        m.camera_key("action")


def test_dataset_info_lists_what_to_pass():
    text = dataset_info(BIMANUAL)
    assert "top              observation.images.top  video 32x48" in text
    assert "left_wrist       observation.images.left_wrist  image 32x32" in text
    assert "proprio   none (no observation.state" in text


def test_declared_shape_disagreeing_with_the_files_names_file_and_key(tmp_path):
    root = copy(WRIST, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.wrist"]["shape"] = [64, 48, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"data/chunk-000/file-000\.parquet: frames of 'observation\.wrist' are "
                                           r"48x64x3, but .*info\.json declares 64x48x3"):
        next(iter_frames(root, "wrist"))


def _with_info(root: Path, **changes) -> Path:
    info = json.loads((root / "meta/info.json").read_text())
    for k, v in changes.items():
        if k == "video_fps":
            info["features"]["observation.image"]["info"]["video.fps"] = v
        else:
            info[k] = v
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


@pytest.mark.parametrize("fps", [0, -5, "20", 20.5, True, None, float("nan")])
def test_fps_is_validated_on_read(tmp_path, fps):
    """Issue #12 item 8: these were all accepted and reached the policy metadata."""
    root = _with_info(copy(WRIST, tmp_path), fps=fps)
    with pytest.raises(DatasetError, match=r"info\.json: fps must be a positive whole number"):
        LeRobotMeta.load(root)


def test_fps_must_agree_with_the_videos(tmp_path):
    root = _with_info(copy(WRIST, tmp_path), video_fps=30)
    with pytest.raises(DatasetError, match=r"feature 'observation\.image' has video\.fps 30, the dataset's fps is 10"):
        LeRobotMeta.load(root)
    assert LeRobotMeta.load(_with_info(root, video_fps=10, fps=10.0)).fps == 10  # 10.0 is a whole number


V21 = FIXTURES / "v21_image_wrist"  # v2.1 layout of v30_image_wrist
V21_CONVERTED = FIXTURES / "v21_image_wrist_converted_v30"  # lerobot's convert_dataset_v21_to_v30 of it


def test_v21_reads_as_lerobots_own_conversion_to_v30():
    a, b = LeRobotMeta.load(V21), LeRobotMeta.load(V21_CONVERTED)
    assert (a.version, b.version) == ("v2.1", "v3.0") and a.tasks == b.tasks and a.fps == b.fps
    assert [e["length"] for e in a.episodes] == [e["length"] for e in b.episodes]
    assert a.data_file(2).name == "episode_000002.parquet" and a.video_file(2, "observation.image").name == "episode_000002.mp4"
    for key in a.camera_keys:
        assert np.array_equal(decode_frames(a, key), decode_frames(b, key))
    keys = ["action", "observation.state", "task_index", "episode_index", "index", "timestamp"]
    ca, cb = read_columns(a, keys), read_columns(b, keys)
    assert all(np.array_equal(ca[k], cb[k]) for k in keys)
    assert np.allclose(a.stats["action"]["mean"], b.stats["action"]["mean"])  # aggregated from episodes_stats.jsonl


def test_other_versions_fail_with_one_line(tmp_path):
    root = _with_info(copy(WRIST, tmp_path), codebase_version="v2.0")
    with pytest.raises(DatasetError, match=r"info\.json: codebase_version 'v2\.0' is not read here; vidman reads 'v3\.0' "
                                           r"and 'v2\.1' \(convert a v2\.0 dataset to v2\.1"):
        LeRobotMeta.load(root)


def test_a_dataset_spread_over_chunks_and_files():
    m = LeRobotMeta.load(MULTIFILE)
    assert [str(m.data_file(e).relative_to(MULTIFILE)) for e in range(4)] == [
        "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
        "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet"]
    assert len({m.video_file(e, "observation.images.front") for e in range(4)}) == 4
    cols = read_columns(m, ["action", "episode_index", "index"])
    assert cols["index"].tolist() == list(range(30)) and cols["episode_index"].tolist() == [0] * 7 + [1] * 9 + [2] * 6 + [3] * 8
    assert np.allclose(cols["action"][7], 10 + 1 + np.arange(7) / 1000)  # episode 1, frame 0
    front = decode_frames(m, "observation.images.front")[[16, 17]]  # episode 2, frames 0 and 1
    left = front[:, :, :16].astype(np.float64).mean((1, 2, 3))
    assert np.allclose(left, [level(2, 0, 0), level(2, 1, 0)], atol=6)


def test_a_depth_camera_is_refused_naming_file_and_key(tmp_path):
    root = copy(WRIST, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.image"]["info"]["is_depth_map"] = True
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"info\.json: camera 'observation\.image' is a depth map"):
        LeRobotMeta.load(root).camera_key("image")
    assert LeRobotMeta.load(root).rgb_camera_keys == ["observation.wrist"]  # what train-vae takes by default
