"""The data path: LeRobot v3.0 read/write (and v2.1 read) without the lerobot package, the latent
cache (``latents``), windows (``windows.WindowSource``, weighted mixtures included), the frame
resize policy (``frames``) and the Normalizer."""

from vidman.data.info import dataset_info
from vidman.data.lerobot import (
    CODEBASE_VERSION,
    DatasetError,
    LeRobotMeta,
    LeRobotWriter,
    aggregate_stats,
    decode_video,
    read_columns,
)
from vidman.data.normalize import Normalizer
from vidman.data.windows import episode_bounds, window_indices

__all__ = [
    "CODEBASE_VERSION", "DatasetError", "LeRobotMeta", "LeRobotWriter", "aggregate_stats",
    "decode_video", "read_columns", "Normalizer", "episode_bounds", "window_indices", "dataset_info",
]
