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


def test_x264_keeps_off_its_avx512_kernels_where_it_would_take_them(tmp_path):
    """x264's AVX-512 kernels made the same frames encode to other bytes now and then; on a CPU that has
    the five extensions x264 asks for, vidman names its AVX2 set, and elsewhere leaves x264 its own choice."""
    from vidman.data.video import X264_OPTIONS, cpu_flags, x264_params

    full = {"avx2", "avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}
    assert x264_params(frozenset(full)) == f"{X264_OPTIONS}:asm=AVX2"
    assert x264_params(frozenset(full - {"avx512vl"})) == X264_OPTIONS  # x264 would not take AVX-512 there
    assert x264_params(frozenset()) == X264_OPTIONS  # no /proc/cpuinfo (macOS, Windows), or an ARM CPU
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(info) == {"fpu", "sse2", "avx2", "avx512f"}  # the first CPU's
    assert cpu_flags(tmp_path / "absent") == frozenset()


def _x264_capabilities(path, **kwargs) -> str:
    """The kernels x264 says it took for one encode (its log, at info level)."""
    import av.logging

    from vidman.data import video

    level = av.logging.get_level()
    av.logging.set_level(av.logging.INFO)
    try:
        with av.logging.Capture() as logs:
            video.encode_frames(path, _moving_texture(3, 32), fps=20, **kwargs)
    finally:
        av.logging.set_level(level)
    caps = [m for _, name, m in logs if name == "libx264" and m.startswith("using cpu capabilities")]
    assert len(caps) == 1, logs
    return caps[0]


def test_x264_is_told_which_kernels_to_use(tmp_path):
    """The option reaches x264: its log names the kernels it took, without AVX-512 where vidman turned it off."""
    from vidman.data import video

    caps = _x264_capabilities(tmp_path / "a.mp4")
    if "asm=" in video.X264_PARAMS:
        assert "AVX2" in caps and "AVX512" not in caps, caps
    # an encode's own x264_params replace the module's (what benchmarks/encode_repro.py compares); x264 names
    # SSE4.2 only on an x86 CPU that has it (elsewhere, an ARM one, it is no kernel level of x264's)
    if "sse4_2" in video.cpu_flags():
        caps = _x264_capabilities(tmp_path / "b.mp4", x264_params=f"{video.X264_OPTIONS}:asm=SSE4.2")
        assert "SSE4.2" in caps and "AVX" not in caps, caps
