"""MP4 video I/O with PyAV: encode episode segments, join them without re-encoding, decode frames.

LeRobot v3.0 stores many episodes back to back in one mp4 per camera; a frame of episode ``e`` at
time ``t`` (seconds from the episode start) lives at ``from_timestamp[e] + t`` in that file.
Frame conversion to RGB runs single-threaded: PyAV >= 16 gives swscale an automatic thread pool
(``to_ndarray(threads=0)``) that survives in a cached context, and a DataLoader worker forked after
the parent converted a frame deadlocks on it, so ``threads=1`` is passed there. PyAV 15 (what
lerobot[dataset] installs) has no ``threads`` argument and converts on the calling thread already.
Decoding a range seeks to the keyframe at or before its start and decodes forward (``iter_decode``),
so a short GOP (the writer's default is 10) keeps episode reads cheap.
H.264 is encoded on one thread (``ENCODE_THREADS``): libx264 left to choose picks 1.5 x the CPUs the
process may run on (its affinity mask), and its bitstream depends on that count, so the same frames
encoded under ``taskset -c 0`` (or a 1-CPU container or cpuset) and on 2 CPUs decoded differently in
every frame (up to 55 of 255 levels). With a fixed count the files are byte-identical on any machine
and under any load (docs/guide/reliability.md, "Collections are reproducible").
On a CPU with AVX-512, x264 is also told to keep to its AVX2 kernels (``x264_params``): its AVX-512 ones
made the same frames encode to other bytes now and then, by what the process's heap held before (one
encode in 60 to 600, each time in a run of frames up to the next keyframe; never with
``asm=AVX2``, whose bytes equal SSE4.2's; ``benchmarks/encode_repro.py``). Elsewhere x264 picks its own.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration at info level

import av  # noqa: E402

from vidman.io import atomic_file  # noqa: E402

# to_ndarray's keyword arguments: threads=1 where PyAV has the argument (>= 16; see the docstring)
RGB_KWARGS = {"threads": 1} if int(av.__version__.split(".")[0]) >= 16 else {}

# Encoder names for the codecs the writer accepts (lerobot's VALID_VIDEO_CODECS minus hevc).
ENCODERS = {"h264": "libx264", "libx264": "libx264", "av1": "libsvtav1", "libsvtav1": "libsvtav1"}
ENCODE_THREADS = 1  # libx264 threads: a fixed count makes its output independent of the machine (see above)
X264_OPTIONS = "scenecut=0"  # keyframes every `gop` frames exactly, so episode reads seek to a fixed grid
# x264's own name for its kernels up to AVX2 (with AVX, FMA3, BMI1/2 and LZCNT, which every AVX-512 CPU has)
X264_ASM_WITHOUT_AVX512 = "AVX2"


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (``avx2``, ``avx512bw``, ...); none where that file is absent."""
    try:
        with open(cpuinfo) as f:  # the first CPU's line is enough: every CPU lists the same
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "flags":
                    return frozenset(value.split())
    except OSError:
        pass
    return frozenset()


def x264_params(flags: frozenset[str] | None = None) -> str:
    """libx264's ``x264-params`` for every encode: AVX-512 kernels off where x264 would use them (see above).

    x264 takes AVX-512 only with F, CD, BW, DQ and VL; on such a CPU ``asm=AVX2`` keeps every other kernel."""
    flags = cpu_flags() if flags is None else flags
    if {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"} <= flags:
        return f"{X264_OPTIONS}:asm={X264_ASM_WITHOUT_AVX512}"
    return X264_OPTIONS


X264_PARAMS = x264_params()


class VideoError(ValueError):
    """A video file is missing, unreadable, or lacks a requested frame (message names the file)."""


def encode_frames(path: str | Path, frames: np.ndarray, fps: int, codec: str = "h264", gop: int = 10,
                  crf: int | None = None, x264_params: str | None = None) -> None:
    """Encode uint8 frames (T, H, W, 3) into an mp4 at ``fps``; pix_fmt yuv420p, keyframe every ``gop``.

    ``x264_params`` (libx264 only) replaces ``X264_PARAMS``, this CPU's setting, for this encode."""
    if codec not in ENCODERS:
        raise ValueError(f"unknown video codec {codec!r}; expected one of {sorted(ENCODERS)}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames for {path} must be uint8 (T, H, W, 3), got {frames.dtype} {frames.shape}")
    _, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise ValueError(f"yuv420p needs even frame sizes, got {h}x{w} for {path}")
    enc = ENCODERS[codec]
    opts = {"g": str(gop)}
    if enc == "libx264":
        opts |= {"preset": "veryfast", "crf": str(18 if crf is None else crf), "x264-params": X264_PARAMS if x264_params is None else x264_params}
    else:
        opts |= {"preset": "12", "crf": str(30 if crf is None else crf)}
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(enc, rate=fps, options=opts)
        cc = stream.codec_context  # PyAV 19 deprecates the stream's own width/height/pix_fmt/thread_* setters
        cc.width, cc.height, cc.pix_fmt = w, h, "yuv420p"
        cc.gop_size = gop
        cc.time_base = Fraction(1, fps)
        if enc == "libx264":  # SVT-AV1's output was the same on 1 and 2 CPUs; x264's was not
            cc.thread_count = ENCODE_THREADS
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def concat_videos(segments: list[str | Path], out_path: str | Path, fps: int) -> list[tuple[float, float]]:
    """Join mp4 segments (same encoder settings) into one file by remuxing packets, no re-encode.

    Returns each segment's (from_timestamp, to_timestamp) in seconds inside the joined file; a
    segment of T frames spans exactly T / fps seconds.
    """
    spans: list[tuple[float, float]] = []
    with atomic_file(out_path) as tmp, av.open(str(tmp), "w", format="mp4") as out:
        ostream = None
        offset_frames = 0
        for seg in segments:
            with _open(seg) as inp:
                istream = inp.streams.video[0]
                if ostream is None:
                    ostream = out.add_stream_from_template(istream, opaque=True)
                tb = istream.time_base
                shift = int(round(offset_frames / fps / tb))  # segment start in the input time base
                n = 0
                for packet in inp.demux(istream):
                    if packet.dts is None and packet.pts is None:
                        continue  # flush packet
                    packet.pts = None if packet.pts is None else packet.pts + shift
                    packet.dts = None if packet.dts is None else packet.dts + shift
                    packet.stream = ostream
                    out.mux(packet)
                    n += 1
                frames = istream.frames or n
            spans.append((offset_frames / fps, (offset_frames + frames) / fps))
            offset_frames += frames
    return spans


def probe(path: str | Path) -> dict:
    """lerobot's per-feature ``info`` dict for a video file (video.height, video.codec, ...)."""
    with _open(path) as c:
        s = c.streams.video[0]
        cc = s.codec_context
        return {
            "video.height": cc.height,
            "video.width": cc.width,
            "video.codec": cc.codec.canonical_name,
            "video.pix_fmt": cc.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(round(float(s.average_rate or s.base_rate))),
            "video.channels": 3,
            "has_audio": len(c.streams.audio) > 0,
        }


def scan(path: str | Path) -> dict:
    """Decode every frame of a video without converting it to RGB: {"frames": N, "height", "width", "fps"}.
    A file whose frame size changes mid-stream, or that holds no frame, is a ``VideoError`` naming it."""
    n, size = 0, None
    with _open(path) as c:
        s = c.streams.video[0]
        s.codec_context.thread_type = "AUTO"
        rate = s.average_rate or s.base_rate
        try:
            for frame in c.decode(s):
                if size is None:
                    size = (frame.height, frame.width)
                elif (frame.height, frame.width) != size:
                    raise VideoError(f"video {path}: frame {n} is {frame.height}x{frame.width}, the frames before "
                                     f"it {size[0]}x{size[1]}; re-encode it at one size (ffmpeg -vf scale=W:H)")
                n += 1
        except av.error.FFmpegError as e:
            raise VideoError(f"cannot decode {path} (after {n} frames): {e}") from e
    if not n:
        raise VideoError(f"video {path} holds no decodable frame")
    return {"frames": n, "height": size[0], "width": size[1], "fps": float(rate) if rate else 0.0}


def _open(path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    try:
        c = av.open(str(path))
    except (av.error.FFmpegError, OSError) as e:
        raise VideoError(f"cannot open video file {path}: {e}") from e
    if not c.streams.video:
        c.close()
        raise VideoError(f"video file {path} has no video stream")
    return c


def iter_decode(path: str | Path, start_s: float = 0.0, end_s: float = np.inf, threads: int = 2):
    """Yield every frame with start_s <= t < end_s, decoded sequentially: uint8 (H, W, 3) each.

    The same frames, in the same order, as ``decode_all``; only one frame is held at a time. Without
    bounds (the defaults) every decoded frame is yielded, whatever its timestamp (``scan`` counts them so)."""
    bounded = start_s > 0 or end_s < np.inf
    with _open(path) as c:
        s = c.streams.video[0]
        s.codec_context.thread_type = "AUTO"
        s.codec_context.thread_count = threads
        eps = 0.25 / float(s.average_rate or 30)
        if start_s > 0:
            c.seek(int(start_s / s.time_base), stream=s, backward=True, any_frame=False)
        try:
            for frame in c.decode(s):
                if bounded:
                    t = float(frame.pts * s.time_base)
                    if t < start_s - eps:
                        continue
                    if t >= end_s - eps:
                        break
                yield frame.to_ndarray(format="rgb24", **RGB_KWARGS)
        except av.error.FFmpegError as e:
            raise VideoError(f"cannot decode {path}: {e}") from e


def decode_all(path: str | Path, start_s: float = 0.0, end_s: float = np.inf, threads: int = 2) -> np.ndarray:
    """Every frame with start_s <= t < end_s, decoded sequentially: uint8 (N, H, W, 3)."""
    out = list(iter_decode(path, start_s, end_s, threads))
    if not out:
        raise VideoError(f"video {path} has no frames in [{start_s}, {end_s}) s")
    return np.stack(out)
