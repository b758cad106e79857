"""openpi-compatible websocket policy server (docs/METHOD.md section 8).

Protocol, as ``openpi_client.WebsocketClientPolicy`` speaks it:

1. ``GET /healthz`` answers 200 ``OK`` without authentication; every other request must carry
   ``Authorization: Api-Key <key>`` when the server has an API key (else HTTP 401).
2. On connect the server sends one binary msgpack frame of metadata (the policy's metadata plus
   ``n_action_steps``, ``observation_spec``, ``max_message_bytes`` and server identification).
3. Each request is a binary msgpack observation (docs/DESIGN.md format; ``prompt`` is accepted for
   ``instruction``; an optional int ``step`` places the frame in the episode); the reply is
   ``{"actions": float32 (H, A), "server_timing": {...}, "episode", "chunks"}``. ``"reset": True`` in a request (alone, or beside an observation) starts a new episode,
   i.e. a fresh ``policy.new_history()`` for this connection; a bare reset is answered
   ``{"reset": True, "episode": n}``. A ``step`` lower than the connection's previous one also
   starts a new episode (the environment was reset without telling the server).
4. A bad request gets a text frame saying exactly what was wrong, then close code 1011; other
   connections are unaffected.

Inference runs in ONE worker thread fed by an asyncio queue: requests from all connections are
queued, and handed over together to ``policy.predict_action_chunk_batch(obs_list, histories)``
when the policy has it, so a client with a slow network never holds the policy. A new instruction
is encoded first, by ``policy.prepare_instruction`` in a second thread, so encoding it does not hold
other connections' inference either.

Only the inference thread keeps OpenMP worker threads: the thread that runs the event loop (and
``ServerThread.start``'s caller) frees its own, and the text thread frees its own after each
instruction, because libgomp stops spin-waiting in every pool once the process has more OpenMP
workers than CPUs, which made inference here 1.5x to 3.3x slower than on the main thread
(vidman/serving/openmp.py).
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import sys
import logging
import signal
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import websockets
from websockets.asyncio.server import Request, Response, ServerConnection
from websockets.asyncio.server import serve as ws_serve

import vidman
from vidman.errors import InvalidInput
from vidman.models.action_queue import check_horizon
from vidman.serving.openmp import release_thread_pool
from vidman.serving.protocol import (
    CONTROL_KEYS,
    ObservationError,
    Packer,
    ProtocolError,
    observation_spec,
    state_outside,
    unpackb,
    validate_observation,
)

logger = logging.getLogger(__name__)

# Close codes (RFC 6455): openpi closes with 1011 after an error frame; 1001 on shutdown.
CLOSE_ERROR = 1011
CLOSE_GOING_AWAY = 1001


@dataclass
class ServerConfig:
    """How the policy server listens and what it accepts."""

    host: str = "127.0.0.1"  # loopback by default: exposing a robot policy must be a choice
    port: int = 8000  # openpi's default port; 0 picks a free one (read PolicyServer.port)
    api_key: str | None = None  # when set, require "Authorization: Api-Key <key>" (openpi's header)
    max_message_bytes: int = 8 * 2**20  # larger requests get an error frame (two 256 px cams ~ 0.4 MB)
    hard_limit_factor: int = 4  # websockets drops frames over factor * max_message_bytes unread (memory)
    max_batch: int = 8  # most queued requests given to predict_action_chunk_batch at once
    drain_timeout_s: float = 30.0  # on shutdown, wait this long for in-flight requests to be answered
    n_action_steps: int | None = None  # advertised receding-horizon k; None: policy metadata or chunk
    insecure: bool = False  # allow a non-loopback bind without an API key (warned about loudly)
    state_range: float = 10.0  # states beyond this multiple of the training statistics are out of range (0: no check)
    out_of_range: str = "warn"  # "warn": the reply carries "warnings"; "error": the request fails

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise InvalidInput(f"ServerConfig.port must be in [0, 65535], got {self.port}")
        if self.max_message_bytes < 1:
            raise InvalidInput(f"ServerConfig.max_message_bytes must be >= 1, got {self.max_message_bytes}")
        if self.hard_limit_factor < 1:
            raise InvalidInput(f"ServerConfig.hard_limit_factor must be >= 1, got {self.hard_limit_factor}")
        if self.max_batch < 1:
            raise InvalidInput(f"ServerConfig.max_batch must be >= 1, got {self.max_batch}")
        if self.drain_timeout_s < 0:
            raise InvalidInput(f"ServerConfig.drain_timeout_s must be >= 0, got {self.drain_timeout_s}")
        if self.api_key is not None and not self.api_key:
            raise InvalidInput("ServerConfig.api_key must be a non-empty string or None, got ''")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise InvalidInput(f"ServerConfig.n_action_steps must be >= 1, got {self.n_action_steps}")
        if not is_loopback(self.host) and self.api_key is None and not self.insecure:
            raise InvalidInput(f"refusing to serve on {self.host!r}, which other machines can reach, without an API key: "
                             "pass --api-key KEY (or set VIDMAN_API_KEY, which keeps the key out of `ps`), or --insecure "
                             "to let anyone on the network drive the robot")
        if not self.state_range >= 0:
            raise InvalidInput(f"ServerConfig.state_range must be >= 0, got {self.state_range}")
        if self.out_of_range not in ("warn", "error"):
            raise InvalidInput(f"ServerConfig.out_of_range must be 'warn' or 'error', got {self.out_of_range!r}")


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the server reachable from this machine only ("" and 0.0.0.0: every interface)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to an outside address
        return False


INSECURE_WARNING = ("WARNING: serving on {host} WITHOUT an API key (--insecure): anyone who can reach this port can "
                    "send observations and receive robot actions. Pass --api-key (or set VIDMAN_API_KEY).")


class RequestError(Exception):
    """A request this server refuses; its message goes to the client verbatim."""


@dataclass
class _Session:
    """Per-connection episode state."""

    history: Any  # policy.new_history() for the current episode
    episode: int = 0  # episodes started on this connection (reset count)
    chunks: int = 0  # chunks answered in the current episode
    prev_total_ms: float | None = None  # previous request's receive-to-reply time (openpi's field)
    last_step: int = -1  # the latest request's ``step`` (a lower one starts a new episode)


@dataclass
class _Job:
    """One queued inference request."""

    obs: dict
    history: Any
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


def load_policy(run_dir: str | Path) -> Any:
    """The policy of RUN_DIR/model (or of RUN_DIR itself if it is the model dir), VidMan or BC:
    ``vidman.models.load_policy``."""
    from vidman.models.policy import load_policy as load  # lazy: serving must not import torch models eagerly

    return load(run_dir)


def _state_range(policy: Any, config: ServerConfig) -> dict | None:
    """The metadata's ``state_range`` from the policy's training statistics (None: no check)."""
    bounds = policy.state_range(config.state_range) if config.state_range > 0 and hasattr(policy, "state_range") else None
    if bounds is None:
        return None
    low, high = (np.asarray(b, np.float64).tolist() for b in bounds)
    return {"low": low, "high": high, "multiple": config.state_range, "out_of_range": config.out_of_range}


def server_metadata(policy_metadata: dict, config: ServerConfig) -> dict:
    """The metadata frame: the policy's metadata plus what a client needs to talk to this server."""
    missing = [k for k in ("action_dim", "chunk", "cameras", "image_size") if k not in policy_metadata]
    if missing:
        raise ValueError(f"policy.metadata lacks {missing} (has {sorted(policy_metadata)})")
    md = dict(policy_metadata)
    md["cameras"] = list(md["cameras"])
    md.setdefault("instruction", "text")
    k = check_horizon(config.n_action_steps or md.get("n_action_steps") or md["chunk"], md["chunk"])
    md.update(
        n_action_steps=k,
        observation_spec=observation_spec(md),
        max_message_bytes=config.max_message_bytes,
        reset="send {'reset': True} (alone or beside an observation) to start a new episode",
        server="vidman",
        server_version=vidman.__version__,
        protocol="openpi-websocket-msgpack-numpy",
    )
    return md


def _dummy_observation(metadata: dict) -> dict:
    """An all-zero observation in the metadata's format (warm-up when the policy has no warmup())."""
    from vidman.serving.protocol import image_shapes

    return {
        "images": {c: np.zeros(s, np.uint8) for c, s in image_shapes(metadata).items()},
        "state": np.zeros(metadata.get("state_dim", 4), np.float32),
        "instruction": "warm up",
    }


class PolicyServer:
    """Serves one policy object; ``run`` is the asyncio entry point (see ``serve``/``ServerThread``)."""

    def __init__(self, policy: Any, config: ServerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.metadata = server_metadata(dict(policy.metadata), self.config)
        if (state_range := _state_range(policy, self.config)) is not None:
            self.metadata["state_range"] = state_range
        self._metadata_frame = Packer().pack(self.metadata)
        self._batch_fn = getattr(policy, "predict_action_chunk_batch", None)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vidman-infer")
        # new instructions are encoded here, beside inference: a long one never holds other connections
        self._prepare = getattr(policy, "prepare_instruction", None)
        self._knows = getattr(policy, "knows_instruction", lambda instruction: False)
        self._text_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vidman-text")
        self._queue: asyncio.Queue[_Job] | None = None
        self._pending = 0  # requests received and not yet answered (shutdown drains these)
        self._warm = False
        self.port: int | None = None
        self.stats = {"requests": 0, "batches": 0, "max_batch_seen": 0, "errors": 0, "connections": 0}

    # ---- inference (worker thread) ----
    def warmup(self) -> None:
        """Pay compile/allocation once, in the inference thread, before accepting connections."""
        if self._warm:
            return

        def run() -> None:
            if callable(getattr(self.policy, "warmup", None)):
                self.policy.warmup()
            else:
                self.policy.predict_action_chunk(_dummy_observation(self.metadata), history=self.policy.new_history())

        t = time.perf_counter()
        self._executor.submit(run).result()
        self._warm = True
        logger.info("policy warmed up in %.1f ms", (time.perf_counter() - t) * 1e3)

    def _check_actions(self, actions: Any) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float32)
        want = (self.metadata["chunk"], self.metadata["action_dim"])
        if actions.shape != want:
            raise RuntimeError(f"policy returned actions of shape {actions.shape}, metadata promises {want}")
        bad = ~np.isfinite(actions)
        if bad.any():  # never sent to a robot
            raise RequestError(f"the policy produced non-finite actions (NaN/inf at {np.argwhere(bad).tolist()[:8]}) "
                               "for this observation; refusing to send them")
        return actions

    def _run_batch(self, jobs: list[_Job]) -> list[tuple[Any, float, float]]:
        """Worker thread: infer every job; per job (actions or exception, start time, infer ms)."""
        start = time.perf_counter()
        if self._batch_fn is not None and len(jobs) > 1:
            try:
                out = self._batch_fn([j.obs for j in jobs], [j.history for j in jobs])
                results: list[Any] = [self._check_actions(a) for a in out]
                if len(results) != len(jobs):
                    raise RuntimeError(f"predict_action_chunk_batch returned {len(results)} chunks for {len(jobs)}")
            except Exception as e:  # noqa: BLE001 - every waiting client is told
                results = [e] * len(jobs)
            ms = (time.perf_counter() - start) * 1e3
            return [(r, start, ms) for r in results]
        done = []
        for j in jobs:
            t = time.perf_counter()
            try:
                r: Any = self._check_actions(self.policy.predict_action_chunk(j.obs, history=j.history))
            except Exception as e:  # noqa: BLE001
                r = e
            done.append((r, t, (time.perf_counter() - t) * 1e3))
        return done

    async def _worker(self) -> None:
        """Event loop side of the worker: take what is queued (up to max_batch), hand it to the thread."""
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await self._queue.get()]
            while len(jobs) < self.config.max_batch and not self._queue.empty():
                jobs.append(self._queue.get_nowait())
            self.stats["batches"] += 1
            self.stats["max_batch_seen"] = max(self.stats["max_batch_seen"], len(jobs))
            results = await loop.run_in_executor(self._executor, self._run_batch, jobs)
            for job, (res, started, ms) in zip(jobs, results):
                if job.future.done():  # the handler went away (cancelled)
                    continue
                if isinstance(res, BaseException):
                    job.future.set_exception(res)
                else:
                    timing = {"infer_ms": ms, "queue_ms": (started - job.enqueued) * 1e3, "batch_size": len(jobs)}
                    job.future.set_result((res, timing))

    def _prepare_instruction(self, instruction: str) -> None:
        """Text thread: encode the instruction, then free this thread's OpenMP workers, which would
        otherwise slow every later inference (vidman/serving/openmp.py)."""
        try:
            self._prepare(instruction)
        finally:
            release_thread_pool()

    async def _new_history(self) -> Any:
        # In the inference thread: the policy is only ever touched from one thread.
        return await asyncio.get_running_loop().run_in_executor(self._executor, self.policy.new_history)

    # ---- connections (event loop) ----
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.config.api_key is not None:
            got = request.headers.get("Authorization")
            want = f"Api-Key {self.config.api_key}"
            if got is None:
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing 'Authorization: Api-Key <key>'\n")
            if not hmac.compare_digest(got.encode(), want.encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "invalid API key\n")
        return None

    async def _answer(self, message: bytes | str, session: _Session) -> dict:
        if isinstance(message, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        if len(message) > self.config.max_message_bytes:
            raise RequestError(
                f"message of {len(message)} bytes exceeds max_message_bytes={self.config.max_message_bytes}"
            )
        try:
            request = unpackb(message)
        except ProtocolError as e:
            raise RequestError(f"ProtocolError: {e}") from None
        if isinstance(request, dict) and isinstance(request.get("reset"), (bool, np.bool_)) and request["reset"]:
            session.history = await self._new_history()
            session.episode += 1
            session.chunks = 0
            session.last_step = -1
            if set(request) <= set(CONTROL_KEYS):
                return {"reset": True, "episode": session.episode}
        try:
            obs = validate_observation(request, self.metadata)
        except ObservationError as e:
            raise RequestError(f"ObservationError: {e}") from None
        if "step" in obs:
            if obs["step"] < session.last_step:  # the environment started over without a reset: so does the history
                session.history = await self._new_history()
                session.episode += 1
                session.chunks = 0
            session.last_step = obs["step"]
        warnings = []
        if "state_range" in self.metadata:
            sr = self.metadata["state_range"]
            warnings = state_outside(obs["state"], sr["low"], sr["high"])
            if warnings and sr["out_of_range"] == "error":
                raise RequestError(f"ObservationError: {'; '.join(warnings)} ({sr['multiple']} x the training "
                                   "statistics; the server was started with out_of_range='error')")
        if self._prepare is not None and "instruction" in obs and not self._knows(obs["instruction"]):
            try:
                await asyncio.get_running_loop().run_in_executor(self._text_executor, self._prepare_instruction, obs["instruction"])
            except (ValueError, KeyError, TypeError) as e:
                raise RequestError(f"{type(e).__name__}: {e.args[0] if isinstance(e, KeyError) and e.args else e}") from None
        assert self._queue is not None
        job = _Job(obs, session.history, asyncio.get_running_loop().create_future())
        await self._queue.put(job)
        try:
            actions, timing = await job.future
        except (ValueError, KeyError) as e:  # the policy refused this observation: say why, without a traceback
            raise RequestError(f"{type(e).__name__}: {e.args[0] if isinstance(e, KeyError) and e.args else e}") from None
        self.stats["requests"] += 1
        session.chunks += 1
        if session.prev_total_ms is not None:
            timing["prev_total_ms"] = session.prev_total_ms
        reply = {"actions": actions, "server_timing": timing, "episode": session.episode, "chunks": session.chunks}
        if warnings:
            reply["warnings"] = warnings
        return reply

    async def _handler(self, conn: ServerConnection) -> None:
        self.stats["connections"] += 1
        logger.info("connection from %s", conn.remote_address)
        packer = Packer()
        try:
            session = _Session(history=await self._new_history())
            await conn.send(self._metadata_frame)
            while True:
                message = await conn.recv()
                received = time.perf_counter()
                self._pending += 1
                try:
                    reply = await self._answer(message, session)
                    await conn.send(packer.pack(reply))
                finally:
                    self._pending -= 1
                session.prev_total_ms = (time.perf_counter() - received) * 1e3
        except websockets.ConnectionClosed:
            return
        except RequestError as e:
            await self._fail(conn, str(e), "invalid request; details in previous frame")
        except Exception:  # noqa: BLE001 - openpi sends the traceback, keeps serving the others
            logger.exception("inference failed for %s", conn.remote_address)
            reason = "Internal server error. Traceback included in previous frame."
            await self._fail(conn, traceback.format_exc(), reason)

    async def _fail(self, conn: ServerConnection, text: str, reason: str) -> None:
        self.stats["errors"] += 1
        logger.warning("closing %s: %s", conn.remote_address, text.strip().splitlines()[-1])
        try:
            await conn.send(text)
            await conn.close(code=CLOSE_ERROR, reason=reason)
        except websockets.ConnectionClosed:
            pass

    async def run(self, stop: asyncio.Event, on_ready: Callable[[int], None] | None = None) -> None:
        """Serve until ``stop`` is set, then: stop accepting, answer in-flight requests, close, return."""
        release_thread_pool()  # this thread does no torch work: only the inference thread keeps OpenMP workers
        self.warmup()
        self._queue = asyncio.Queue()
        worker = asyncio.create_task(self._worker())
        cfg = self.config
        try:
            async with ws_serve(
                self._handler,
                cfg.host,
                cfg.port,
                process_request=self._process_request,
                compression=None,  # arrays do not compress; openpi disables it too
                max_size=cfg.max_message_bytes * cfg.hard_limit_factor,
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                logger.info("vidman policy server on ws://%s:%d", cfg.host, self.port)
                if cfg.api_key is None and not is_loopback(cfg.host):
                    logger.warning(INSECURE_WARNING.format(host=cfg.host))
                    print(INSECURE_WARNING.format(host=cfg.host), file=sys.stderr, flush=True)
                if on_ready is not None:
                    on_ready(self.port)
                await stop.wait()
                server.server.close()  # stop accepting; open connections go on
                deadline = time.monotonic() + cfg.drain_timeout_s
                while self._pending and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                server.close(code=CLOSE_GOING_AWAY, reason="server shutting down")
                await server.wait_closed()
        finally:
            worker.cancel()
            await asyncio.gather(worker, return_exceptions=True)
            self._executor.shutdown(wait=True)
            self._text_executor.shutdown(wait=True)


def _as_policy(run_dir_or_policy: Any) -> Any:
    if isinstance(run_dir_or_policy, (str, Path)):
        return load_policy(run_dir_or_policy)
    return run_dir_or_policy


def serve(run_dir_or_policy: str | Path | Any, config: ServerConfig | None = None,
          on_ready: Callable[[int], None] | None = None) -> None:
    """Load (if given a run dir) and warm the policy, then serve it as ``config`` says (``vidman serve``'s
    flags; default: loopback port 8000) until SIGINT/SIGTERM; returns cleanly.

    Prints ``vidman serving on ws://HOST:PORT`` (flushed) once listening, so a parent process that
    passed ``port=0`` can read the port.
    """
    config = config or ServerConfig()
    host = config.host
    server = PolicyServer(_as_policy(run_dir_or_policy), config)
    server.warmup()

    def ready(p: int) -> None:
        print(f"vidman serving on ws://{host}:{p}", flush=True)
        if on_ready is not None:
            on_ready(p)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
        await server.run(stop, ready)

    asyncio.run(main())
    logger.info("server stopped: %s", server.stats)


class ServerThread:
    """A policy server on its own event loop in a background thread (tests, in-process evaluation).

    with ServerThread(policy) as st:   # port 0: a free port
        client = Client(st.uri)
    """

    def __init__(self, policy: Any, **config: Any) -> None:
        config.setdefault("port", 0)
        self.server = PolicyServer(policy, ServerConfig(**config))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="vidman-server", daemon=True)

    @property
    def port(self) -> int:
        assert self.server.port is not None, "ServerThread not started"
        return self.server.port

    @property
    def uri(self) -> str:
        return f"ws://{self.server.config.host}:{self.port}"

    def _main(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await self.server.run(self._stop, lambda _: self._ready.set())

        try:
            asyncio.run(main())
        except BaseException as e:  # noqa: BLE001 - surfaced by start()
            self._error = e
            self._ready.set()

    def start(self, timeout: float = 60.0) -> "ServerThread":
        """Warm the policy, bind, and return once the server accepts connections.

        Frees the calling thread's OpenMP worker threads (it built the policy, or ran it in-process):
        while they exist, inference in the server's thread is up to 3x slower. Torch work the caller
        does while serving starts new ones, and slows both down again (vidman/serving/openmp.py)."""
        release_thread_pool()
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"policy server did not start within {timeout} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start: {self._error!r}") from self._error
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Graceful shutdown (as on SIGTERM) and join the thread."""
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"policy server thread did not stop within {timeout} s")

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

