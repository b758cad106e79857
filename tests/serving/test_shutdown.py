"""`serve()` in a subprocess: SIGTERM/SIGINT finish the in-flight request, exit 0 and free the port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
pytest.importorskip("openpi_client")  # test-only, installed by scripts/setup.sh (not in scripts/setup_env.sh's environments)
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from tests.helpers.serving_fakes import expected_chunk, make_obs

pytestmark = pytest.mark.timeout(60)

SCRIPT = """
import sys
sys.path.insert(0, {root!r})
from tests.helpers.serving_fakes import FakePolicy
from vidman.serving import ServerConfig, serve
serve(FakePolicy(delay_s=0.5), ServerConfig(port=0))
print("serve returned", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_shutdown_is_clean(tmp_path: Path, sig):
    script = tmp_path / "srv.py"
    script.write_text(SCRIPT.format(root=str(Path(__file__).resolve().parents[2])))  # tests.helpers importable
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = proc.stdout.readline()
        assert line.startswith("vidman serving on ws://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        port = int(line.rsplit(":", 1)[1])
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        obs = make_obs(2.0)
        result: dict = {}
        t = threading.Thread(target=lambda: result.update(out=client.infer(obs)))
        t.start()
        time.sleep(0.15)  # the request is inside the 0.5 s inference now
        proc.send_signal(sig)
        t.join(15)
        np.testing.assert_allclose(result["out"]["actions"], expected_chunk(obs, 0))  # in-flight answered
        out, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "serve returned" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with pytest.raises(ConnectionRefusedError):  # nothing listens any more
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    with socket.socket() as s:  # and a restarted server can bind the port (closed sockets sit in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
