"""A policy that runs on a vidman (or any openpi-protocol) server, behind the in-process interface.

``Client`` implements docs/DESIGN.md's policy interface over the network, so the closed-loop
evaluator can drive a remote policy exactly like a local one. The server keeps the episode's
history (one per connection); ``reset()`` / a new ``new_history()`` token starts a new one there.
Worker processes build clients from a picklable zero-arg factory:
``functools.partial(make_client, uri, api_key)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from vidman.errors import UserError
from vidman.models.action_queue import ActionQueue
from vidman.serving.protocol import Packer, unpackb


class ServerError(UserError, RuntimeError):
    """The server refused a request (its text frame is the message) or went away (a user error to the CLI:
    a wrong address or API key, a server that is down)."""


class RemoteHistory:
    """Token for a server-side episode history: passing a new one to ``predict_action_chunk`` resets."""


class Client:
    """Policy interface (reset, select_action, new_history, predict_action_chunk, metadata) over websocket."""

    def __init__(
        self,
        uri: str,
        api_key: str | None = None,
        n_action_steps: int | None = None,
        open_timeout: float = 30.0,
    ) -> None:
        """uri: ``ws://host:port``. n_action_steps: actions of each chunk executed before replanning
        (receding horizon); default the server's advertised ``n_action_steps``."""
        self.uri = uri
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._ws: ClientConnection = connect(
                uri, additional_headers=headers, compression=None, max_size=None, open_timeout=open_timeout
            )
        except websockets.InvalidStatus as e:
            raise ServerError(f"{uri} refused the connection: HTTP {e.response.status_code} "
                              f"{e.response.body.decode(errors='replace').strip()}") from None
        self._packer = Packer()
        self._metadata: dict = self._recv()
        chunk = int(self._metadata["chunk"])
        k = n_action_steps if n_action_steps is not None else int(self._metadata.get("n_action_steps", chunk))
        self._queue = ActionQueue(k, chunk=chunk)  # the in-process policies' receding horizon (the server keeps the frames)
        self.n_action_steps = k
        self._history: RemoteHistory | None = None  # token of the server-side episode in use
        self.last_timing: dict = {}
        self.last_warnings: list[str] = []  # the server's notes on the last observation (e.g. state out of range)

    @property
    def metadata(self) -> dict:
        return self._metadata

    def _recv(self) -> Any:
        try:
            frame = self._ws.recv()
        except websockets.ConnectionClosed as e:
            raise ServerError(f"{self.uri} closed the connection: {e}") from None
        if isinstance(frame, str):
            raise ServerError(f"server at {self.uri} refused the request:\n{frame}")
        return unpackb(frame)

    def _call(self, request: dict) -> dict:
        try:
            self._ws.send(self._packer.pack(request))
        except websockets.ConnectionClosed as e:
            raise ServerError(f"{self.uri} closed the connection: {e}") from None
        return self._recv()

    def new_history(self) -> RemoteHistory:
        """A token for a fresh episode; the history itself lives on the server."""
        return RemoteHistory()

    def reset(self) -> None:
        """New episode: clear the action queue and ask the server for a fresh history."""
        self._queue.reset()
        self._history = None
        reply = self._call({"reset": True})
        if reply.get("reset") is not True:
            raise ServerError(f"server did not acknowledge reset: {reply!r}")

    def predict_action_chunk(self, obs: dict, history: RemoteHistory | None = None) -> np.ndarray:
        """(H, A) float32 un-normalised actions for ``obs``; a new ``history`` token starts an episode."""
        request = dict(obs)
        if "images" in obs:
            request["images"] = dict(obs["images"])  # a plain map on the wire, also of an env's lazy frames (sim.metaworld.Frames)
        if history is not None and history is not self._history:
            request["reset"] = True
            self._history = history
        reply = self._call(request)
        self.last_timing = reply.get("server_timing", {})
        self.last_warnings = reply.get("warnings", [])
        actions = np.asarray(reply["actions"], dtype=np.float32)
        if not np.isfinite(actions).all():  # a server that does not check: never pass these on to a robot
            raise ServerError(f"{self.uri} sent non-finite actions (NaN/inf at {np.argwhere(~np.isfinite(actions)).tolist()[:8]})")
        return actions

    def select_action(self, obs: dict) -> np.ndarray:
        """(A,) next action: the first n_action_steps of each chunk are executed before replanning.

        Like the in-process policy, each request carries the episode's environment ``step`` so the
        server-side history places the frame correctly even though frames in between are not sent.
        """
        return self._queue.next(lambda t: self.predict_action_chunk({**obs, "step": t}))

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def make_client(uri: str, api_key: str | None = None, n_action_steps: int | None = None) -> Client:
    """Picklable factory for worker processes: ``functools.partial(make_client, uri, api_key)``."""
    return Client(uri, api_key=api_key, n_action_steps=n_action_steps)
