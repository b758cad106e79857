"""The websocket server against the real openpi-client package and vidman's own Client (loopback)."""

from __future__ import annotations

import functools
import http.client
import pickle
import threading
import time

import numpy as np
import pytest
import websockets
pytest.importorskip("openpi_client")  # test-only, installed by scripts/setup.sh (not in scripts/setup_env.sh's environments)
from openpi_client import msgpack_numpy as openpi_msgpack
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from tests.helpers.serving_fakes import FakeBatchPolicy, FakePolicy, expected_chunk, make_obs
from vidman.serving import Client, ServerConfig, ServerError, ServerThread, load_policy, make_client

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def policy():
    return FakePolicy()


@pytest.fixture
def server(policy):
    with ServerThread(policy, max_message_bytes=64 * 1024) as st:
        yield st


def openpi(st: ServerThread, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(host="127.0.0.1", port=st.port, **kw)


def test_metadata_and_inference_with_openpi_client(server, policy):
    assert policy.warmups == 1 and policy.calls == 0  # warmed before accepting, no dummy inference
    c = openpi(server)
    md = c.get_server_metadata()
    for k, v in policy.metadata.items():
        assert md[k] == v, k
    assert md["n_action_steps"] == 5 and md["server"] == "vidman"
    assert md["observation_spec"]["images"]["corner"] == {"shape": [32, 32, 3], "dtype": "uint8"}
    for step in range(3):
        obs = make_obs(1.5)
        out = c.infer(obs)
        assert out["actions"].dtype == np.float32 and out["actions"].shape == (5, 4)
        np.testing.assert_allclose(out["actions"], expected_chunk(obs, step), rtol=1e-6)
        assert out["chunks"] == step + 1
        assert {"infer_ms", "queue_ms", "batch_size"} <= set(out["server_timing"])
    assert "prev_total_ms" in out["server_timing"]
    assert len(policy.threads) == 1  # warmup and every inference ran in the one worker thread


def _raw_send(st: ServerThread, frame) -> tuple[str, int]:
    """Send one frame on a raw connection; return the server's text reply and the close code."""
    with connect(st.uri, max_size=None) as ws:
        openpi_msgpack.unpackb(ws.recv())  # metadata
        ws.send(frame)
        text = ws.recv(timeout=10)
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=10)
    return text, closed.value.rcvd.code


def _obs_frame(change) -> bytes:
    obs = make_obs(1.0)
    change(obs)
    return openpi_msgpack.packb(obs)


BAD_FRAMES = {
    "malformed msgpack": (b"\x93\x01", "malformed msgpack"),
    "text frame": ("hello", "expected a binary msgpack frame, got a text frame"),
    "not a map": (openpi_msgpack.packb([1, 2, 3]), "observation must be a map"),
    "missing key": (_obs_frame(lambda o: o.pop("state")), "missing key 'state'"),
    "wrong image shape": (_obs_frame(lambda o: o["images"].update(corner=np.zeros((8, 8, 3), np.uint8))),
                          "images['corner']: expected shape (32, 32, 3) (H, W, 3), got (8, 8, 3)"),
    "wrong image dtype": (_obs_frame(lambda o: o["images"].update(corner=np.zeros((32, 32, 3), np.int64))),
                          "images['corner']: expected dtype uint8, got int64"),
    "wrong state length": (_obs_frame(lambda o: o.update(state=np.zeros(3, np.float32))), "expected length 4, got 3"),
    "nan in state": (_obs_frame(lambda o: o["state"].__setitem__(0, np.nan)), "non-finite values"),
    "instruction type": (_obs_frame(lambda o: o.update(instruction=["pick"])), "instruction: expected str, got list"),
    "oversized": (openpi_msgpack.packb({"pad": np.zeros(100_000, np.uint8)}),
                  "exceeds max_message_bytes=65536"),
}


class _RangedPolicy(FakePolicy):
    """A fake with training statistics (states within 10 x are [-10, 10]) that answers NaN to "nan"."""

    def state_range(self, multiple):
        return -np.full(4, multiple), np.full(4, multiple)

    def predict_action_chunk(self, obs, history=None):
        out = super().predict_action_chunk(obs, history)
        return out * np.nan if obs["instruction"] == "nan" else out


def test_non_finite_actions_never_leave_the_server():
    with ServerThread(_RangedPolicy()) as st:
        text, code = _raw_send(st, _obs_frame(lambda o: o.update(instruction="nan")))
        assert "the policy produced non-finite actions" in text and code == 1011
        assert np.isfinite(openpi(st).infer(make_obs(1.0))["actions"]).all()


@pytest.mark.parametrize("mode", ["warn", "error"])
def test_a_state_outside_the_training_range_is_a_warning_or_an_error(mode):
    with ServerThread(_RangedPolicy(), out_of_range=mode) as st:
        c = openpi(st)
        assert c.get_server_metadata()["state_range"] == {"low": [-10.0] * 4, "high": [10.0] * 4, "multiple": 10.0,
                                                          "out_of_range": mode}
        assert "warnings" not in c.infer(make_obs(1.0))
        far = _obs_frame(lambda o: o["state"].__setitem__(1, np.float32(3e38)))
        if mode == "warn":
            with connect(st.uri, max_size=None) as ws:
                ws.recv()
                ws.send(far)
                reply = openpi_msgpack.unpackb(ws.recv(timeout=10))
            assert reply["warnings"] == ["state[1]=3e+38 is outside the training range [-10, 10]"]
        else:
            text, code = _raw_send(st, far)
            assert "state[1]=3e+38 is outside the training range [-10, 10]" in text and code == 1011


def test_extreme_states_never_give_nan_actions_from_a_real_policy():
    """float32 3e38 (finite, but it overflows in normalisation) and float64 1e300 (inf as float32)."""
    from tests.helpers.tiny import random_obs, tiny_policy

    pol = tiny_policy()
    pol.normalizer.stats["observation.state"]["std"][:] = 1e-3
    with ServerThread(pol, max_message_bytes=2**20) as st:
        for state, needle in ((np.array([3e38, 0, 0, 0], np.float32), "state after normalisation: non-finite"),
                              (np.array([1e300, 0, 0, 0]), "non-finite values (NaN/inf) at indices [0] as float32")):
            obs = {**random_obs(), "state": state}
            text, code = _raw_send(st, openpi_msgpack.packb(obs))
            assert needle in text and code == 1011, text
        assert np.isfinite(openpi(st).infer(random_obs())["actions"]).all()


@pytest.mark.parametrize("name", list(BAD_FRAMES))
def test_bad_request_gets_error_frame_and_server_keeps_serving(server, name):
    frame, needle = BAD_FRAMES[name]
    other = openpi(server)  # a client connected before the bad one keeps working too
    text, code = _raw_send(server, frame)
    assert needle in text, text
    assert code == 1011
    obs = make_obs(3.0)
    np.testing.assert_allclose(openpi(server).infer(obs)["actions"], expected_chunk(obs, 0))
    np.testing.assert_allclose(other.infer(obs)["actions"], expected_chunk(obs, 0))


def test_openpi_client_sees_error_text(server):
    c = openpi(server)
    bad = make_obs(1.0)
    bad["instruction"] = 7
    with pytest.raises(RuntimeError, match="instruction: expected str, got int"):
        c.infer(bad)


def test_over_hard_limit_is_dropped_by_websockets(server):
    frame = openpi_msgpack.packb({"pad": np.zeros(64 * 1024 * 4 + 10, np.uint8)})
    with connect(server.uri, max_size=None) as ws:
        ws.recv()
        ws.send(frame)
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=10)
    assert closed.value.rcvd.code == 1009  # message too big
    assert openpi(server).infer(make_obs(0.0))["actions"].shape == (5, 4)


def test_policy_exception_sends_traceback(policy):
    policy.fail_on = "explode"
    with ServerThread(policy) as st:
        with pytest.raises(RuntimeError, match="fake policy exploded"):
            openpi(st).infer(make_obs(1.0, instruction="explode"))
        assert openpi(st).infer(make_obs(1.0))["actions"].shape == (5, 4)


def _get(port: int, path: str, headers: dict | None = None) -> tuple[int, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path, headers=headers or {})
    r = conn.getresponse()
    return r.status, r.read().decode()


def test_api_key_and_healthz(policy):
    with ServerThread(policy, api_key="s3cret") as st:
        assert _get(st.port, "/healthz") == (200, "OK\n")  # health needs no key
        status, body = _get(st.port, "/", {"Upgrade": "websocket"})
        assert status == 401
        obs = make_obs(2.0)
        np.testing.assert_allclose(openpi(st, api_key="s3cret").infer(obs)["actions"], expected_chunk(obs, 0))
        for key in (None, "wrong"):
            with pytest.raises(websockets.InvalidStatus) as e:
                openpi(st, api_key=key)
            assert e.value.response.status_code == 401
        with pytest.raises(ServerError, match="HTTP 401 invalid API key"):
            Client(st.uri, api_key="wrong")
        assert Client(st.uri, api_key="s3cret").predict_action_chunk(obs).shape == (5, 4)


def test_healthz_without_key(server):
    assert _get(server.port, "/healthz") == (200, "OK\n")


@pytest.mark.parametrize("policy_cls", [FakePolicy, FakeBatchPolicy])
def test_twenty_concurrent_clients_get_their_own_chunks(policy_cls):
    policy = policy_cls(delay_s=0.002)
    n_clients, n_requests = 20, 4
    errors: list[BaseException] = []
    with ServerThread(policy) as st:
        clients = [openpi(st) for _ in range(n_clients)]
        barrier = threading.Barrier(n_clients)

        def run(i: int) -> None:
            try:
                barrier.wait(timeout=20)
                for step in range(n_requests):
                    obs = make_obs(i + 0.25 * step, instruction="task " * (i % 3 + 1))
                    got = clients[i].infer(obs)["actions"]
                    np.testing.assert_allclose(got, expected_chunk(obs, step), rtol=1e-6)
            except BaseException as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        stats = st.server.stats
    assert not errors, errors[:3]
    assert not policy.overlapped  # one inference at a time
    assert stats["requests"] == n_clients * n_requests
    if policy_cls is FakeBatchPolicy:
        assert max(policy.batch_sizes) > 1  # requests from different clients were batched
        assert stats["max_batch_seen"] <= ServerConfig.max_batch


def test_reset_starts_new_episode(server):
    obs = make_obs(4.0)
    c = openpi(server)
    c.infer(obs)
    assert c.infer(obs)["chunks"] == 2
    out = c.infer({**obs, "reset": True})  # openpi-style: reset beside the observation
    np.testing.assert_allclose(out["actions"], expected_chunk(obs, 0))
    assert out["episode"] == 1 and out["chunks"] == 1

    client = Client(server.uri)
    np.testing.assert_allclose(client.predict_action_chunk(obs), expected_chunk(obs, 0))
    np.testing.assert_allclose(client.predict_action_chunk(obs), expected_chunk(obs, 1))
    client.reset()
    np.testing.assert_allclose(client.predict_action_chunk(obs), expected_chunk(obs, 0))
    h = client.new_history()
    np.testing.assert_allclose(client.predict_action_chunk(obs, history=h), expected_chunk(obs, 0))
    np.testing.assert_allclose(client.predict_action_chunk(obs, history=h), expected_chunk(obs, 1))
    np.testing.assert_allclose(client.predict_action_chunk(obs, history=client.new_history()),
                               expected_chunk(obs, 0))


def test_client_select_action_receding_horizon(server, policy):
    client = make_client(server.uri, n_action_steps=2)
    assert client.metadata["chunk"] == 5 and Client(server.uri).n_action_steps == 5
    obs = make_obs(5.0)
    calls0 = policy.calls
    got = [client.select_action(obs) for _ in range(5)]
    assert policy.calls - calls0 == 3  # chunks requested at steps 0, 2, 4
    assert policy.seen_steps[-3:] == [0, 2, 4]  # the environment step travels with each request
    want = [expected_chunk(obs, 0)[0], expected_chunk(obs, 0)[1], expected_chunk(obs, 1)[0],
            expected_chunk(obs, 1)[1], expected_chunk(obs, 2)[0]]
    np.testing.assert_allclose(np.stack(got), np.stack(want))
    client.reset()
    np.testing.assert_allclose(client.select_action(obs), expected_chunk(obs, 0)[0])
    assert policy.seen_steps[-1] == 0
    with pytest.raises(ValueError, match="n_action_steps must be in"):
        Client(server.uri, n_action_steps=9)


def test_client_factory_is_picklable(server):
    factory = pickle.loads(pickle.dumps(functools.partial(make_client, server.uri, None)))
    with factory() as client:
        obs = make_obs(6.0)
        np.testing.assert_allclose(client.predict_action_chunk(obs), expected_chunk(obs, 0))


def test_client_reports_bad_observation(server):
    client = Client(server.uri)
    with pytest.raises(ServerError, match=r"state: expected length 4, got 2"):
        client.predict_action_chunk({**make_obs(1.0), "state": np.zeros(2, np.float32)})


def test_server_thread_stop_answers_in_flight_request():
    policy = FakePolicy(delay_s=0.4)
    st = ServerThread(policy).start()
    c = openpi(st)
    result = {}
    t = threading.Thread(target=lambda: result.update(out=c.infer(make_obs(1.0))))
    t.start()
    while policy.calls == 0:  # request is being inferred
        threading.Event().wait(0.01)
    st.stop()
    t.join(10)
    assert result["out"]["actions"].shape == (5, 4)
    with pytest.raises(OSError):
        openpi(st)


def test_config_and_loading_errors(tmp_path):
    with pytest.raises(ValueError, match="max_batch must be >= 1, got 0"):
        ServerConfig(max_batch=0)
    with pytest.raises(ValueError, match="port must be in"):
        ServerConfig(port=70000)
    with pytest.raises(FileNotFoundError, match="no model directory"):
        load_policy(tmp_path / "nope")
    p = FakePolicy()
    del p.metadata["chunk"]
    with pytest.raises(ValueError, match=r"policy.metadata lacks \['chunk'\]"):
        ServerThread(p)


def test_client_refuses_non_finite_actions_from_a_server_that_sends_them(monkeypatch):
    from vidman.serving.server import PolicyServer

    monkeypatch.setattr(PolicyServer, "_check_actions", lambda self, a: np.asarray(a, np.float32))  # an unchecked server
    with ServerThread(_RangedPolicy()) as st:
        with pytest.raises(ServerError, match="sent non-finite actions"):
            Client(st.uri).predict_action_chunk({**make_obs(1.0), "instruction": "nan"})


def test_a_non_loopback_bind_needs_an_api_key_or_insecure(capsys):
    for host in ("0.0.0.0", "", "192.168.1.20", "robot.example.org", "::"):
        with pytest.raises(ValueError, match="without an API key: pass --api-key KEY .*VIDMAN_API_KEY.*--insecure"):
            ServerConfig(host=host)
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        ServerConfig(host=host)
    ServerConfig(host="0.0.0.0", api_key="k")
    with ServerThread(FakePolicy(), host="0.0.0.0", insecure=True) as st:
        assert Client(f"ws://127.0.0.1:{st.port}").predict_action_chunk(make_obs(1.0)).shape == (5, 4)
    assert "WARNING: serving on 0.0.0.0 WITHOUT an API key" in capsys.readouterr().err


def test_cli_reads_the_api_key_from_the_environment(monkeypatch, capsys):
    from vidman.cli import _api_key, build_parser

    monkeypatch.setenv("VIDMAN_API_KEY", "from-env")
    ap = build_parser()
    assert _api_key(ap.parse_args(["serve", "run"])) == "from-env"
    assert _api_key(ap.parse_args(["eval", "metaworld", "--server", "ws://h:1"])) == "from-env"
    assert _api_key(ap.parse_args(["serve", "run", "--api-key", "flag"])) == "flag"  # the flag wins
    assert ap.parse_args(["serve", "run", "--host", "0.0.0.0", "--insecure"]).insecure
    for cmd in (["serve"], ["eval", "metaworld"]):  # read when the command runs: --help does not show it
        with pytest.raises(SystemExit):
            ap.parse_args([*cmd, "--help"])
        out = capsys.readouterr().out
        assert "VIDMAN_API_KEY" in out and "from-env" not in out


def test_a_step_going_backwards_starts_a_new_episode(server):
    c = openpi(server)
    obs = make_obs(4.0)
    assert c.infer({**obs, "step": 10})["chunks"] == 1
    assert c.infer({**obs, "step": 13})["chunks"] == 2
    out = c.infer({**obs, "step": 0})
    np.testing.assert_allclose(out["actions"], expected_chunk(obs, 0))  # a fresh history
    assert out["episode"] == 1 and out["chunks"] == 1
    assert c.infer({**obs, "step": 0})["episode"] == 1  # the same step again is not a new episode


class _SlowTextPolicy(FakePolicy):
    """Encodes a new instruction slowly (as a long one once did), inside inference unless prepared ahead."""

    def __init__(self):
        super().__init__()
        self.encoded: set[str] = set()

    def prepare_instruction(self, instruction):
        if instruction not in self.encoded:
            time.sleep(1.5 if instruction == "slow" else 0.0)
            self.encoded.add(instruction)

    def knows_instruction(self, instruction):
        return instruction in self.encoded

    def predict_action_chunk(self, obs, history=None):
        self.prepare_instruction(obs["instruction"])  # a cache hit when the server prepared it
        return super().predict_action_chunk(obs, history)


def test_encoding_a_new_instruction_does_not_hold_other_connections():
    with ServerThread(_SlowTextPolicy()) as st:
        fast = openpi(st)
        fast.infer(make_obs(1.0))  # its instruction is encoded
        slow = threading.Thread(target=lambda: openpi(st).infer(make_obs(1.0, instruction="slow")))
        slow.start()
        time.sleep(0.3)  # the slow instruction is being encoded now
        t = time.perf_counter()
        fast.infer(make_obs(2.0))
        waited = time.perf_counter() - t
        slow.join()
    assert waited < 0.8, waited
