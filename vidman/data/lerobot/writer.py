"""``LeRobotWriter``: episodes staged under ``.staging/`` (resumable after an interruption), turned into
the v3.0 files only by ``finalize``.
"""

from __future__ import annotations

import io
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from vidman.data import video as _video
from vidman.data.lerobot.layout import (
    CODEBASE_VERSION, DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_DATA_PATH, DEFAULT_EPISODES_PATH,
    DEFAULT_FEATURES, DEFAULT_VIDEO_FILE_SIZE_IN_MB, DEFAULT_VIDEO_PATH, INCOMPLETE_MARKER, INFO_PATH,
    PROGRESS_PATH, STAGING_DIR, STATS_PATH, TASKS_PATH, VISUAL_DTYPES, DatasetError, _atomic_write_json,
    _atomic_write_parquet, _read_json, _read_parquet,
)
from vidman.data.lerobot.meta import LeRobotMeta, _stats_to_numpy
from vidman.data.lerobot.stats import aggregate_stats, _feature_stats, _stats_json


def _arrow_type(ft: dict) -> pa.DataType:
    base = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return base
    t = base
    for n in reversed(shape):
        t = pa.list_(t, int(n))  # fixed-size list, what HF datasets' Sequence(length=n) writes
    return t


def _to_arrow(x: np.ndarray, ft: dict) -> pa.Array:
    """(T, *shape) numpy -> scalar column, or nested fixed-size lists matching ``_arrow_type``."""
    arr = pa.array(np.ascontiguousarray(x).reshape(-1), type=pa.from_numpy_dtype(np.dtype(ft["dtype"])))
    if list(ft["shape"]) == [1]:
        return arr
    for n in reversed(list(ft["shape"])):
        arr = pa.FixedSizeListArray.from_arrays(arr, int(n))
    return arr


def _image_struct() -> pa.DataType:
    return pa.struct([("bytes", pa.binary()), ("path", pa.string())])


class LeRobotWriter:
    """Write a v3.0 dataset one episode at a time; ``finalize()`` produces the final layout.

    features: {key: {"dtype": "video"|"image"|"float32"|..., "shape": [...], "names": ...}} without
    lerobot's default index features (added here). Camera shapes are (H, W, 3).
    """

    def __init__(self, root: str | Path, fps: int, features: dict[str, dict], robot_type: str = "unknown",
                 codec: str = "h264", overwrite: bool = False, resume: bool = False, gop: int = 10):
        self.root = Path(root)
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if codec not in _video.ENCODERS:
            raise ValueError(f"unknown codec {codec!r}; expected one of {sorted(_video.ENCODERS)}")
        self.fps, self.codec, self.gop, self.robot_type = int(fps), codec, int(gop), robot_type
        self.features = self._check_features(features)
        self.config = {"fps": self.fps, "features": self.features, "robot_type": robot_type, "codec": codec,
                       "gop": self.gop}
        self._prepare_root(overwrite, resume)

    # -- setup
    def _check_features(self, features: dict[str, dict]) -> dict[str, dict]:
        out = {}
        for key, ft in features.items():
            if "/" in key:
                raise ValueError(f"feature names must not contain '/': {key!r}")
            if key in DEFAULT_FEATURES:
                raise ValueError(f"feature {key!r} is added by the writer; leave it out of features")
            if "dtype" not in ft or "shape" not in ft:
                raise ValueError(f"feature {key!r} needs 'dtype' and 'shape', got {ft}")
            ft = {"dtype": ft["dtype"], "shape": [int(s) for s in ft["shape"]], "names": ft.get("names")}
            if ft["dtype"] in VISUAL_DTYPES:
                if len(ft["shape"]) != 3 or ft["shape"][2] != 3:
                    raise ValueError(f"camera feature {key!r} must have shape (H, W, 3), got {ft['shape']}")
                ft["names"] = ft["names"] or ["height", "width", "channels"]
            else:
                np.dtype(ft["dtype"])  # raises TypeError on a bad dtype string
            out[key] = ft
        return {**out, **DEFAULT_FEATURES}

    def _prepare_root(self, overwrite: bool, resume: bool) -> None:
        root = self.root
        marker = root / INCOMPLETE_MARKER
        finished = (root / INFO_PATH).exists() and not marker.exists()
        if marker.exists() and resume and not overwrite:
            saved = _read_json(marker)
            if saved.get("config") != json.loads(json.dumps(self.config)):
                raise DatasetError(f"cannot resume {root}: writer settings differ from those in {marker} "
                                   f"(saved {saved.get('config')}, given {self.config})")
            progress = _read_json(root / PROGRESS_PATH)
            self._episodes: list[dict] = progress["episodes"]
            self._tasks: list[str] = progress["tasks"]
            keep = {f"episode-{e['episode_index']:06d}" for e in self._episodes}
            for d in (root / STAGING_DIR).glob("episode-*"):
                if d.name not in keep:  # half-written episode from the interrupted run
                    shutil.rmtree(d)
            return
        if root.exists() and any(root.iterdir()):
            if not overwrite:
                if finished:
                    raise DatasetError(f"{root} already holds a finished dataset ({root / INFO_PATH}); "
                                       "pass overwrite=True to replace it")
                if marker.exists():
                    raise DatasetError(f"{root} holds an incomplete dataset ({marker}); pass resume=True to "
                                       "continue it or overwrite=True to start again")
                raise DatasetError(f"output directory {root} is not empty; pass overwrite=True to replace it")
            shutil.rmtree(root)
        root.mkdir(parents=True, exist_ok=True)
        _atomic_write_json(marker, {"config": self.config, "created": time.time()})
        self._episodes, self._tasks = [], []
        self._write_progress()

    def _write_progress(self) -> None:
        _atomic_write_json(self.root / PROGRESS_PATH, {"episodes": self._episodes, "tasks": self._tasks})

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return sum(e["length"] for e in self._episodes)

    # -- episodes
    def add_episode(self, data: dict[str, np.ndarray], task: str) -> int:
        """Stage one episode: {key: (T, ...)} for every feature (images uint8 (T, H, W, 3)). Returns its index."""
        user = {k: ft for k, ft in self.features.items() if k not in DEFAULT_FEATURES}
        missing, extra = set(user) - set(data), set(data) - set(user)
        if missing or extra:
            raise ValueError(f"episode keys do not match features: missing {sorted(missing)}, extra {sorted(extra)}")
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        lengths = {k: len(v) for k, v in data.items()}
        t = next(iter(lengths.values()))
        if t < 1 or any(n != t for n in lengths.values()):
            raise ValueError(f"all features need the same number T >= 1 of frames, got {lengths}")
        arrays = {}
        for key, ft in user.items():
            x = np.asarray(data[key])
            if ft["dtype"] in VISUAL_DTYPES:
                if x.dtype != np.uint8 or x.shape[1:] != tuple(ft["shape"]):
                    raise ValueError(f"{key!r} must be uint8 (T, {', '.join(map(str, ft['shape']))}), "
                                     f"got {x.dtype} {x.shape}")
            else:
                want = tuple(ft["shape"])
                if x.shape[1:] != want and not (want == (1,) and x.ndim == 1):
                    raise ValueError(f"{key!r} must have shape (T, {', '.join(map(str, want))}), got {x.shape}")
                if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
                    raise ValueError(f"{key!r} holds NaN or inf values")
                x = x.astype(ft["dtype"]).reshape(t, *want) if want != (1,) else x.astype(ft["dtype"]).reshape(t)
            arrays[key] = x
        ep = len(self._episodes)
        if task not in self._tasks:
            self._tasks.append(task)
        task_index = self._tasks.index(task)
        start = self.num_frames
        arrays["timestamp"] = (np.arange(t) / self.fps).astype(np.float32)
        arrays["frame_index"] = np.arange(t, dtype=np.int64)
        arrays["episode_index"] = np.full(t, ep, dtype=np.int64)
        arrays["index"] = np.arange(start, start + t, dtype=np.int64)
        arrays["task_index"] = np.full(t, task_index, dtype=np.int64)

        stage = self.root / STAGING_DIR / f"episode-{ep:06d}"
        if stage.exists():
            shutil.rmtree(stage)
        stage.mkdir(parents=True)
        cols = {}
        for key, ft in self.features.items():
            if ft["dtype"] == "video":
                _video.encode_frames(stage / f"{key}.mp4", arrays[key], self.fps, self.codec, self.gop)
            elif ft["dtype"] == "image":
                cols[key] = pa.array([{"bytes": _png(img), "path": None} for img in arrays[key]], _image_struct())
            else:
                cols[key] = _to_arrow(arrays[key], ft)
        _atomic_write_parquet(stage / "data.parquet", pa.table(cols))
        stats = {k: _feature_stats(arrays[k], self.features[k]["dtype"] in VISUAL_DTYPES) for k in self.features}
        _atomic_write_json(stage / "stats.json", _stats_json(stats))
        self._episodes.append({"episode_index": ep, "length": t, "tasks": [task]})
        self._write_progress()  # the episode counts as written only from here on
        return ep

    # -- finalize
    def finalize(self) -> LeRobotMeta:
        """Build the v3.0 files from the staged episodes, then drop the incomplete marker."""
        root, stage = self.root, self.root / STAGING_DIR
        if not self._episodes:
            raise DatasetError(f"no episodes were added to {root}; nothing to finalize")
        dirs = [stage / f"episode-{e['episode_index']:06d}" for e in self._episodes]
        table = pa.concat_tables([_read_parquet(d / "data.parquet") for d in dirs])
        _atomic_write_parquet(root / DEFAULT_DATA_PATH.format(chunk_index=0, file_index=0), table)
        video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        spans = {}
        for key in video_keys:
            out = root / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            out.parent.mkdir(parents=True, exist_ok=True)
            spans[key] = _video.concat_videos([d / f"{key}.mp4" for d in dirs], out, self.fps)
        ep_stats = [_stats_to_numpy(_read_json(d / "stats.json")) for d in dirs]
        rows, start = [], 0
        for i, e in enumerate(self._episodes):
            row = {"episode_index": e["episode_index"], "tasks": e["tasks"], "length": e["length"],
                   "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": start, "dataset_to_index": start + e["length"]}
            for key in video_keys:
                lo, hi = spans[key][i]
                row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": lo, f"videos/{key}/to_timestamp": hi}
            for key, st in ep_stats[i].items():
                row |= {f"stats/{key}/{s}": v.tolist() for s, v in st.items()}
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            rows.append(row)
            start += e["length"]
        _atomic_write_parquet(root / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0),
                              pa.Table.from_pylist(rows))
        _atomic_write_parquet(root / TASKS_PATH, _tasks_table(self._tasks))
        _atomic_write_json(root / STATS_PATH, _stats_json(aggregate_stats(ep_stats)))
        features = json.loads(json.dumps(self.features))
        for key in video_keys:
            features[key]["info"] = _video.probe(root / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=0,
                                                                                  file_index=0))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
            "total_episodes": len(self._episodes), "total_frames": start, "total_tasks": len(self._tasks),
            "chunks_size": DEFAULT_CHUNK_SIZE, "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB, "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"}, "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH if video_keys else None, "features": features,
        }
        _atomic_write_json(root / INFO_PATH, info)
        (root / INCOMPLETE_MARKER).unlink()  # commit point: from here the dataset loads
        (root / PROGRESS_PATH).unlink(missing_ok=True)
        shutil.rmtree(stage, ignore_errors=True)
        return LeRobotMeta.load(root)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
