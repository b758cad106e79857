"""LeRobot dataset v3.0, read and written with pyarrow + PyAV (the lerobot package is not a dependency).
v2.1 datasets (one parquet and one mp4 per episode, meta/*.jsonl) are read too, into the same structures.

Layout (lerobot ``datasets/utils.py``)::

    meta/info.json                                   codebase_version "v3.0", fps, features, paths
    meta/stats.json                                  {key: {min, max, mean, std, count, q01..q99}}
    meta/tasks.parquet                               task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: index ranges, video spans, stats
    data/chunk-000/file-000.parquet                  one row per frame (vectors as fixed-size lists)
    videos/<key>/chunk-000/file-000.mp4              episodes back to back; frame time = from_timestamp + t

One module per concern: ``layout`` (paths, ``DatasetError``, file helpers), ``meta`` (``LeRobotMeta``),
``reader`` (by column, ``read_columns``, and by frame, one sequential decode per file: ``iter_frames``,
``decode_frames``; what training, VAE training and evaluation read), ``stats`` (lerobot's statistics)
and ``writer`` (``LeRobotWriter``, which stages every episode under ``.staging/`` with a
``meta/.incomplete`` marker and a progress file, and only in ``finalize`` turns the staged episodes into
the v3.0 files, so an interrupted collection is recognisable and resumable). Import from here.
"""

from vidman.data.lerobot.layout import CODEBASE_VERSION, INCOMPLETE_MARKER, DatasetError
from vidman.data.lerobot.meta import LeRobotMeta, camera_name
from vidman.data.lerobot.reader import camera_files, decode_frames, decode_video, iter_frames, read_columns
from vidman.data.lerobot.stats import aggregate_stats
from vidman.data.lerobot.writer import LeRobotWriter

__all__ = [
    "CODEBASE_VERSION", "INCOMPLETE_MARKER", "DatasetError", "LeRobotMeta", "LeRobotWriter", "read_columns",
    "decode_video", "decode_frames", "iter_frames", "camera_files", "camera_name", "aggregate_stats",
]
