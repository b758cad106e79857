"""LIBERO's suites (vidman/evaluation/libero.py) against a fake with the libero package's interface: the
benchmark dict, suites with tasks and fixed initial states, get_libero_path and OffScreenRenderEnv."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest

from vidman.evaluation.libero import (LiberoEvalConfig, evaluate_libero, libero_api, policy_obs,
                                      quat_to_axisangle)


class FakeOffScreenRenderEnv:
    """libero.libero.envs.OffScreenRenderEnv as the harness uses it. check_success() is true once the actions'
    first components add up to 3, from an initial state whose first entry is even."""

    made = []

    def __init__(self, bddl_file_name, camera_heights, camera_widths):
        self.bddl, self.size, self.steps, self.closed = bddl_file_name, camera_heights, 0, False
        FakeOffScreenRenderEnv.made.append(self)

    def seed(self, seed):
        self.seeded = seed

    def _obs(self):
        img = np.zeros((self.size, self.size, 3), np.uint8)
        img[0, 0] = 255  # top-left as rendered: bottom-right once rotated upright
        return {"agentview_image": img, "robot0_eye_in_hand_image": img.copy(),
                "robot0_eef_pos": np.array([0.1, 0.2, 0.3]), "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
                "robot0_gripper_qpos": np.array([0.04, -0.04])}

    def reset(self):
        self.push, self.steps = 0.0, 0
        return self._obs()

    def set_init_state(self, state):
        self.state = np.asarray(state)
        return self._obs()

    def step(self, action):
        self.steps += 1
        self.push += float(action[0])
        return self._obs(), 0.0, False, {}

    def check_success(self):
        return self.push >= 3 and int(self.state[0]) % 2 == 0

    def close(self):
        self.closed = True


class FakeSuite:
    n_tasks = 2

    def __init__(self, name):
        self.name = name
        self.tasks = [types.SimpleNamespace(name=f"{name}_task{i}", language=f"do task {i} of {name}",
                                            problem_folder=name, bddl_file=f"task{i}.bddl",
                                            init_states_file=f"task{i}.pruned_init") for i in range(self.n_tasks)]

    def get_task(self, i):
        return self.tasks[i]

    def get_task_init_states(self, i):
        return np.arange(50, dtype=np.float64)[:, None].repeat(4, 1)  # 50 fixed initial states


def fake_libero():
    bench = {s: (lambda s=s: FakeSuite(s)) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")}
    return types.SimpleNamespace(benchmark=types.SimpleNamespace(get_benchmark_dict=lambda: bench),
                                 get_libero_path=lambda name: f"libero_root/{name}",
                                 OffScreenRenderEnv=FakeOffScreenRenderEnv)


class PushPolicy:
    metadata = {"cameras": ["image", "wrist_image"]}

    def __init__(self):
        self.resets, self.seen = 0, []

    def reset(self):
        self.resets += 1

    def select_action(self, obs):
        self.seen.append(obs)
        return np.array([1.0, 0, 0, 0, 0, 0, -1.0], np.float32)


def test_libero_suites_score_the_fakes_known_successes(tmp_path):
    FakeOffScreenRenderEnv.made.clear()
    pol = PushPolicy()
    cfg = LiberoEvalConfig(episodes_per_task=4, image_size=16, videos_per_task=1, max_steps=8)
    res = evaluate_libero(pol, fake_libero(), cfg, tmp_path, progress=False)
    assert set(res["suites"]) == {"libero_spatial", "libero_object", "libero_goal", "libero_10"}
    assert all(s["success_rate"] == 0.5 for s in res["suites"].values()) and res["mean_success"] == 0.5
    eps = res["episodes"]
    assert len(eps) == 4 * 2 * 4 and pol.resets == len(eps)
    assert [e["steps"] for e in eps[:4]] == [3, 8, 3, 8] and [e["success"] for e in eps[:4]] == [True, False, True, False]
    env = FakeOffScreenRenderEnv.made[0]
    assert env.bddl == "libero_root/bddl_files/libero_spatial/task0.bddl" and env.closed and env.size == 16
    assert env.steps == 10 + 8  # the 10 settle steps, then the policy's (the last episode failed: all 8)
    obs = pol.seen[0]
    assert obs["instruction"] == "do task 0 of libero_spatial" and obs["images"]["image"][15, 15, 0] == 255  # upright
    assert np.allclose(obs["state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04]) and obs["state"].dtype == np.float32
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["settings"]["episodes_per_task"] == 4 and saved["suites"]["libero_10"]["tasks"]["libero_10_task1"]["episodes"] == 4
    assert eps[0]["video"] == "videos/libero_spatial_00_00.mp4" and (tmp_path / eps[0]["video"]).exists() and eps[1]["video"] is None
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        evaluate_libero(pol, fake_libero(), LiberoEvalConfig(suites=("libero_100",)), tmp_path, progress=False)
    with pytest.raises(ValueError, match="50 initial states; 60 episodes"):
        evaluate_libero(pol, fake_libero(), LiberoEvalConfig(episodes_per_task=60), tmp_path, progress=False)


def test_observation_conversion_and_missing_pieces():
    assert np.allclose(quat_to_axisangle([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]), [0, 0, np.pi / 2])
    raw = FakeOffScreenRenderEnv("b", 8, 8)._obs()
    obs = policy_obs(raw, ["front"], "x", {"front": "agentview_image"})
    assert obs["images"]["front"].shape == (8, 8, 3)
    with pytest.raises(KeyError, match="LIBERO renders"):
        policy_obs(raw, ["top"], "x")


def test_without_the_libero_package_the_error_says_how_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "libero", None)
    with pytest.raises(FileNotFoundError, match="pip install hf-libero"):
        libero_api()


def test_a_policy_trained_on_a_libero_format_dataset_by_hub_id_runs_the_suites(tmp_path, monkeypatch, capsys):
    """tests/fixtures/lerobot/v30_libero has the features, cameras and instruction layout of LeRobot's LIBERO
    datasets (written by the official lerobot); served from a hub cache as a user's download would be."""
    import shutil
    from pathlib import Path

    from vidman import cli
    from vidman.models import load_policy

    sha = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / "datasets--IPEC-COMMUNITY--libero_spatial_no_noops_lerobot"
    shutil.copytree(Path(__file__).parents[1] / "fixtures" / "lerobot" / "v30_libero", repo / "snapshots" / sha)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(sha)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    run = tmp_path / "bc"
    assert cli.main(["train-bc", "--data", "IPEC-COMMUNITY/libero_spatial_no_noops_lerobot", "--out", str(run), "--steps", "3",
                     "--model", "tiny", "--image-size", "16", "--batch-size", "4", "--cameras", "image",
                     "--wrist-cameras", "wrist_image", "--chunk", "4", "--val-every", "0"]) == 0
    policy = load_policy(str(run / "model"))
    assert policy.metadata["cameras"] == ["image", "wrist_image"] and policy.metadata["state_dim"] == 8
    assert policy.metadata["action_dim"] == 7
    import vidman.evaluation.libero as libero_eval

    FakeOffScreenRenderEnv.made.clear()
    monkeypatch.setattr(libero_eval, "libero_api", fake_libero)
    capsys.readouterr()
    assert cli.main(["eval", "libero", str(run), "--suites", "libero_spatial", "--task-ids", "0", "--episodes-per-task", "2",
                     "--image-size", "32", "--max-steps", "4"]) == 0
    assert set(json.loads(capsys.readouterr().out)["suites"]) == {"libero_spatial"}
    res = json.loads((run / "eval_libero" / "results.json").read_text())
    assert len(res["episodes"]) == 2 and 0.0 <= res["mean_success"] <= 1.0
    assert FakeOffScreenRenderEnv.made[0].steps == 10 + res["episodes"][-1]["steps"]
