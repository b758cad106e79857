"""Fault and bad-input probe: what a careless or hostile user does to training and serving, and what is lost.

    python benchmarks/reliability_probe.py --kills 20 --interrupts 20 --exports 20 --clients 20

Training: a child process trains a small MLP with the real trainer (checkpoint every 20 of 200
steps) and is sent SIGKILL, or SIGINT, at a random moment of its training. The run is then resumed
in this process and compared with an uninterrupted run (weights and EMA, bit for bit); the steps
lost are those logged after the last checkpoint. Export: a child re-exports a tiny-preset policy in a
loop (``save_pretrained``) and is sent SIGKILL at a random moment; a complete model must then load
from ``model/`` (or ``model.old/``, which the next export puts back). Serving: a tiny-preset policy
(fresh weights, MiniLM text) behind ``ServerThread`` gets the bad inputs listed in BAD_INPUTS, a
flood of 6 MB instructions while another client is timed, and concurrent clients whose chunks are
compared with in-process inference. Prints one JSON summary and the command.
"""

from __future__ import annotations

import argparse
import json
import random
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

STEPS, CKPT_EVERY = 200, 20


class MLP(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(32, 256), nn.ReLU(), nn.Dropout(0.1), nn.Linear(256, 256), nn.ReLU(),
                                 nn.Linear(256, 8))

    def forward(self, batch):
        return ((self.net(batch["x"]) - batch["y"]) ** 2).mean(), {}


class Source:
    def __init__(self) -> None:
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(512, 32, generator=g)
        self.y = torch.tanh(self.x @ torch.randn(32, 8, generator=g))

    def __len__(self) -> int:
        return len(self.x)

    def batch(self, idx):
        return {"x": self.x[idx], "y": self.y[idx]}


def _cfg():
    from vidman.training.trainer import TrainConfig

    return TrainConfig(steps=STEPS, batch_size=64, lr=1e-3, ckpt_every=CKPT_EVERY, log_every=1, progress=False)


def _train(run: Path) -> MLP:
    from vidman.training.trainer import train

    model = MLP()
    train(model, Source(), _cfg(), run)
    return model


def _tiny_policy():
    from inference import build_policy  # the sibling script (this folder is sys.path[0])

    from vidman.models.text import TextConfig

    policy = build_policy("tiny", "cpu")
    policy.config.text = policy.instructions.text_cfg = TextConfig(encoder="minilm")  # new instructions are encoded
    return policy


def child(mode: str, run: str) -> None:
    torch.set_num_threads(1)
    if mode == "train":
        print("ready", flush=True)
        _train(Path(run))
    else:  # export forever
        policy = _tiny_policy()
        print("ready", flush=True)
        while True:
            policy.save_pretrained(Path(run) / "model")


# -- training faults --------------------------------------------------------------------------------

def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def training_faults(sig: int, n: int, root: Path, ref: dict, ref_ema: dict, seconds: float, rng) -> dict:
    from safetensors.torch import load_file

    from vidman.runs import checkpoints, latest_checkpoint, load_checkpoint

    out = {"trials": n, "during_training": 0, "unloadable_checkpoints": 0, "bit_identical": 0, "steps_lost": []}
    for i in range(n):
        run = root / f"{signal.Signals(sig).name}-{i}"
        proc = subprocess.Popen([sys.executable, __file__, "--child", "train", str(run)], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True)
        proc.stdout.readline()  # "ready": imports done, train() starts
        time.sleep(rng.uniform(0.0, seconds))
        finished = proc.poll() is not None
        proc.send_signal(sig)
        proc.wait()
        out["during_training"] += not finished
        for c in checkpoints(run):
            try:
                load_checkpoint(c)
            except (ValueError, OSError):
                out["unloadable_checkpoints"] += 1
        logged = [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()] \
            if (run / "metrics.jsonl").exists() else []
        ckpt = latest_checkpoint(run)
        saved = json.loads((ckpt / "state.json").read_text())["step"] if ckpt else 0
        out["steps_lost"].append((max(logged) if logged else 0) - saved)
        resumed = _train(run)
        ema = load_file(latest_checkpoint(run) / "ema.safetensors")
        out["bit_identical"] += _same(ref, resumed.state_dict()) and _same(ref_ema, ema)
    lost = out.pop("steps_lost")
    out["steps_lost_max"], out["steps_lost_mean"] = max(lost), float(np.mean(lost))
    return out


def export_faults(n: int, root: Path, rng) -> dict:
    from vidman.models.vidman import VidManPolicy

    run = root / "export"
    out = {"trials": n, "complete_model_after_kill": 0, "restored_by_next_export": 0}
    policy = _tiny_policy()
    policy.save_pretrained(run / "model")
    for _ in range(n):
        proc = subprocess.Popen([sys.executable, __file__, "--child", "export", str(run)], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True)
        proc.stdout.readline()
        time.sleep(rng.uniform(0.0, 3.0))
        proc.kill()
        proc.wait()
        for d in (run / "model", run / "model.old"):
            try:
                VidManPolicy.from_pretrained(d)
                out["complete_model_after_kill"] += 1
                break
            except (FileNotFoundError, ValueError, KeyError, OSError):
                continue
        policy.save_pretrained(run / "model")
        out["restored_by_next_export"] += sorted(p.name for p in run.iterdir()) == ["model"]
    return out


# -- serving ---------------------------------------------------------------------------------------

def _obs(policy, seed: int, **kw) -> dict:
    from vidman.serving.protocol import image_shapes

    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 255, s, dtype=np.uint8) for c, s in image_shapes(policy.metadata).items()},
            "state": rng.normal(size=4).astype(np.float32), "instruction": "push the puck to the goal", **kw}


def _bad_inputs(policy) -> dict:
    from vidman.serving.protocol import packb

    o = lambda **kw: packb(_obs(policy, 0, **kw))  # noqa: E731
    state = lambda *v, dt=np.float32: np.array(v, dt)  # noqa: E731
    return {
        "malformed msgpack": b"\x93\x01", "text frame": "hello", "not a map": packb([1, 2, 3]),
        "missing state": packb({k: v for k, v in _obs(policy, 0).items() if k != "state"}),
        "wrong image shape": o(images={c: np.zeros((8, 8, 3), np.uint8) for c in policy.metadata["cameras"]}),
        "wrong image dtype": o(images={c: np.zeros((64, 64, 3), np.int64) for c in policy.metadata["cameras"]}),
        "NaN state": o(state=state(np.nan, 0, 0, 0)), "inf state": o(state=state(np.inf, 0, 0, 0)),
        "float32 3e38 state": o(state=state(3e38, 0, 0, 0)), "float64 1e300 state": o(state=state(1e300, 0, 0, 0, dt=np.float64)),
        "state 1e6 (out of range: warning)": o(state=state(1e6, 0, 0, 0)),
        "wrong state length": o(state=state(0, 0)), "int state": o(state=np.zeros(4, np.int32)),
        "6 MB instruction": o(instruction="x" * 6_000_000), "200-word instruction": o(instruction="open the drawer " * 70),
        "non-str instruction": o(instruction=7), "unknown key": o(instructions="typo"), "negative step": o(step=-1),
        "frame over max_message_bytes (9 MB)": packb({"pad": np.zeros(9 * 2**20, np.uint8)}),
        "frame over the hard limit (33 MB)": packb({"pad": np.zeros(33 * 2**20, np.uint8)}),
    }


def _send(uri: str, frame) -> str:
    import websockets
    from websockets.sync.client import connect

    from vidman.serving.protocol import unpackb

    with connect(uri, max_size=None) as ws:
        ws.recv()
        ws.send(frame)
        try:
            reply = ws.recv(timeout=60)
        except websockets.ConnectionClosed as e:
            return f"closed {e.rcvd.code if e.rcvd else '?'}"
    if isinstance(reply, str):
        return "error frame: " + reply.strip().splitlines()[-1][:160]
    r = unpackb(reply)
    return f"actions finite={bool(np.isfinite(r['actions']).all())}" + (f", warnings={r['warnings']}" if "warnings" in r else "")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def serving(clients: int, requests: int) -> dict:
    from vidman.serving import Client, ServerConfig, ServerThread
    from vidman.serving.protocol import packb

    policy = _tiny_policy()
    out: dict = {}
    try:
        ServerConfig(host="0.0.0.0")
        out["0.0.0.0 without --api-key"] = "served"
    except ValueError as e:
        out["0.0.0.0 without --api-key"] = "refused: " + str(e)[:80]
    with ServerThread(policy) as st:
        good = Client(st.uri)
        out["bad_inputs"] = {}
        for name, frame in _bad_inputs(policy).items():
            out["bad_inputs"][name] = _send(st.uri, frame)
            assert np.isfinite(good.predict_action_chunk(_obs(policy, 1))).all()  # still served
        out["bad_inputs_then_served"] = True

        # a flood of 6 MB instructions, and new (valid) instructions, while another client is timed
        def timed(n: int) -> list[float]:
            ms = []
            for i in range(n):
                t = time.perf_counter()
                good.predict_action_chunk(_obs(policy, i))
                ms.append((time.perf_counter() - t) * 1e3)
            return ms

        quiet = timed(20)
        rss0 = _rss_mb()
        stop = threading.Event()

        def flood(instruction) -> None:
            for i in range(30):
                _send(st.uri, packb(_obs(policy, 0, instruction=instruction(i))))
            stop.set()

        for name, instr in (("30 instructions of 6 MB", lambda i: chr(65 + i % 26) * 6_000_000),
                            ("30 new valid instructions", lambda i: f"push the puck {i} times to the goal")):
            stop.clear()
            th = threading.Thread(target=flood, args=(instr,))
            th.start()
            during = []
            while not stop.is_set():
                during += timed(1)
            th.join()
            out[name] = {"other_client_ms_p50": float(np.median(during)), "other_client_ms_max": float(np.max(during)),
                         "requests_timed": len(during), "rss_mb_after": _rss_mb()}
        out["quiet_ms_p50"], out["quiet_ms_max"] = float(np.median(quiet)), float(np.max(quiet))
        out["rss_mb_before_floods"], out["rss_mb_after_floods"] = rss0, _rss_mb()
        out["instructions_cached_beyond_training"] = len(policy.instructions.recent)

        # concurrent clients: each gets exactly the chunks in-process inference gives its episode
        obs = {c: [_obs(policy, 1000 * c + r) for r in range(requests)] for c in range(clients)}
        got: dict = {}

        def client(c: int) -> None:
            with Client(st.uri) as cl:
                got[c] = [cl.predict_action_chunk(o) for o in obs[c]]

        threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
        t = time.perf_counter()
        [th.start() for th in threads]
        [th.join() for th in threads]
        wall = time.perf_counter() - t
    diffs = []
    for c in range(clients):
        h = policy.new_history()
        diffs += [float(np.abs(policy.predict_action_chunk(o, h) - g).max()) for o, g in zip(obs[c], got[c])]
    out["concurrency"] = {"clients": clients, "requests_each": requests, "answered": sum(map(len, got.values())),
                          "max_abs_diff_vs_in_process": max(diffs), "seconds": wall}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--interrupts", type=int, default=20)
    ap.add_argument("--exports", type=int, default=20)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--requests", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "vidman_reliability_probe"),
                    help="scratch directory (default: the system temporary directory's vidman_reliability_probe)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(*a.child)
        return {}
    import shutil

    from safetensors.torch import load_file

    from vidman.runs import latest_checkpoint

    torch.set_num_threads(1)
    root = Path(a.out)
    shutil.rmtree(root, ignore_errors=True)
    rng = random.Random(a.seed)
    t = time.perf_counter()
    ref_model = _train(root / "reference")
    seconds = time.perf_counter() - t
    ref, ref_ema = ref_model.state_dict(), load_file(latest_checkpoint(root / "reference") / "ema.safetensors")
    report = {"training_seconds": seconds,
              "kill -9 during training": training_faults(signal.SIGKILL, a.kills, root, ref, ref_ema, seconds, rng),
              "SIGINT during training": training_faults(signal.SIGINT, a.interrupts, root, ref, ref_ema, seconds, rng),
              "kill -9 during model export": export_faults(a.exports, root, rng),
              "serving": serving(a.clients, a.requests)}
    report["command"] = "python benchmarks/reliability_probe.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    print(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
