"""The receding-horizon action queue every policy front end runs over a chunk predictor.

A chunk of h actions is predicted, its first ``n_action_steps`` are executed, then the next chunk
is predicted (ACT, Diffusion Policy and LeRobot's ``select_action`` do the same). With
``temporal_ensemble`` > 0 a chunk is predicted at every step instead and the actions that every
still-running chunk proposes for this step are averaged with exponential weights, oldest first
(ACT's temporal ensembling). numpy only, so the websocket client uses it without torch.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from vidman.errors import InvalidInput


def check_horizon(n_action_steps: int, chunk: int) -> int:
    """``n_action_steps`` if it is a receding horizon of an h = ``chunk`` chunk (1 <= k <= h)."""
    if not 1 <= n_action_steps <= chunk:
        raise InvalidInput(f"n_action_steps must be in [1, chunk={chunk}], got {n_action_steps}")
    return int(n_action_steps)


class ActionQueue:
    """``next(predict, observe)`` -> the action (A,) for environment step ``t``, then ``t += 1``.

    ``predict(t)`` returns the (h, A) chunk for step t; ``observe(t)``, called on the steps that do
    not predict, lets a policy record the frame it would otherwise not see."""

    def __init__(self, n_action_steps: int, temporal_ensemble: float = 0.0, chunk: int | None = None) -> None:
        """chunk: the predicted chunk's length h, when known: n_action_steps must then be <= h too."""
        self.check(n_action_steps, temporal_ensemble, chunk)
        self.n_action_steps, self.temporal_ensemble = n_action_steps, temporal_ensemble
        self.reset()

    @staticmethod
    def check(n_action_steps: int, temporal_ensemble: float = 0.0, chunk: int | None = None) -> None:
        """Raise InvalidInput unless these are settings a queue can run (``__init__``'s arguments)."""
        if chunk is not None:
            check_horizon(n_action_steps, chunk)
        elif n_action_steps < 1:
            raise InvalidInput(f"ActionQueue.n_action_steps must be >= 1, got {n_action_steps}")
        if not temporal_ensemble >= 0:
            raise InvalidInput(f"ActionQueue.temporal_ensemble must be >= 0, got {temporal_ensemble}")

    def reset(self) -> None:
        self.actions: deque[np.ndarray] = deque()
        self.ensemble: list[tuple[int, np.ndarray]] = []  # (step predicted at, chunk) of the chunks still running
        self.t = 0  # environment steps taken in this episode

    def next(self, predict: Callable[[int], np.ndarray], observe: Callable[[int], None] | None = None) -> np.ndarray:
        t = self.t
        if self.temporal_ensemble > 0:
            chunk = predict(t)
            self.ensemble = [(t0, c) for t0, c in self.ensemble if t - t0 < len(c)] + [(t, chunk)]
            acts = np.stack([c[t - t0] for t0, c in self.ensemble])  # (chunks, A), oldest first
            wts = np.exp(-self.temporal_ensemble * np.arange(len(acts)))
            self.t += 1
            return (acts * wts[:, None]).sum(0) / wts.sum()
        if not self.actions:
            self.actions.extend(predict(t)[: self.n_action_steps])
        elif observe is not None:
            observe(t)
        self.t += 1
        return self.actions.popleft()
