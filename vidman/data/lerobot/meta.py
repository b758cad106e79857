"""``LeRobotMeta``: a dataset's ``meta/`` (info, tasks, episodes, stats) loaded and validated, v3.0 and v2.1,
and the camera naming (full feature keys or short names).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidman.data.lerobot.layout import (
    CODEBASE_VERSION, DEFAULT_CHUNK_SIZE, DEFAULT_VIDEO_PATH, EPISODES_DIR, INCOMPLETE_MARKER, INFO_PATH,
    STATS_PATH, TASKS_PATH, V21, V21_EPISODES_PATH, V21_EPISODES_STATS_PATH, V21_TASKS_PATH, V21_VIDEO_PATH,
    VISUAL_DTYPES, DatasetError, _chunk_files, _read_json, _read_parquet,
)
from vidman.data.lerobot.stats import aggregate_stats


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
