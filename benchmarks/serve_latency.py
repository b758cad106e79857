"""Round-trip latency of the websocket policy server vs. in-process ``predict_action_chunk``.

    python benchmarks/serve_latency.py RUN_DIR          # VidManPolicy.from_pretrained(RUN_DIR/model)
    python benchmarks/serve_latency.py --tiny           # a fresh tiny-preset VidManPolicy, two 128 px cameras
    python benchmarks/serve_latency.py --fake           # synthetic policy (two 128 px cameras)

Both paths see the same N observations (varying state, fixed random images in the policy's
cameras/image size) and keep one episode history for the whole run. The server runs in a
background thread of this process (``ServerThread``, loopback), as in the evaluator's ``--server``
mode; the client is vidman's synchronous ``Client``. Prints p50/p99 of the in-process call (before
serving, and again after it, to show the load drifting), the served round trip, the server-side inference and queueing, the protocol overhead (round trip minus
in-process), and the served / in-process ratios, then the command to reproduce.

For a torch policy it also times the served path once more with this (calling) thread's OpenMP
worker threads alive again, as they were before the server freed them (issue 25): two OpenMP pools
in one process make libgomp stop spin-waiting once they outnumber the CPUs (vidman/serving/openmp.py).
``--no-caller-pool`` skips that row.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from vidman.serving import Client, ServerThread, load_policy
from vidman.serving.protocol import image_shapes


class SyntheticPolicy:
    """Stand-in with the real interface: a fixed (H*A, features) projection of pooled images + state."""

    def __init__(self, image_size: int = 128, chunk: int = 10, action_dim: int = 4, state_dim: int = 4) -> None:
        self.metadata = {"action_dim": action_dim, "chunk": chunk, "cameras": ["corner", "gripperPOV"],
                         "image_size": image_size, "fps": 80, "instruction": "text", "state_dim": state_dim}
        rng = np.random.default_rng(0)
        self._w = rng.standard_normal((chunk * action_dim, 2 * 3 * 64 + state_dim)).astype(np.float32)

    def new_history(self) -> list:
        return []

    def predict_action_chunk(self, obs: dict, history: list | None = None) -> np.ndarray:
        feats = []
        for cam in self.metadata["cameras"]:
            img = obs["images"][cam].astype(np.float32) / 255.0  # (H, W, 3)
            h, w, _ = img.shape
            feats.append(img.reshape(8, h // 8, 8, w // 8, 3).mean(axis=(1, 3)).ravel())  # (8*8*3,)
        x = np.concatenate([*feats, obs["state"]])
        if history is not None:
            history.append(x[:4])
        out = np.tanh(self._w @ x)  # (H*A,)
        return out.reshape(self.metadata["chunk"], self.metadata["action_dim"]).astype(np.float32)


def make_observations(metadata: dict, n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, s, dtype=np.uint8) for c, s in image_shapes(metadata).items()}
    d = int(metadata.get("state_dim", 4))
    return [{"images": images, "state": rng.uniform(-1, 1, d).astype(np.float32), "instruction": (metadata.get("known_instructions") or ["pick up the puck"])[0]}
            for _ in range(n)]


def percentiles(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean())}


def time_calls(fn, observations: list[dict], warmup: int) -> list[float]:
    for obs in observations[:warmup]:
        fn(obs)
    out = []
    for obs in observations[warmup:]:
        t = time.perf_counter()
        fn(obs)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def served(client: Client, observations: list[dict], warmup: int) -> tuple[list[float], list[dict]]:
    """Round-trip ms of each timed request, and the server_timing of each."""
    server_ms: list[dict] = []

    def remote(obs: dict) -> None:
        client.predict_action_chunk(obs)
        server_ms.append(client.last_timing)

    return time_calls(remote, observations, warmup), server_ms[warmup:]


def torch_threads() -> int | None:
    return sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", nargs="?", type=Path, help="stage-2 run directory (loads RUN_DIR/model)")
    ap.add_argument("--fake", action="store_true", help="use the synthetic policy instead of a run dir")
    ap.add_argument("--tiny", action="store_true", help="a freshly initialised tiny-preset VidManPolicy")
    ap.add_argument("-n", "--requests", type=int, default=200, help="timed requests per path")
    ap.add_argument("--warmup", type=int, default=10, help="untimed requests first, per path")
    ap.add_argument("--image-size", type=int, default=128, help="synthetic policy camera size (px)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--no-caller-pool", action="store_true",
                    help="skip the served row with this thread's OpenMP workers alive (the issue-25 slowdown)")
    args = ap.parse_args(argv)
    if (args.run_dir is not None) + args.fake + args.tiny != 1:
        ap.error("give exactly one of RUN_DIR, --tiny, --fake")
    if args.requests < 1 or args.warmup < 0:
        ap.error(f"--requests must be >= 1 and --warmup >= 0, got {args.requests}, {args.warmup}")

    if args.tiny:  # latency does not depend on training: the tiny preset's architecture, fresh weights
        from inference import build_policy  # the sibling script (this folder is sys.path[0])

        policy = build_policy("tiny", "cpu")
        policy.input_image_size = args.image_size  # robots send 128 px frames; the policy resizes them
    else:
        policy = SyntheticPolicy(args.image_size) if args.fake else load_policy(args.run_dir)
    if callable(getattr(policy, "warmup", None)):
        policy.warmup()
    observations = make_observations(policy.metadata, args.warmup + args.requests)

    history = policy.new_history()
    local = time_calls(lambda o: policy.predict_action_chunk(o, history=history), observations, args.warmup)

    with ServerThread(policy) as server, Client(server.uri) as client:  # start() frees this thread's OpenMP workers
        rtt, timed = served(client, observations, args.warmup)
        caller_pool = None
        if not args.no_caller_pool and not args.fake:
            import torch

            torch.ones(1 << 20).add_(1)  # one parallel region: this thread's OpenMP pool is back
            caller_pool = served(client, observations, args.warmup)
    local_after = time_calls(lambda o: policy.predict_action_chunk(o, history=history), observations, args.warmup)

    result = {
        "policy": "synthetic" if args.fake else "tiny preset (fresh weights)" if args.tiny else str(args.run_dir),
        "cameras": {c: list(s) for c, s in image_shapes(policy.metadata).items()},
        "requests": args.requests,
        "torch_threads": torch_threads(),
        "in_process": percentiles(local),
        "in_process_after": percentiles(local_after),  # the same calls once the server has stopped (load drift)
        "round_trip": percentiles(rtt),
        "server_infer": percentiles([t["infer_ms"] for t in timed]),
        "server_queue": percentiles([t["queue_ms"] for t in timed]),
    }
    result["overhead"] = {k: result["round_trip"][k] - result["in_process"][k] for k in ("p50_ms", "p99_ms")}
    result["ratio"] = {f"{k}_{q}": result[k][f"{q}_ms"] / result["in_process"][f"{q}_ms"]
                       for k in ("round_trip", "server_infer") for q in ("p50", "p99")}
    if caller_pool is not None:
        result["caller_pool"] = {"round_trip": percentiles(caller_pool[0]),
                                 "server_infer": percentiles([t["infer_ms"] for t in caller_pool[1]])}
    cmd = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])

    print(f"policy: {result['policy']}   cameras: {result['cameras']}   timed requests: {args.requests}   "
          f"torch threads: {result['torch_threads']}")
    print(f"{'path':<34}{'p50 ms':>10}{'p99 ms':>10}")
    rows = [("in-process predict", result["in_process"]), ("  again, after serving", result["in_process_after"]),
            ("websocket round trip", result["round_trip"]),
            ("  server infer_ms", result["server_infer"]), ("  server queue_ms", result["server_queue"]),
            ("protocol overhead", {f"{q}_ms": result["overhead"][f"{q}_ms"] for q in ("p50", "p99")})]
    if "caller_pool" in result:
        rows += [("caller's OpenMP pool alive (#25):", None),
                 ("  websocket round trip", result["caller_pool"]["round_trip"]),
                 ("  server infer_ms", result["caller_pool"]["server_infer"])]
    for name, r in rows:
        print(name if r is None else f"{name:<34}{r['p50_ms']:>10.3f}{r['p99_ms']:>10.3f}")
    ratio = result["ratio"]
    print(f"served / in-process: round trip {ratio['round_trip_p50']:.2f}x p50, {ratio['round_trip_p99']:.2f}x p99; "
          f"server infer {ratio['server_infer_p50']:.2f}x p50, {ratio['server_infer_p99']:.2f}x p99")
    if "caller_pool" in result:
        print(f"  with the caller's OpenMP pool alive: server infer "
              f"{result['caller_pool']['server_infer']['p50_ms'] / result['in_process']['p50_ms']:.2f}x p50")
    print(f"reproduce: {cmd}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
