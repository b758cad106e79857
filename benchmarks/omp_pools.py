"""Where a policy call runs, and whose OpenMP pools are alive: the table of docs/guide/serving.md.

    python benchmarks/omp_pools.py [-n 35] [--warmup 5] [--json OUT.json]

Each case runs in a fresh process (a pool, once started, lives as long as its thread), on the same
fresh tiny-preset policy (benchmarks/inference.py ``build_policy``) and the same observations:
  main              built, warmed up and timed on the main thread
  worker            built and warmed up on the main thread, timed on a worker thread: two pools
  worker_only       built, warmed up and timed on a worker thread; the main thread never runs torch
  worker_released   as ``worker``, after the main thread freed its pool (``release_thread_pool``, the server's fix)
Prints p50/p99 ms of ``predict_action_chunk`` and the process's context switches per call (getrusage,
every thread), and each case's p50 as a ratio to ``main`` in the same run. libgomp stops spin-waiting
once the pools of a process hold more workers than CPUs (vidman/serving/openmp.py), so on a machine
with few CPUs ``worker`` is the slow one. Run it on a quiet machine: other processes on the CPUs change
every row.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import threading
from pathlib import Path

CASES = ("main", "worker", "worker_only", "worker_released")


def _switches() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_nvcsw + r.ru_nivcsw


def run_case(case: str, n: int, warmup: int) -> dict:
    """Time ``n`` calls of one case in this process (which must be fresh)."""
    from serve_latency import make_observations, percentiles, time_calls  # sibling scripts (sys.path[0])

    state: dict = {}

    def build():
        from inference import build_policy

        policy = build_policy("tiny", "cpu")
        policy.input_image_size = 128  # robots send 128 px frames; the policy resizes them
        policy.warmup()
        state["policy"], state["history"] = policy, policy.new_history()
        state["obs"] = make_observations(policy.metadata, warmup + n)

    def timed():
        p, h = state["policy"], state["history"]
        for o in state["obs"][:warmup]:
            p.predict_action_chunk(o, history=h)
        before = _switches()
        state["ms"] = time_calls(lambda o: p.predict_action_chunk(o, history=h), state["obs"][warmup:], 0)
        state["switches"] = (_switches() - before) / n

    def in_thread(fn):
        t = threading.Thread(target=fn)
        t.start()
        t.join()

    if case == "worker_only":
        in_thread(lambda: (build(), timed()))
    else:
        build()
        if case == "worker_released":
            from vidman.serving.openmp import release_thread_pool

            release_thread_pool()
        (timed if case == "main" else lambda: in_thread(timed))()
    import torch

    return {"case": case, **percentiles(state["ms"]), "switches_per_call": state["switches"],
            "torch_threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", "--calls", type=int, default=35, help="timed calls a case")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls first, a case")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)  # one case, in this (child) process
    args = ap.parse_args(argv)
    if args.calls < 1 or args.warmup < 0:
        ap.error(f"--calls must be >= 1 and --warmup >= 0, got {args.calls}, {args.warmup}")
    if args.case:
        print(json.dumps(run_case(args.case, args.calls, args.warmup)))
        return {}
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown cases {bad}; choose from {', '.join(CASES)}")
    rows = []
    for case in cases:
        out = subprocess.run([sys.executable, __file__, "--case", case, "-n", str(args.calls), "--warmup", str(args.warmup)],
                             capture_output=True, text=True, check=False)
        if out.returncode:
            raise SystemExit(f"case {case} failed:\n{out.stderr[-2000:]}")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    base = next((r["p50_ms"] for r in rows if r["case"] == "main"), None)
    load = os.getloadavg()
    print(f"tiny preset, fresh weights, two 128 px cameras; {args.calls} timed calls a case; torch threads "
          f"{rows[0]['torch_threads']}; {os.cpu_count()} CPUs; load average {load[0]:.2f} at the end")
    print(f"{'case':<18}{'p50 ms':>9}{'p99 ms':>9}{'switches/call':>15}{'p50 / main':>12}")
    for r in rows:
        ratio = f"{r['p50_ms'] / base:.2f}x" if base else "-"
        print(f"{r['case']:<18}{r['p50_ms']:>9.1f}{r['p99_ms']:>9.1f}{r['switches_per_call']:>15.0f}{ratio:>12}")
    cmd = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    print(f"reproduce: {cmd}")
    result = {"rows": rows, "calls": args.calls, "cpus": os.cpu_count(), "load_average": load, "command": cmd}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
