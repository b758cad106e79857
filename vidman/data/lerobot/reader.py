"""Reading a dataset by column (``read_columns``) and by frame, one sequential decode per file
(``iter_frames``, ``decode_frames``, ``decode_video``): what training, VAE training and evaluation read.
"""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vidman.data import video as _video
from vidman.data.lerobot.layout import INFO_PATH, VISUAL_DTYPES, DatasetError, _column_to_numpy, _read_parquet
from vidman.data.lerobot.meta import LeRobotMeta, _as_meta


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
