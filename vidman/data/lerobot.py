"""LeRobot dataset v3.0, read and written with pyarrow + PyAV (the lerobot package is not a dependency).
v2.1 datasets (one parquet and one mp4 per episode, meta/*.jsonl) are read too, into the same structures.

Layout (lerobot ``datasets/utils.py``)::

    meta/info.json                                   codebase_version "v3.0", fps, features, paths
    meta/stats.json                                  {key: {min, max, mean, std, count, q01..q99}}
    meta/tasks.parquet                               task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: index ranges, video spans, stats
    data/chunk-000/file-000.parquet                  one row per frame (vectors as fixed-size lists)
    videos/<key>/chunk-000/file-000.mp4              episodes back to back; frame time = from_timestamp + t

Reading is by column (``read_columns``) and by frame, one sequential decode per file
(``iter_frames``, ``decode_frames``): what training, VAE training and evaluation read. ``LeRobotWriter`` stages every episode under
``.staging/`` with a ``meta/.incomplete`` marker and a progress file, and only ``finalize`` turns the
staged episodes into the v3.0 files, so an interrupted collection is recognisable and resumable.
"""

from __future__ import annotations

import io
import itertools
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vidman.data import video as _video
from vidman.io import atomic_file, atomic_write_text

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V21 = "v2.1"  # read too: per-episode parquet and mp4 files, meta/{episodes,tasks,episodes_stats}.jsonl
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V21_EPISODES_PATH = "meta/episodes.jsonl"
V21_TASKS_PATH = "meta/tasks.jsonl"
V21_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
INCOMPLETE_MARKER = "meta/.incomplete"  # present from the first write until finalize() succeeds
PROGRESS_PATH = "meta/.progress.json"  # episodes fully staged so far (resume continues after them)
STAGING_DIR = ".staging"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 500
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # lerobot >= 0.4 stats
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
VISUAL_DTYPES = ("video", "image")


class DatasetError(ValueError):
    """A dataset on disk (or a request to it) is invalid; the message names the file, key or value."""


# ----------------------------------------------------------------------------------------------
# small file helpers


def _atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=4, ensure_ascii=False), fsync=True)


def _atomic_write_parquet(path: Path, table: pa.Table) -> None:
    with atomic_file(path) as tmp:
        pq.write_table(table, tmp, compression="snappy")


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"corrupt JSON in {path}: {e}") from e


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    try:
        table = pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"corrupt parquet file {path}: {e}") from e
    except KeyError as e:  # pragma: no cover - pyarrow raises ArrowInvalid for missing columns
        raise DatasetError(f"parquet file {path} lacks column {e}") from e
    return table


def _column_to_numpy(col: pa.ChunkedArray | pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """A parquet column (scalars or nested fixed-size lists) as a (N, *shape) array ((N,) for shape (1,))."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    out = arr.to_numpy(zero_copy_only=False)
    if tuple(shape) in ((1,), ()) and out.size == n:
        return out
    return out.reshape(n, *shape)


def _chunk_files(root: Path, subdir: str, suffix: str) -> list[Path]:
    return sorted((root / subdir).glob(f"chunk-*/file-*{suffix}"))


# ----------------------------------------------------------------------------------------------
# metadata


@dataclass
class LeRobotMeta:
    """The meta/ folder of a v3.0 dataset: info, features, tasks, per-episode rows, stats."""

    root: Path
    info: dict
    tasks: list[str]  # task string by task_index
    episodes: list[dict]  # one dict per episode (ordered by episode_index), stats/* columns left out
    episode_stats: list[dict]  # per episode {key: {stat: np.ndarray}}
    stats: dict  # {key: {stat: np.ndarray}} over the whole dataset

    @classmethod
    def load(cls, root: str | Path) -> LeRobotMeta:
        root = Path(root)
        if (root / INCOMPLETE_MARKER).exists():
            raise DatasetError(
                f"dataset at {root} is incomplete ({root / INCOMPLETE_MARKER} exists): its writer never "
                "finished; resume it with LeRobotWriter(..., resume=True) and call finalize()"
            )
        info_path = root / INFO_PATH
        info = _read_json(info_path)
        if not isinstance(info, dict):
            raise DatasetError(f"{info_path} must hold a JSON object, got {type(info).__name__}")
        version = info.get("codebase_version")
        if version not in (CODEBASE_VERSION, V21):
            raise DatasetError(f"{info_path}: codebase_version {version!r} is not read here; vidman reads "
                               f"{CODEBASE_VERSION!r} and {V21!r} (convert a v2.0 dataset to v2.1 with "
                               "lerobot 0.3's convert_dataset_v20_to_v21)")
        for key in ("fps", "features", "data_path"):
            if key not in info:
                raise DatasetError(f"{info_path} lacks required key {key!r}")
        for name, ft in info["features"].items():
            if "dtype" not in ft or "shape" not in ft:
                raise DatasetError(f"{info_path}: feature {name!r} lacks 'dtype' or 'shape'")
        _check_fps(info_path, info)
        if version == V21:
            tasks, episodes, episode_stats = _load_v21(root, info)
        else:
            tasks = _load_tasks(root / TASKS_PATH)
            episodes, episode_stats = _load_episodes(root)
        stats_path = root / STATS_PATH
        stats = _stats_to_numpy(_read_json(stats_path)) if stats_path.exists() else (
            aggregate_stats(episode_stats) if episode_stats and all(episode_stats) else {})
        meta = cls(root, info, tasks, episodes, episode_stats, stats)
        meta._validate()
        return meta

    def _validate(self) -> None:
        ep_path = self.root / (EPISODES_DIR if self.version == CODEBASE_VERSION else V21_EPISODES_PATH)
        need = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                "data/file_index"]
        need += [f"videos/{k}/{c}" for k in self.video_keys
                 for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        for ep in self.episodes[:1]:
            for key in need:
                if key not in ep:
                    raise DatasetError(f"episodes parquet under {ep_path} lacks column {key!r}")
        idx = [ep["episode_index"] for ep in self.episodes]
        if idx != list(range(len(idx))):
            raise DatasetError(f"episodes under {ep_path} must be numbered 0..N-1, got {idx[:10]}...")

    # lerobot LeRobotDatasetMetadata properties
    @property
    def fps(self) -> int:
        return int(self.info["fps"])  # validated on load: a positive whole number

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] == "video"]

    @property
    def image_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] == "image"]

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] in VISUAL_DTYPES]

    @property
    def total_frames(self) -> int:
        return int(self.info.get("total_frames", sum(ep["length"] for ep in self.episodes)))

    @property
    def total_episodes(self) -> int:
        return len(self.episodes)

    @property
    def robot_type(self) -> str | None:
        return self.info.get("robot_type")

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self.features[key]["shape"])

    @property
    def version(self) -> str:
        return self.info["codebase_version"]

    def data_file(self, ep: int) -> Path:
        e = self.episodes[ep]
        if self.version == V21:  # one parquet per episode
            return self.root / self.info["data_path"].format(episode_chunk=e["data/chunk_index"], episode_index=ep)
        return self.root / self.info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                         file_index=e["data/file_index"])

    def video_file(self, ep: int, key: str) -> Path:
        e = self.episodes[ep]
        if self.version == V21:  # one mp4 per episode and camera
            return self.root / (self.info.get("video_path") or V21_VIDEO_PATH).format(
                episode_chunk=e[f"videos/{key}/chunk_index"], video_key=key, episode_index=ep)
        path = self.info.get("video_path") or DEFAULT_VIDEO_PATH
        return self.root / path.format(video_key=key, chunk_index=e[f"videos/{key}/chunk_index"],
                                       file_index=e[f"videos/{key}/file_index"])

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) of a camera feature, whatever order its shape is stored in."""
        ft = self.features[key]
        shape, names = list(ft["shape"]), ft.get("names") or []
        if names and names[0] in ("channel", "channels"):
            return int(shape[1]), int(shape[2])
        return int(shape[0]), int(shape[1])

    def check_key(self, key: str) -> None:
        if key not in self.features:
            raise DatasetError(f"unknown feature key {key!r} for dataset {self.root}; "
                               f"features: {sorted(self.features)}")

    def camera_key(self, camera: str) -> str:
        """Feature key of a camera given by its full key or its short name (``camera_name``):
        "top" -> "observation.images.top", "image" -> "observation.image"."""
        if camera in self.features:
            dtype = self.features[camera]["dtype"]
            if dtype not in VISUAL_DTYPES:
                raise DatasetError(f"{self.root / INFO_PATH}: feature {camera!r} has dtype {dtype!r}; a camera must be "
                                   f"one of {VISUAL_DTYPES}. Cameras here: {self.camera_list()}")
            return self._rgb(camera)
        hits = [k for k in self.camera_keys if camera_name(k) == camera]
        if len(hits) == 1:
            return self._rgb(hits[0])
        if hits:
            raise DatasetError(f"{self.root / INFO_PATH}: camera name {camera!r} is ambiguous ({hits}); pass the full key")
        raise DatasetError(f"{self.root / INFO_PATH}: no camera {camera!r}. Cameras here: {self.camera_list()}")

    @property
    def rgb_camera_keys(self) -> list[str]:
        """Cameras the video model can take: every camera but depth maps."""
        return [k for k in self.camera_keys if not _is_depth(self.features[k])]

    def _rgb(self, key: str) -> str:
        """``key``, unless it is a depth camera (lerobot's ``is_depth_map`` videos), which the RGB VAE cannot take."""
        if _is_depth(self.features[key]):
            raise DatasetError(f"{self.root / INFO_PATH}: camera {key!r} is a depth map (is_depth_map); vidman's "
                               f"video model takes RGB cameras: {self.camera_list()}")
        return key

    def camera_list(self) -> str:
        """"short (full key)" for every camera, what ``--cameras`` accepts."""
        return ", ".join(f"{camera_name(k)} ({k})" for k in self.camera_keys) or "none"


def _is_depth(ft: dict) -> bool:
    info = ft.get("info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def camera_name(key: str) -> str:
    """Short name of a camera feature: the key without "observation.images." or "observation."."""
    for prefix in ("observation.images.", "observation."):
        if key.startswith(prefix) and len(key) > len(prefix):
            return key[len(prefix):]
    return key


def _check_fps(info_path: Path, info: dict) -> None:
    """fps is a positive whole number (LeRobot stores an int), and every video's own fps agrees."""
    fps = info["fps"]
    ok = isinstance(fps, (int, float)) and not isinstance(fps, bool) and np.isfinite(fps) and fps > 0 and fps == int(fps)
    if not ok:
        raise DatasetError(f"{info_path}: fps must be a positive whole number of frames per second, got {fps!r}")
    for key, ft in info["features"].items():
        vfps = (ft.get("info") or {}).get("video.fps") if ft.get("dtype") == "video" else None
        if vfps is not None and not (isinstance(vfps, (int, float)) and abs(float(vfps) - fps) < 1e-3):
            raise DatasetError(f"{info_path}: feature {key!r} has video.fps {vfps!r}, the dataset's fps is {fps!r}")


def _load_tasks(path: Path) -> list[str]:
    table = _read_parquet(path)
    if "task_index" not in table.column_names:
        raise DatasetError(f"{path} lacks column 'task_index'")
    names = [c for c in table.column_names if c != "task_index"]
    pandas_meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}") or b"{}")
    index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
    col = next((c for c in ["task", *index_cols, "__index_level_0__", *names] if c in table.column_names), None)
    if col is None:
        raise DatasetError(f"{path} has no task-string column (expected the pandas index or 'task')")
    strings = table.column(col).to_pylist()
    indices = table.column("task_index").to_pylist()
    tasks: list[str | None] = [None] * len(indices)
    for s, i in zip(strings, indices):
        if not (0 <= i < len(indices)):
            raise DatasetError(f"{path}: task_index {i} out of range for {len(indices)} tasks")
        tasks[i] = s
    return tasks  # type: ignore[return-value]


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DatasetError(f"corrupt JSON on line {n} of {path}: {e}") from e
    return rows


def _load_v21(root: Path, info: dict) -> tuple[list[str], list[dict], list[dict]]:
    """A v2.1 dataset's meta/*.jsonl as the v3.0 structures: per-episode index ranges (episodes
    stored in order), per-episode files (chunk = episode // chunks_size), each video spanning its
    own episode from t = 0."""
    tasks_path, eps_path = root / V21_TASKS_PATH, root / V21_EPISODES_PATH
    task_rows = _read_jsonl(tasks_path)
    tasks: list[str | None] = [None] * len(task_rows)
    for r in task_rows:
        if not (isinstance(r.get("task_index"), int) and 0 <= r["task_index"] < len(tasks) and "task" in r):
            raise DatasetError(f"{tasks_path}: bad row {r} (need task_index 0..{len(tasks) - 1} and task)")
        tasks[r["task_index"]] = r["task"]
    rows = sorted(_read_jsonl(eps_path), key=lambda r: r.get("episode_index", -1))
    chunk_size = int(info.get("chunks_size", DEFAULT_CHUNK_SIZE))
    videos = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]
    episodes, start = [], 0
    for r in rows:
        if not isinstance(r.get("length"), int) or r["length"] < 1 or "episode_index" not in r:
            raise DatasetError(f"{eps_path}: bad row {r} (need episode_index and length >= 1)")
        e = r["episode_index"]
        ep = {**r, "dataset_from_index": start, "dataset_to_index": start + r["length"],
              "data/chunk_index": e // chunk_size, "data/file_index": e}
        for k in videos:
            ep |= {f"videos/{k}/chunk_index": e // chunk_size, f"videos/{k}/file_index": e,
                   f"videos/{k}/from_timestamp": 0.0, f"videos/{k}/to_timestamp": r["length"] / float(info["fps"])}
        episodes.append(ep)
        start += r["length"]
    stats_path = root / V21_EPISODES_STATS_PATH
    by_ep = {r["episode_index"]: _stats_to_numpy(r["stats"]) for r in _read_jsonl(stats_path)} if stats_path.exists() else {}
    return tasks, episodes, [by_ep.get(ep["episode_index"], {}) for ep in episodes]  # type: ignore[return-value]


def _load_episodes(root: Path) -> tuple[list[dict], list[dict]]:
    files = _chunk_files(root, EPISODES_DIR, ".parquet")
    if not files:
        raise DatasetError(f"no episodes parquet under {root / EPISODES_DIR} (expected chunk-*/file-*.parquet)")
    rows: list[dict] = []
    for f in files:
        rows.extend(_read_parquet(f).to_pylist())
    rows.sort(key=lambda r: r.get("episode_index", -1))
    episodes, stats = [], []
    for r in rows:
        episodes.append({k: v for k, v in r.items() if not k.startswith("stats/")})
        st: dict[str, dict] = {}
        for k, v in r.items():
            if k.startswith("stats/") and v is not None:
                feat, stat = k[len("stats/"):].rsplit("/", 1)
                st.setdefault(feat, {})[stat] = np.asarray(v)
        stats.append(st)
    return episodes, stats


def _stats_to_numpy(d: dict) -> dict[str, dict[str, np.ndarray]]:
    return {k: {s: np.asarray(v) for s, v in st.items()} for k, st in d.items()}


def _as_meta(root_or_meta: str | Path | LeRobotMeta) -> LeRobotMeta:
    return root_or_meta if isinstance(root_or_meta, LeRobotMeta) else LeRobotMeta.load(root_or_meta)


# ----------------------------------------------------------------------------------------------
# bulk access (training fast paths)


def read_columns(root_or_meta: str | Path | LeRobotMeta, keys: list[str],
                 episodes: list[int] | None = None) -> dict[str, np.ndarray]:
    """All frames of non-visual columns, global index order: {key: (N,) or (N, *shape)} numpy arrays."""
    meta = _as_meta(root_or_meta)
    for k in keys:
        meta.check_key(k)
        if meta.features[k]["dtype"] in VISUAL_DTYPES:
            raise DatasetError(f"read_columns reads vector/int columns; {k!r} is a {meta.features[k]['dtype']}")
    eps = range(meta.total_episodes) if episodes is None else episodes
    files = sorted({meta.data_file(e) for e in eps})
    cols = sorted(set(keys) | {"index"})
    tables = []
    for f in files:  # only these columns: an image feature's bytes never load here
        tables.append(_read_columns_of(f, cols).select(cols))
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    index = _column_to_numpy(table.column("index"), (1,)).astype(np.int64)
    order = np.argsort(index, kind="stable")
    keep = order
    if episodes is not None:
        ranges = [(meta.episodes[e]["dataset_from_index"], meta.episodes[e]["dataset_to_index"]) for e in episodes]
        mask = np.zeros(len(index), dtype=bool)
        for lo, hi in ranges:
            mask |= (index >= lo) & (index < hi)
        keep = order[mask[order]]
    return {k: _column_to_numpy(table.column(k), meta.shape(k))[keep] for k in keys}


def decode_video(meta: LeRobotMeta, key: str, episodes: list[int] | None = None) -> np.ndarray:
    """Every frame of camera ``key`` for those episodes, decoded sequentially: uint8 (N, H, W, 3)."""
    meta.check_key(key)
    if meta.features[key]["dtype"] != "video":
        raise DatasetError(f"decode_video needs a video feature; {key!r} is {meta.features[key]['dtype']!r}")
    eps = list(range(meta.total_episodes)) if episodes is None else list(episodes)
    out = []
    for run in _video_runs(meta, key, eps):
        path = meta.video_file(run[0], key)
        first, last = meta.episodes[run[0]], meta.episodes[run[-1]]
        try:
            frames = _video.decode_all(path, first[f"videos/{key}/from_timestamp"],
                                       last[f"videos/{key}/to_timestamp"])
        except _video.VideoError as e:
            raise DatasetError(f"{key!r}: {e}") from e
        want = sum(meta.episodes[e]["length"] for e in run)
        if len(frames) != want:
            raise DatasetError(f"{path}: episodes {run[0]}..{run[-1]} decode to {len(frames)} frames, the "
                               f"episodes parquet says {want}")
        out.append(frames)
    return np.concatenate(out)


def _video_runs(meta: LeRobotMeta, key: str, eps: list[int]) -> list[list[int]]:
    """Consecutive episodes stored back to back in one video file: each run decodes in one pass."""
    runs: list[list[int]] = []
    for e in eps:
        prev = runs[-1][-1] if runs else None
        if prev is not None and e == prev + 1 and meta.video_file(e, key) == meta.video_file(prev, key):
            runs[-1].append(e)
        else:
            runs.append([e])
    return runs


def camera_files(meta: LeRobotMeta, key: str, episodes: list[int] | None = None) -> list[Path]:
    """The files the frames of camera ``key`` are read from: its mp4s, or the data parquets of an image feature."""
    key = meta.camera_key(key)
    eps = range(meta.total_episodes) if episodes is None else episodes
    if meta.features[key]["dtype"] == "video":
        return sorted({meta.video_file(e, key) for e in eps})
    return sorted({meta.data_file(e) for e in eps})


def _check_frames(frames: np.ndarray, meta: LeRobotMeta, key: str, path: Path) -> np.ndarray:
    h, w = meta.image_size(key)
    if frames.shape[1:] != (h, w, 3):
        raise DatasetError(f"{path}: frames of {key!r} are {frames.shape[1]}x{frames.shape[2]}x{frames.shape[3]}, but "
                           f"{meta.root / INFO_PATH} declares {h}x{w}x3")
    return frames


def _decode_image(raw: bytes | None, path: Path, key: str, index: int) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if raw is None:
        raise DatasetError(f"{path}: image feature {key!r} has no bytes at frame index {index}")
    try:
        return np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))
    except (UnidentifiedImageError, OSError) as e:
        raise DatasetError(f"{path}: image feature {key!r} at frame index {index} is not a readable image: {e}") from e


def iter_frames(root_or_meta: str | Path | LeRobotMeta, key: str, episodes: list[int] | None = None):
    """Yield (episode, uint8 (T, H, W, 3)) for every episode in order, for a ``video`` or an ``image`` camera.

    Memory holds one episode's frames: a video file's consecutive episodes are decoded in one
    sequential pass (the frames ``decode_video`` returns), an image feature's PNG/JPEG bytes are read
    one data file at a time. ``key`` may be a full key or a short camera name."""
    meta = _as_meta(root_or_meta)
    key = meta.camera_key(key)
    eps = list(range(meta.total_episodes)) if episodes is None else list(episodes)
    if meta.features[key]["dtype"] == "video":
        for run in _video_runs(meta, key, eps):
            path = meta.video_file(run[0], key)
            first, last = meta.episodes[run[0]], meta.episodes[run[-1]]
            stream = _video.iter_decode(path, first[f"videos/{key}/from_timestamp"], last[f"videos/{key}/to_timestamp"])
            try:
                for e in run:
                    n = meta.episodes[e]["length"]
                    block = list(itertools.islice(stream, n))
                    if len(block) != n:
                        raise DatasetError(f"{path}: episode {e} of {key!r} decodes to {len(block)} frames, the "
                                           f"episodes parquet says {n}")
                    yield e, _check_frames(np.stack(block), meta, key, path)
                if next(stream, None) is not None:
                    raise DatasetError(f"{path}: episodes {run[0]}..{run[-1]} of {key!r} decode to more frames than "
                                       f"the episodes parquet says ({sum(meta.episodes[e]['length'] for e in run)})")
            except _video.VideoError as err:
                raise DatasetError(f"{key!r}: {err}") from err
            finally:
                stream.close()
        return
    by_file: dict[Path, list[int]] = {}
    for e in eps:
        by_file.setdefault(meta.data_file(e), []).append(e)
    for path, file_eps in by_file.items():
        t = _read_columns_of(path, [key, "index"])
        index = _column_to_numpy(t.column("index"), (1,)).astype(np.int64)
        order = np.argsort(index, kind="stable")  # rows by frame index: an episode is one slice of it
        sorted_index = index[order]
        col = t.column(key).combine_chunks()
        data = col.field("bytes") if pa.types.is_struct(col.type) else col
        for e in file_eps:
            row = meta.episodes[e]
            lo, hi = np.searchsorted(sorted_index, [row["dataset_from_index"], row["dataset_to_index"]])
            rows = order[lo:hi]
            if len(rows) != row["length"]:
                raise DatasetError(f"{path}: episode {e} has {len(rows)} rows of {key!r}, the episodes parquet says "
                                   f"{row['length']}")
            frames = np.stack([_decode_image(data[int(r)].as_py(), path, key, int(index[r])) for r in rows])
            yield e, _check_frames(frames, meta, key, path)


def decode_frames(root_or_meta: str | Path | LeRobotMeta, key: str, episodes: list[int] | None = None) -> np.ndarray:
    """Every frame of a video or image camera for those episodes: uint8 (N, H, W, 3)."""
    return np.concatenate([f for _, f in iter_frames(root_or_meta, key, episodes)])


def _read_columns_of(path: Path, columns: list[str]) -> pa.Table:
    """Some columns of a parquet file; a missing column is an error naming the file and the column."""
    if not path.is_file():
        raise DatasetError(f"missing file {path}")
    try:
        names = pq.read_schema(path).names
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"corrupt parquet file {path}: {e}") from e
    missing = [c for c in columns if c not in names]
    if missing:
        raise DatasetError(f"data file {path} lacks column(s) {missing}")
    return _read_parquet(path, columns=columns)


# ----------------------------------------------------------------------------------------------
# stats (lerobot compute_stats semantics)


def _feature_stats(x: np.ndarray, visual: bool) -> dict[str, np.ndarray]:
    if visual:  # (T, H, W, 3) uint8 -> per channel (3, 1, 1) in [0, 1]
        step = max(1, int(max(x.shape[1:3]) // 150)) if max(x.shape[1:3]) >= 300 else 1
        sample = x[_sample_indices(len(x)), ::step, ::step].astype(np.float32) / 255.0
        flat = sample.reshape(-1, 3)
        shape = (3, 1, 1)
    else:
        flat = x.reshape(len(x), -1).astype(np.float64)
        shape = x.shape[1:] if x.ndim > 1 else (1,)
    st = {
        "min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0),
        **{name: np.quantile(flat, q, axis=0) for name, q in QUANTILES.items()},
    }
    st = {k: np.asarray(v, dtype=np.float64).reshape(shape) for k, v in st.items()}
    st["count"] = np.array([len(x)], dtype=np.int64)
    return st


def _sample_indices(n: int) -> np.ndarray:
    """lerobot's estimate_num_samples: all frames up to 100, then n**0.75 capped at 10k."""
    k = n if n < 100 else max(100, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Merge per-episode stats: count-weighted mean, pooled variance, global min/max, weighted quantiles."""
    keys = {k for s in stats_list for k in s}
    out = {}
    for key in keys:
        parts = [s[key] for s in stats_list if key in s]
        counts = np.stack([p["count"] for p in parts]).astype(np.float64)  # (E, 1)
        means = np.stack([p["mean"] for p in parts])
        w = counts.reshape(-1, *([1] * (means.ndim - 1)))
        total = counts.sum()
        mean = (means * w).sum(0) / total
        var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(0) / total
        agg = {"min": np.min(np.stack([p["min"] for p in parts]), 0),
               "max": np.max(np.stack([p["max"] for p in parts]), 0), "mean": mean, "std": np.sqrt(var),
               "count": np.array([int(total)], dtype=np.int64)}
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([p[q] for p in parts]) * w).sum(0) / total
        out[key] = agg
    return out


def _stats_json(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


# ----------------------------------------------------------------------------------------------
# writer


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


__all__ = [
    "CODEBASE_VERSION", "DatasetError", "LeRobotMeta", "LeRobotWriter", "read_columns",
    "decode_video", "decode_frames", "iter_frames", "camera_files", "camera_name", "aggregate_stats",
]
