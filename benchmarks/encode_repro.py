"""Does the H.264 encoder give the same bytes for the same frames every time? The encoder row of
docs/guide/reliability.md ("Collections are reproducible"), with x264's AVX-512 kernels on and off.

    python benchmarks/encode_repro.py [--task reach-v3] [--camera gripperPOV] [--size 32] [--encodes 300]
    python benchmarks/encode_repro.py --video FILE.mp4 [--frames 51] [--stride 2]   # frames decoded from a video

One scripted-expert episode is rendered (or the frames are decoded from FILE), then encoded ``--encodes``
times in this process by ``encode_frames`` for each setting, each encode after the heap was dirtied (random
arrays, frames and a small encode of random frames, then freed: what a collection does between two
episodes). Settings:
  x264's choice   the x264-params without ``asm``: x264 uses every kernel the CPU has (AVX-512 included)
  vidman          ``vidman.data.video.X264_PARAMS``, what the library encodes with on this CPU
  asm=SSE4.2      kernels below AVX, for reference (x264's float kernels differ by SIMD level by design, so
                  another level may give other bytes, but always the same ones)
  svt-av1         ``codec="av1"`` (libsvtav1, the writer's other codec and lerobot's default), with its own
                  choice of kernels and threads; not in the default settings
Prints, per setting, how many encodes differ from the setting's most common bytes and in which frames
(decoded), and whether that common output equals SSE4.2's (H.264 settings). Exit status 1 if one of
vidman's own settings (vidman, svt-av1) ever gave other bytes for the same frames.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import shlex
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np


def frames_of(args) -> np.ndarray:
    from vidman.data.video import decode_all

    if args.video:
        return decode_all(args.video)[: args.frames, :: args.stride, :: args.stride]
    from vidman.sim.collect import expert_episode
    from vidman.sim.metaworld import close_cached_env, split_configs

    data = expert_episode(args.task, split_configs(0, 1, 0)[0][0], (args.camera,), args.size, args.max_steps)["data"]
    close_cached_env()
    return data[f"observation.images.{args.camera}"]


def dirty_heap(rng: np.random.Generator, tmp: Path) -> None:
    """Allocate, fill and free what a collection allocates between episodes."""
    import av

    from vidman.data.video import RGB_KWARGS, encode_frames  # RGB_KWARGS: threads=1 where PyAV has it (>= 16)

    junk = [rng.integers(0, 256, (int(rng.integers(1, 200)), 1024), dtype=np.uint8) for _ in range(20)]
    frames = [av.VideoFrame.from_ndarray(rng.integers(0, 256, (s, s, 3), dtype=np.uint8), format="rgb24")
              .reformat(format="yuv420p", **RGB_KWARGS) for s in (32, 48, 64)]
    encode_frames(tmp / "junk.mp4", rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8), fps=10)
    del junk, frames


def run_setting(frames: np.ndarray, codec: str, params: str | None, encodes: int, tmp: Path, seed: int) -> dict:
    from vidman.data import video

    rng, hashes, paths = np.random.default_rng(seed), [], {}
    for i in range(encodes):
        dirty_heap(rng, tmp)
        path = tmp / f"enc{i % 2}.mp4"
        video.encode_frames(path, frames, fps=10, codec=codec, x264_params=params)
        data = path.read_bytes()
        h = hashlib.sha256(data).hexdigest()
        hashes.append(h)
        paths.setdefault(h, tmp / f"{h[:16]}.mp4").write_bytes(data)
    common, _ = Counter(hashes).most_common(1)[0]
    ref = video.decode_all(paths[common])
    differ = []
    for i, h in enumerate(hashes):
        if h != common:
            got = video.decode_all(paths[h])
            differ.append({"encode": i, "frames": [t for t in range(len(ref)) if not np.array_equal(ref[t], got[t])]})
    return {"codec": codec, "params": params, "encodes": encodes, "distinct": len(set(hashes)), "common": common, "differ": differ}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--camera", default="gripperPOV")
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--video", default=None, help="encode frames decoded from this file instead of a rendered episode")
    p.add_argument("--frames", type=int, default=51, help="with --video: how many of its frames")
    p.add_argument("--stride", type=int, default=1, help="with --video: keep every k-th pixel (2: 64 px to 32)")
    p.add_argument("--encodes", type=int, default=300)
    p.add_argument("--settings", default="x264's choice,vidman,asm=SSE4.2", help="comma-separated, of those above")
    p.add_argument("--seed", type=int, default=0, help="of the heap-dirtying random content")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)

    from vidman.data.video import X264_OPTIONS, X264_PARAMS, cpu_flags

    settings = {"x264's choice": ("h264", X264_OPTIONS), "vidman": ("h264", X264_PARAMS),
                "asm=SSE4.2": ("h264", f"{X264_OPTIONS}:asm=SSE4.2"), "svt-av1": ("av1", None)}
    if unknown := [k for k in args.settings.split(",") if k not in settings]:
        p.error(f"--settings: unknown {unknown}; expected some of {sorted(settings)}")
    settings = {k: settings[k] for k in args.settings.split(",")}
    frames = np.ascontiguousarray(frames_of(args))
    flags = cpu_flags()
    print(f"frames {frames.shape}; CPU {platform.processor() or platform.machine()}, "
          f"AVX-512 flags: {sorted(f for f in flags if f.startswith('avx512')) or 'none'}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (codec, params) in settings.items():
            d = Path(tmp) / name.replace(" ", "_").replace("'", "").replace("=", "_")
            d.mkdir()
            results[name] = run_setting(frames, codec, params, args.encodes, d, args.seed)
    sse = results["asm=SSE4.2"]["common"] if "asm=SSE4.2" in results else None
    print(f"{'setting':<15} {'x264-params (or codec)':<32} {'differ':>10}  {'= SSE4.2':>8}  frames that differed (first 5 encodes)")
    for name, r in results.items():
        print(f"{name:<15} {r['params'] or r['codec']:<32} {len(r['differ']):>4} of {r['encodes']:<4} {'-' if sse is None or r['codec'] != 'h264' else str(r['common'] == sse):>8}  "
              f"{[d['frames'] for d in r['differ'][:5]]}")
    print("reproduce: python benchmarks/encode_repro.py " + shlex.join(argv if argv is not None else sys.argv[1:]))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "shape": list(frames.shape), "results": results}, indent=1))
    return 1 if any(results.get(k, {}).get("differ") for k in ("vidman", "svt-av1")) else 0


if __name__ == "__main__":
    sys.exit(main())
