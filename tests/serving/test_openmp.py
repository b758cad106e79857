"""Only the server's inference thread keeps OpenMP worker threads (issue 25; vidman/serving/openmp.py).

A second thread's pool makes libgomp stop spin-waiting in every pool once they outnumber the CPUs,
which slowed served inference 1.5x to 3.3x; the timing is benchmarks/serve_latency.py's. These
tests check the behaviour behind it: whose workers are gone, by their OS thread ids.
"""

from __future__ import annotations

import os
import sys
import threading

import pytest
import torch

from tests.helpers.serving_fakes import FakePolicy, make_obs
from vidman.serving import Client, ServerThread
from vidman.serving.openmp import release_thread_pool

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the thread ids in /proc/self/task"),
    pytest.mark.skipif(not torch.backends.openmp.is_available(), reason="torch built without OpenMP"),
]


def tasks() -> set[int]:
    return {int(t) for t in os.listdir("/proc/self/task")}


def parallel_region() -> set[int]:
    """One 2-thread torch parallel region in the calling thread; the OS threads it started (its pool)."""
    before = tasks()
    torch.set_num_threads(2)
    try:
        torch.ones(1 << 20).add_(1)
    finally:
        torch.set_num_threads(1)  # conftest's setting, for the threads started later
    return tasks() - before


def in_new_thread(fn):
    """fn() in a fresh thread (one with no OpenMP pool of its own yet); its result or its exception."""
    out: dict = {}

    def target() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised below
            out["error"] = e

    t = threading.Thread(target=target)
    t.start()
    t.join(30)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_release_thread_pool_frees_the_calling_threads_workers():
    def body():
        workers = parallel_region()
        assert workers, "a 2-thread parallel region started no OpenMP worker thread"
        assert release_thread_pool()
        return workers & tasks()

    assert in_new_thread(body) == set()


def test_server_thread_start_frees_the_callers_workers():
    def body():
        workers = parallel_region()  # as building the policy, or running it in-process, leaves them
        assert workers
        with ServerThread(FakePolicy()) as st, Client(st.uri) as client:
            client.predict_action_chunk(make_obs(1.0))
            return workers & tasks()

    assert in_new_thread(body) == set()


class _TorchTextPolicy(FakePolicy):
    """Encodes a new instruction with a torch parallel region, as a text encoder does."""

    def __init__(self) -> None:
        super().__init__()
        self.encoded: set[str] = set()
        self.text_workers: set[int] = set()

    def knows_instruction(self, instruction: str) -> bool:
        return instruction in self.encoded

    def prepare_instruction(self, instruction: str) -> None:
        self.text_workers |= parallel_region()
        self.encoded.add(instruction)


def test_text_thread_frees_its_workers_after_encoding():
    policy = _TorchTextPolicy()
    with ServerThread(policy) as st, Client(st.uri) as client:
        client.predict_action_chunk(make_obs(1.0, instruction="a new instruction"))
        assert policy.encoded == {"a new instruction"} and policy.text_workers
        assert policy.text_workers & tasks() == set()
