"""A tiny deterministic stand-in for VidManPolicy (docs/DESIGN.md policy interface).

Its chunk depends on the observation (state, image content, instruction) and on how many chunks
the given history has already produced, so any cross-talk between connections, or a history
shared/reset at the wrong time, changes the numbers a test compares.
"""

from __future__ import annotations

import threading
import time

import numpy as np

CAMERAS = ("corner", "gripperPOV")


class FakeHistory:
    def __init__(self) -> None:
        self.steps = 0  # chunks predicted in this episode


def expected_chunk(obs: dict, step: int, chunk: int = 5, action_dim: int = 4) -> np.ndarray:
    """The chunk FakePolicy returns for ``obs`` as the ``step``-th prediction of an episode."""
    base = np.resize(obs["state"].astype(np.float64), action_dim)
    base = base + obs["images"]["corner"].mean() / 255.0 + 0.001 * len(obs["instruction"])
    out = base[None, :] + 0.01 * np.arange(chunk)[:, None] + 100.0 * step  # (H, A)
    return out.astype(np.float32)


def make_obs(seed: float, size: int = 32, state_dim: int = 4, instruction: str = "pick the cube") -> dict:
    img = np.full((size, size, 3), int(seed * 7) % 256, np.uint8)
    return {
        "images": {"corner": img, "gripperPOV": img[::-1].copy()},
        "state": np.arange(state_dim, dtype=np.float32) + np.float32(seed),
        "instruction": instruction,
    }


class FakePolicy:
    def __init__(self, chunk: int = 5, action_dim: int = 4, image_size: int = 32, state_dim: int = 4,
                 delay_s: float = 0.0, fail_on: str | None = None) -> None:
        self.metadata = {
            "action_dim": action_dim, "chunk": chunk, "cameras": list(CAMERAS), "image_size": image_size,
            "fps": 80, "instruction": "text", "state_dim": state_dim, "n_action_steps": chunk,
        }
        self.delay_s = delay_s
        self.fail_on = fail_on  # instruction that makes predict raise (policy-crash test)
        self.warmups = 0
        self.calls = 0
        self.seen_steps: list = []  # obs["step"] of each request (None when not sent)
        self.threads: set[int] = set()
        self._busy = threading.Lock()
        self.overlapped = False  # set if two inferences ever ran at the same time

    def warmup(self) -> None:
        self.threads.add(threading.get_ident())
        self.warmups += 1

    def new_history(self) -> FakeHistory:
        return FakeHistory()

    def predict_action_chunk(self, obs: dict, history: FakeHistory | None = None) -> np.ndarray:
        if not self._busy.acquire(blocking=False):
            self.overlapped = True
            self._busy.acquire()
        try:
            self.threads.add(threading.get_ident())
            self.calls += 1
            self.seen_steps.append(obs.get("step"))
            if self.fail_on is not None and obs["instruction"] == self.fail_on:
                raise RuntimeError("fake policy exploded")
            step = 0
            if history is not None:
                step = history.steps
                history.steps += 1
            if self.delay_s:
                time.sleep(self.delay_s)
            return expected_chunk(obs, step, self.metadata["chunk"], self.metadata["action_dim"])
        finally:
            self._busy.release()


class FakeBatchPolicy(FakePolicy):
    """Also offers the optional batched entry point; records the batch sizes it was given."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.batch_sizes: list[int] = []

    def predict_action_chunk_batch(self, obs_list: list[dict], histories: list) -> np.ndarray:
        self.batch_sizes.append(len(obs_list))
        delay, self.delay_s = self.delay_s, 0.0
        try:
            out = np.stack([self.predict_action_chunk(o, history=h) for o, h in zip(obs_list, histories)])
        finally:
            self.delay_s = delay
        time.sleep(delay)
        return out  # (B, H, A)
