"""The v3.0 (and v2.1) on-disk layout: paths and defaults, ``DatasetError``, and the small file helpers
(atomic JSON / parquet writes, readers whose errors name the file) every other module uses.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vidman.errors import InvalidInput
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


class DatasetError(InvalidInput):
    """A dataset on disk (or a request to it) is invalid; the message names the file, key or value (a
    ValueError, and a user error to the CLI)."""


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
