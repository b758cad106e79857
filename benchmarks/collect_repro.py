"""Is a Meta-World collection the same under other process conditions? The layer table of
docs/guide/reliability.md ("Collections are reproducible"), layer by layer.

    python benchmarks/collect_repro.py [--task push-v3] [--episodes 2] [--size 128] [--max-steps 100]

Each variant rolls the scripted expert on the same configurations in a fresh process and hashes, per
episode: the states and actions (simulation and expert), the raw frames of each camera before encoding
(renderer), and the H.264 bytes ``encode_frames`` writes of them (encoder). Variants:
  plain           the reference
  again           the same, a second process
  other-first     the process first renders an episode of another task and another configuration seed
  lp-threads=N    LP_NUM_THREADS=N (llvmpipe's rasteriser threads), N = 0, 2, 5
  one-cpu         pinned to CPU 0 (``os.sched_setaffinity``; skipped on a 1-CPU machine)
Prints, per variant and layer, "identical" or how many episodes (and raw frames) differ from ``plain``,
and the command to reproduce. Exit status 1 if anything differs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

LAYERS = ("simulation", "renderer", "encoder")


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:16]


def hash_episodes(task: str, episodes: int, cameras: tuple[str, ...], size: int, max_steps: int,
                  other_first: bool) -> list[dict]:
    """Per episode: the hash of its states and actions, and of each camera's raw frames (each frame) and mp4."""
    from vidman.data.video import encode_frames
    from vidman.sim.collect import expert_episode
    from vidman.sim.metaworld import split_configs

    if other_first:  # another task, another configuration seed, before the episodes compared
        expert_episode("drawer-open-v3", split_configs(7, 1, 0)[0][0], cameras, size, 40)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, config in enumerate(split_configs(0, episodes, 0)[0]):
            data = expert_episode(task, config, cameras, size, max_steps)["data"]
            rec = {"simulation": _sha(data["observation.state"].tobytes() + data["action"].tobytes())}
            for c in cameras:
                frames = data[f"observation.images.{c}"]
                path = Path(tmp) / f"{k}_{c}.mp4"
                encode_frames(path, frames, fps=80)
                rec[f"renderer/{c}"] = [_sha(f.tobytes()) for f in frames]
                rec[f"encoder/{c}"] = _sha(path.read_bytes())
            out.append(rec)
    return out


def variants(cpus: int) -> dict[str, dict]:
    """name -> {"env": extra environment, "pin": pin to CPU 0, "other_first": bool}."""
    v = {"plain": {}, "again": {}, "other-first": {"other_first": True}}
    v |= {f"lp-threads={n}": {"env": {"LP_NUM_THREADS": str(n)}} for n in (0, 2, 5)}
    if cpus > 1:
        v["one-cpu"] = {"pin": True}
    return v


def compare(ref: list[dict], got: list[dict]) -> dict[str, str]:
    """Per layer: "identical", or how many episodes (and raw frames) differ."""
    res = {}
    for layer in LAYERS:
        keys = [k for k in ref[0] if k.split("/")[0] == layer]
        eps = sum(any(r[k] != g[k] for k in keys) for r, g in zip(ref, got))
        if layer == "renderer":
            frames = sum(a != b for r, g in zip(ref, got) for k in keys for a, b in zip(r[k], g[k]))
            total = sum(len(r[k]) for r in ref for k in keys)
            res[layer] = "identical" if not eps else f"{eps} of {len(ref)} episodes ({frames} of {total} frames) differ"
        else:
            res[layer] = "identical" if not eps else f"{eps} of {len(ref)} episodes differ"
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="push-v3", help="Meta-World task")
    ap.add_argument("--episodes", type=int, default=2, help="episodes (training configurations of seed 0)")
    ap.add_argument("--cameras", default="corner,gripperPOV", help="comma list of cameras")
    ap.add_argument("--size", type=int, default=128, help="frame size (px)")
    ap.add_argument("--max-steps", type=int, default=100, help="episode step limit")
    ap.add_argument("--variants", default=None, help="comma list of variants (default: all; 'plain' always runs)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)  # JSON of one variant, run in this process
    args = ap.parse_args(argv)
    cameras = tuple(c for c in args.cameras.split(",") if c)
    if args.child is not None:
        spec = json.loads(args.child)
        if spec.get("pin"):
            os.sched_setaffinity(0, {0})
        print(json.dumps(hash_episodes(args.task, args.episodes, cameras, args.size, args.max_steps,
                                       bool(spec.get("other_first")))))
        return {}
    if args.episodes < 1 or args.size < 2 or args.size % 2 or args.max_steps < 1:
        ap.error("--episodes and --max-steps must be >= 1, --size a positive even number")
    known = variants(len(os.sched_getaffinity(0)))
    chosen = ["plain"] + [v for v in (args.variants.split(",") if args.variants else known) if v and v != "plain"]
    bad = [v for v in chosen if v not in known]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {', '.join(known)}")
    hashes = {}
    for name in chosen:
        spec = known[name]
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **spec.get("env", {})}
        cmd = [sys.executable, __file__, "--child", json.dumps(spec), "--task", args.task, "--episodes",
               str(args.episodes), "--cameras", args.cameras, "--size", str(args.size), "--max-steps", str(args.max_steps)]
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if out.returncode:
            raise SystemExit(f"variant {name} failed:\n{out.stderr[-2000:]}")
        hashes[name] = json.loads(out.stdout.strip().splitlines()[-1])
    table = {name: compare(hashes["plain"], h) for name, h in hashes.items() if name != "plain"}
    print(f"{args.task}, {args.episodes} episodes, cameras {', '.join(cameras)} at {args.size} px, "
          f"{args.max_steps}-step limit; each variant against 'plain', each in a fresh process")
    print(f"{'variant':<16}" + "".join(f"{layer:<42}" for layer in LAYERS))
    for name, row in table.items():
        print(f"{name:<16}" + "".join(f"{row[layer]:<42}" for layer in LAYERS))
    cmd = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    print(f"reproduce: {cmd}")
    same = all(v == "identical" for row in table.values() for v in row.values())
    result = {"table": table, "identical": same, "command": cmd, "hashes": hashes}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    res = main()
    sys.exit(0 if res.get("identical", True) else 1)
