"""mp4 I/O (vidman/data/video.py): the encoder's output does not depend on the machine it runs on."""

from __future__ import annotations

import os

import numpy as np
import pytest

from vidman.data.video import decode_all, encode_frames


def _moving_texture(n: int = 30, size: int = 128) -> np.ndarray:
    """(n, size, size, 3) uint8: random texture panning 2 px down and 3 px right a frame."""
    tex = np.random.default_rng(0).integers(0, 256, (2 * size, 2 * size, 3), dtype=np.uint8)
    return np.stack([tex[2 * t: 2 * t + size, 3 * t: 3 * t + size] for t in range(n)])


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to compare with 1")
def test_h264_output_is_the_same_on_one_cpu_as_on_all(tmp_path):
    """libx264 left to choose sizes its threads by the CPUs the process may use, and its bitstream by the
    threads: these frames then decoded differently under a 1-CPU affinity (a pinned job, a small container)."""
    frames = _moving_texture()
    encode_frames(tmp_path / "all.mp4", frames, fps=20)
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    try:
        encode_frames(tmp_path / "one.mp4", frames, fps=20)
    finally:
        os.sched_setaffinity(0, cpus)
    assert (tmp_path / "all.mp4").read_bytes() == (tmp_path / "one.mp4").read_bytes()
    np.testing.assert_array_equal(decode_all(tmp_path / "all.mp4"), decode_all(tmp_path / "one.mp4"))
