"""vidman's LeRobot plugin under lerobot-policy-server and lerobot-rollout (lerobot 0.7; run by
scripts/test_env.sh lerobot; skipped where lerobot or the plugin is not installed).

- The server's deployment path, in process: ``load_deployment`` of a real ``ServerConfig`` on an
  exported tiny policy (from_pretrained, the saved processors, warmup, ``PolicyRunner``), then chunk
  requests through the runner: the first ``n_action_steps`` actions of vidman's own
  ``predict_action_chunk`` on the same observations, step after step (the runner returns the
  execution slice of each chunk; the policy keeps its frame history per session).
- ``lerobot-policy-server`` as a process, over zenoh (the ``lerobot[remote]`` extra; skipped without
  it), with LeRobot's ``RemoteClient``: the same actions; then ``lerobot-rollout
  --inference.type=remote`` against it, on LeRobot's simulated robot (``--robot.type=sim``, its
  Meta-World environment).
- ``lerobot-rollout --policy.path=DIR`` with local (sync) inference on the simulated robot.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from uuid import uuid4

import numpy as np
import pytest

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_vidman")
pytest.importorskip("lerobot.remote_inference")  # lerobot >= 0.7 (0.6 has no policy server of this kind)

from tests.helpers.tiny import random_obs, tiny_bc_policy, tiny_policy  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.lerobot]
BIN = Path(sys.executable).parent  # this environment's lerobot-policy-server, lerobot-rollout
ATOL = 1e-5  # float32: LeRobot un-normalises with x * std + mean, vidman with x * (std + 1e-8) + mean
SEM = "vidman-test"  # the deployment's explicit semantic convention (any string both sides agree on)
MW_TASK = "push-v3"


def _env() -> dict:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _run(cmd: list[str], cwd: Path, timeout: int = 900) -> str:
    r = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd[0]} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return r.stdout + r.stderr


def _features(policy, size: int, state: bool = True) -> list:
    from lerobot.inference import FeatureSpec

    out = [FeatureSpec(f"observation.images.{c}", (size, size, 3), "uint8", "rgb", semantics=SEM) for c in policy.cameras]
    if state:
        out.append(FeatureSpec("observation.state", (4,), "float32", semantics=SEM))
    return out


def _snapshot(obs: dict, cameras, t: float):
    from lerobot.inference import ObservationSnapshot

    features = {f"observation.images.{c}": obs["images"][c] for c in cameras} | {"observation.state": obs["state"]}
    return ObservationSnapshot(features, t, obs["instruction"], observation_id=f"obs-{t:g}")


@pytest.mark.parametrize("kind,n_action_steps,size", [("vidman", None, 32), ("vidman", 2, 48), ("bc", None, 32)])
def test_deployment_runner_gives_vidmans_actions(tmp_path, kind, n_action_steps, size):
    """load_deployment (what lerobot-policy-server runs before serving) on an exported vidman policy,
    then chunk requests through its PolicyRunner: each is the first n_action_steps actions of vidman's
    predict_action_chunk on the same observation, to ATOL, step after step. The server's own
    --execution.n_action_steps slice is honoured, and frames of another size than the training data's
    are served (vidman resizes every frame itself)."""
    from lerobot.inference import FeatureSpec
    from lerobot.remote_inference import ExecutionConfig, ModelConfig, ServerConfig, load_deployment
    from lerobot.transport import ZenohConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_policy_vidman.modeling_vidman import export_lerobot

    register_third_party_plugins()
    policy = tiny_policy() if kind == "vidman" else tiny_bc_policy()
    run = policy.save_pretrained(tmp_path / "run" / "model").parent
    out = export_lerobot(run, tmp_path / "lerobot")
    cfg = ServerConfig(
        deployment="vidman-tiny", model=ModelConfig(repo_or_path=str(out), device="cpu", tf32=None),
        execution=ExecutionConfig(action_fps=20.0, warmup_calls=2, n_action_steps=n_action_steps),
        zenoh=ZenohConfig(listen_endpoints=["tcp/127.0.0.1:7447"]),  # validated only: nothing is opened here
        semantics=SEM, features=_features(policy, size), action_feature=FeatureSpec("action", (4,), "float32", semantics=SEM))
    runner, identity = load_deployment(cfg)  # warms up with task "warmup", unknown to the policy
    assert identity.startswith("sha256:")
    if n_action_steps is not None:
        policy.set_execution(n_action_steps=n_action_steps)
    caps = runner.capabilities
    assert (caps.prediction_steps, caps.execution_steps) == (policy.window.chunk, policy.executed_steps)
    history = policy.new_history()
    for step in range(3):
        obs = random_obs(seed=step, size=size)
        want = policy.predict_action_chunk(obs, history)[: policy.executed_steps]  # vidman's own path
        got = runner.predict(_snapshot(obs, policy.cameras, float(step)))
        assert got.execution_steps == policy.executed_steps
        np.testing.assert_allclose(got.canonical_actions.numpy(), want, atol=ATOL, rtol=0)
    runner.reset(full=True)  # a new session starts a new episode: the first chunk again
    history = policy.new_history()
    obs = random_obs(seed=0, size=size)
    np.testing.assert_allclose(runner.predict(_snapshot(obs, policy.cameras, 0.0)).canonical_actions.numpy(),
                               policy.predict_action_chunk(obs, history)[: policy.executed_steps], atol=ATOL, rtol=0)


def _metaworld_policy_dir(tmp_path: Path) -> tuple[Path, object, str]:
    """A tiny vidman policy on LeRobot's Meta-World camera (observation.images.image at 480 px, as
    the simulated robot names it), exported for LeRobot. Its chunk is 1 s of the simulator's 80 Hz, of
    which it executes 72 actions: a served chunk must outlast the round trip (lerobot's remote client
    asks for ceil(turnaround / action interval) steps of overlap, which must fit the chunk)."""
    from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS

    from lerobot_policy_vidman.modeling_vidman import export_lerobot

    task = TASK_DESCRIPTIONS[MW_TASK]
    policy = tiny_policy(instructions=(task,), wrist=(), chunk=80, n_action_steps=72)
    policy.cfg.world.window.cameras = ("image",)
    policy.cameras = policy.history_cameras = ("image",)
    policy.input_image_size = 480
    run = policy.save_pretrained(tmp_path / "run" / "model").parent
    return export_lerobot(run, tmp_path / "lerobot"), policy, task


def _rollout_log_ok(log: str) -> None:
    """lerobot-rollout finished, and its cadence summary counts actions the policy gave (infer) and the
    robot took (send)."""
    assert "Rollout finished" in log, log[-4000:]
    for step in ("infer", "send"):
        calls = re.search(rf"{step}\s+mean.*?(\d+) calls", log)
        assert calls and int(calls.group(1)) >= 1, log[-4000:]


def test_lerobot_rollout_runs_a_vidman_policy_on_the_simulated_robot(tmp_path):
    """lerobot-rollout --policy.path=DIR (sync inference: select_action per tick) on LeRobot's
    simulated robot (--robot.type=sim, its Meta-World environment), for 2 seconds."""
    pytest.importorskip("metaworld")
    out, _, task = _metaworld_policy_dir(tmp_path)
    log = _run([str(BIN / "lerobot-rollout"), "--strategy.type=base", f"--policy.path={out}", "--device=cpu",
                "--robot.type=sim", "--robot.env.type=metaworld", f"--robot.env.task={MW_TASK}", f"--task={task}",
                "--fps=80", "--duration=2", "--play_sounds=false"], tmp_path)  # the sim robot's control rate is 80 Hz
    _rollout_log_ok(log)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connect(config, server: subprocess.Popen, log: Path, timeout: float = 600.0):
    """LeRobot's RemoteClient on the server once it is ready (loading and warming take a while here)."""
    from lerobot.remote_inference import RemoteClient

    deadline = time.monotonic() + timeout
    while True:
        assert server.poll() is None, f"lerobot-policy-server exited ({server.returncode}):\n{log.read_text()[-6000:]}"
        if "waiting for transport readiness" in log.read_text():
            try:
                return RemoteClient.connect(config)
            except Exception:
                if time.monotonic() > deadline:
                    raise
        assert time.monotonic() < deadline, f"lerobot-policy-server not ready:\n{log.read_text()[-6000:]}"
        time.sleep(1.0)


def test_policy_server_process_serves_vidmans_actions_to_lerobots_client_and_rollout(tmp_path):
    """lerobot-policy-server on an exported vidman policy, over zenoh on localhost: LeRobot's
    RemoteClient gets vidman's actions (to ATOL) for 3 observations; then lerobot-rollout
    --inference.type=remote drives LeRobot's simulated Meta-World robot from that server."""
    pytest.importorskip("zenoh")  # lerobot[remote]
    pytest.importorskip("metaworld")
    from dataclasses import asdict

    from lerobot.inference import ChunkRequest, ExecutionMode, RemoteInferenceConfig
    from lerobot.policies.rtc import QueueSnapshot
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig
    from lerobot.envs import EnvConfig

    out, policy, task = _metaworld_policy_dir(tmp_path)
    robot = SimRobot(SimRobotConfig(env=EnvConfig.get_choice_class("metaworld")(task=MW_TASK)))
    descriptor = robot.descriptor  # the server declares exactly what the simulated robot observes and takes
    robot.disconnect()
    port, name = _free_port(), "vidman-mw"
    server_cfg = {
        "deployment": name, "semantics": descriptor.semantics, "robot_type": descriptor.robot_type,
        "model": {"repo_or_path": str(out), "device": "cpu", "tf32": None},
        "execution": {"action_fps": float(descriptor.fps), "warmup_calls": 1, "action_deadline_s": 60.0,
                      "idle_timeout_s": 60.0},
        "zenoh": {"listen_endpoints": [f"tcp/127.0.0.1:{port}"]},
        "features": [asdict(f) for f in descriptor.features], "action_feature": asdict(descriptor.action_feature),
    }
    (tmp_path / "server.json").write_text(json.dumps(server_cfg, indent=2))
    log = tmp_path / "server.log"
    with log.open("w") as sink:
        server = subprocess.Popen([str(BIN / "lerobot-policy-server"), f"--config_path={tmp_path / 'server.json'}"],
                                  cwd=tmp_path, env=_env(), stdout=sink, stderr=subprocess.STDOUT)
    try:
        cfg = RemoteInferenceConfig(endpoint=f"tcp/127.0.0.1:{port}", deployment=name, semantics=descriptor.semantics,
                                    chunk_merge="append", handshake_timeout_s=30.0, action_timeout_s=20.0)
        client = _connect(cfg, server, log)
        try:
            client.admit(features=descriptor.features, action_feature=descriptor.action_feature,
                         semantics=descriptor.semantics, action_interval=1 / descriptor.fps, mode="chunk")
            history = policy.new_history()
            for step in range(3):
                obs = random_obs(seed=step, size=480, instruction=task, cams=("image",))
                want = policy.predict_action_chunk(obs, history)[: policy.executed_steps]
                for attempt in range(3):  # zenoh drops a publication under congestion (CongestionControl.DROP)
                    request = ChunkRequest(_snapshot(obs, ("image",), time.monotonic()),
                                           QueueSnapshot(client.generation, 0, 0, None, None, ()), uuid4().hex,
                                           client.generation, ExecutionMode.CHUNK, 0, time.monotonic())
                    try:
                        got = client.infer(request)
                        break
                    except TimeoutError:
                        if attempt == 2:
                            raise
                assert got.execution_steps == policy.executed_steps == 72
                np.testing.assert_allclose(got.canonical_actions.numpy(), want, atol=ATOL, rtol=0)
        finally:
            client.close()
        rollout = _run([str(BIN / "lerobot-rollout"), "--strategy.type=base", "--inference.type=remote",
                        f"--inference.endpoint=tcp/127.0.0.1:{port}", f"--inference.deployment={name}",
                        f"--inference.semantics={descriptor.semantics}", "--inference.startup_timeout_s=60",
                        "--inference.action_timeout_s=60", "--inference.max_observation_age_s=60",
                        "--inference.encoding=jpeg",  # 480 px frames, a tenth of the bytes: fewer dropped
                        "--robot.type=sim", "--robot.env.type=metaworld", f"--robot.env.task={MW_TASK}",
                        f"--task={task}", f"--fps={descriptor.fps}", "--duration=4", "--play_sounds=false"], tmp_path)
        _rollout_log_ok(rollout)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    assert log.read_text().count("Session admitted") == 2  # LeRobot's client, then lerobot-rollout
