"""CALVIN's raw layout -> LeRobot v3.0 (vidman/data/calvin.py) on a synthetic split in the real layout."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pyarrow.parquet as pq
import pytest

import vidman.data.calvin as calvin
from vidman.data.calvin import CalvinConvertConfig, convert_calvin, load_pickled_npy, read_annotations, video_cuts
from vidman.data.lerobot import LeRobotMeta, decode_frames, read_columns
from vidman.errors import InvalidInput, MissingInput

from tests.helpers.calvin import UNANNOTATED, WINDOWS, frame, write_calvin_split


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    return write_calvin_split(tmp_path_factory.mktemp("calvin") / "training")


@pytest.fixture(scope="module")
def converted(split, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    cfg = CalvinConvertConfig(max_episode_frames=16)
    summary = convert_calvin(split, out / "windows", cfg, all_frames_video=out / "video", progress=False)
    return out, summary


def test_the_annotated_windows_become_episodes_with_their_instructions_frames_and_actions(converted):
    out, summary = converted
    assert summary["windows"]["episodes"] == 2 and summary["windows"]["frames"] == 10 + 12
    meta = LeRobotMeta.load(out / "windows")
    assert meta.fps == 30 and meta.total_episodes == 2 and meta.tasks == [w[2] for w in WINDOWS]
    assert [e["length"] for e in meta.episodes] == [w[1] - w[0] + 1 for w in WINDOWS]
    assert meta.shape("observation.images.rgb_static") == (200, 200, 3)
    assert meta.shape("observation.images.rgb_gripper") == (84, 84, 3)
    frames = [i for s, e, _, _ in WINDOWS for i in range(s, e + 1)]  # no unannotated frame is in the dataset
    assert not set(frames) & set(UNANNOTATED)
    cols = read_columns(meta, ["action", "observation.state", "observation.environment_state", "task_index", "episode_index"])
    want = {k: np.stack([frame(i)[k] for i in frames]).astype(np.float32) for k in ("rel_actions", "robot_obs", "scene_obs")}
    assert cols["action"].shape == (22, 7) and np.array_equal(cols["action"], want["rel_actions"])
    assert np.array_equal(cols["observation.state"], want["robot_obs"])
    assert np.array_equal(cols["observation.environment_state"], want["scene_obs"])
    assert cols["task_index"].tolist() == [0] * 10 + [1] * 12
    for cam in ("rgb_static", "rgb_gripper"):  # H.264 is lossy: each decoded frame is its own source frame, closely
        got = decode_frames(meta, f"observation.images.{cam}").astype(np.float32)
        src = np.stack([frame(i)[cam] for i in frames]).astype(np.float32)
        err = np.abs(got[:, None] - src[None]).mean(axis=(2, 3, 4))  # (decoded, source) mean abs error
        assert (err.argmin(axis=1) == np.arange(len(frames))).all() and err.diagonal().max() < 4.0
    record = json.loads((out / "windows" / calvin.RECORD_FILE).read_text())
    assert record["complete"] and [e["task"] for e in record["episodes"]] == ["open_drawer", "push_red_block_right"]
    assert [(e["start"], e["end"]) for e in record["episodes"]] == [(3, 12), (20, 31)]


def test_all_frames_become_camera_only_episodes_cut_to_the_longest_allowed(converted):
    out, summary = converted
    meta = LeRobotMeta.load(out / "video")
    assert [e["length"] for e in meta.episodes] == [16, 16, 8] and summary["video"]["frames"] == 40
    assert set(meta.features) - {"timestamp", "frame_index", "episode_index", "index", "task_index"} == {
        "observation.images.rgb_static", "observation.images.rgb_gripper"}
    assert meta.tasks == [calvin.PLAY_TASK]
    assert video_cuts(np.array([[5, 9], [20, 20]]), 2) == [(5, 6), (7, 8), (9, 9), (20, 20)]


def test_an_interrupted_conversion_resumes_to_the_same_dataset(split, converted, tmp_path, monkeypatch):
    out, _ = converted
    real, calls = calvin._window, []

    def dies_on_second_episode(frames, start, end, cols):
        calls.append(start)
        if len(calls) == 3:  # the first call reads the feature shapes, then one window per episode
            raise KeyboardInterrupt
        return real(frames, start, end, cols)

    monkeypatch.setattr(calvin, "_window", dies_on_second_episode)
    with pytest.raises(KeyboardInterrupt):
        convert_calvin(split, tmp_path / "w", progress=False)
    monkeypatch.setattr(calvin, "_window", real)
    assert json.loads((tmp_path / "w" / calvin.RECORD_FILE).read_text())["complete"] is False
    summary = convert_calvin(split, tmp_path / "w", progress=False)
    assert summary["windows"]["episodes"] == 2
    a = pq.read_table(tmp_path / "w" / "data/chunk-000/file-000.parquet")
    b = pq.read_table(out / "windows" / "data/chunk-000/file-000.parquet")
    assert a.equals(b)
    again = convert_calvin(split, tmp_path / "w", progress=False)  # finished: nothing to do
    assert again["windows"]["resumed"] == "already complete"
    with pytest.raises(InvalidInput, match="cannot resume .*config"):
        convert_calvin(split, tmp_path / "w", CalvinConvertConfig(fps=15), progress=False)


def test_annotations_load_through_the_restricted_unpickler(split):
    anns = read_annotations(split)
    assert [(a.start, a.end, a.instruction, a.task, a.length) for a in anns] == [(*w, w[1] - w[0] + 1) for w in WINDOWS]
    raw = load_pickled_npy(split / "lang_annotations" / "auto_lang_ann.npy")
    assert raw["language"]["emb"].shape == (2, 1, 384) and isinstance(raw["info"]["indx"][0][0], np.int64)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_a_crafted_annotation_file_cannot_run_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "split" / "lang_annotations"
    bad.mkdir(parents=True)
    arr = np.empty((), dtype=object)
    arr[()] = {"language": {"ann": [_RunsCode()], "task": ["x"]}, "info": {"indx": [(0, 1)]}}
    np.save(bad / "auto_lang_ann.npy", arr, allow_pickle=True)
    with pytest.raises(InvalidInput, match=r"refusing to unpickle (posix|nt)\.system: only numpy arrays"):
        read_annotations(tmp_path / "split")
    assert not (tmp_path / "pwned").exists()
    with open(bad / "auto_lang_ann.npy", "wb") as f:  # a bare pickle, not even an .npy
        pickle.dump({"a": 1}, f)
    with pytest.raises(InvalidInput, match="not a .npy file"):
        read_annotations(tmp_path / "split")


def test_wrong_layouts_are_named(split, tmp_path):
    with pytest.raises(MissingInput, match="auto_lang_ann.npy not found"):
        convert_calvin(tmp_path, tmp_path / "o", progress=False)
    parent = split.parent
    with pytest.raises(MissingInput, match="holds a whole CALVIN task .*: pass .*training"):
        convert_calvin(parent, tmp_path / "o", progress=False)
    np.save(tmp_path / "x.npy", {"language": {}}, allow_pickle=True)
    (tmp_path / "s" / "lang_annotations").mkdir(parents=True)
    os.replace(tmp_path / "x.npy", tmp_path / "s" / "lang_annotations" / "auto_lang_ann.npy")
    with pytest.raises(InvalidInput, match=r"\['language'\]\['ann'\]"):
        read_annotations(tmp_path / "s")
    with pytest.raises(InvalidInput, match="cameras must be CALVIN rgb keys"):
        CalvinConvertConfig(cameras=("static",))
