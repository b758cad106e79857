"""CALVIN's long-horizon evaluation (vidman/evaluation/calvin.py) against a fake calvin_env and task oracle
that implement exactly the interface the harness uses, with a scripted policy of known chain lengths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vidman.evaluation.calvin import (CalvinEvalConfig, average_length, chain_success, evaluate_calvin, policy_obs,
                                      task_success)
from vidman.sim import calvin

NAMES = list(calvin.TASKS)
BY_INSTRUCTION = {text: task for task, text in calvin.VAL_INSTRUCTIONS.items()}


class FakeCalvinEnv:
    """calvin_env's PlayTableSimEnv as the harness sees it. An action with a[0] > 0.5 solves task NAMES[a[1]];
    info["solved"] lists what has been solved since the last reset."""

    def __init__(self):
        self.resets, self.steps, self.actions = [], 0, []

    def reset(self, robot_obs=None, scene_obs=None):
        self.resets.append((np.asarray(robot_obs).copy(), np.asarray(scene_obs).copy()))
        self.solved, self.robot = set(), np.asarray(robot_obs, dtype=np.float64)
        return self.get_obs()

    def get_obs(self):
        level = self.steps % 256
        return {"rgb_obs": {"rgb_static": np.full((200, 200, 3), level, np.uint8),
                            "rgb_gripper": np.full((84, 84, 3), 255 - level, np.uint8)},
                "depth_obs": {}, "robot_obs": self.robot, "scene_obs": self.resets[-1][1]}

    def get_info(self):
        return {"solved": frozenset(self.solved), "robot_info": {}, "scene_info": {}}

    def step(self, action):
        self.steps += 1
        self.actions.append(np.asarray(action).copy())
        if action[0] > 0.5:
            self.solved.add(NAMES[int(round(action[1]))])
        return self.get_obs(), 0, False, self.get_info()


class FakeOracle:
    """calvin_env.envs.tasks.Tasks.get_task_info_for_set: the filtered tasks solved between the two infos."""

    def get_task_info_for_set(self, start_info, end_info, task_filter):
        return {t for t in task_filter if t in end_info["solved"] and t not in start_info["solved"]}


class ScriptedPolicy:
    """Completes ``plan[c]`` subtasks of chain c, each at its ``after``-th step; fails the next one by idling.
    It tells chains apart as the harness runs them: reset() starts the next subtask, or the next chain after a
    failure or a fifth subtask."""

    metadata = {"cameras": ["rgb_static", "rgb_gripper"]}

    def __init__(self, plan, after=3):
        self.plan, self.after, self.c, self.j, self.seen = plan, after, None, None, []

    def reset(self):
        if self.c is None:
            self.c, self.j = 0, 0
        elif self.j >= self.plan[self.c] or self.j == 4:
            self.c, self.j = self.c + 1, 0
        else:
            self.j += 1
        self.t = 0

    def select_action(self, obs):
        assert set(obs["images"]) == {"rgb_static", "rgb_gripper"} and obs["state"].dtype == np.float32
        self.seen.append(obs["instruction"])
        self.t += 1
        act = np.zeros(7, np.float32)
        act[-1] = 0.3  # binarised to +1 by the harness
        if self.j < self.plan[self.c] and self.t == self.after:
            act[0], act[1] = 1.0, NAMES.index(BY_INSTRUCTION[obs["instruction"]])
        return act


def test_summaries_are_calvins_count_success_and_task_info():
    assert chain_success([0, 2, 5]) == pytest.approx([2 / 3, 2 / 3, 1 / 3, 1 / 3, 1 / 3])
    assert average_length([0, 2, 5]) == pytest.approx(7 / 3)
    info = task_success([(("a", "b", "c", "d", "e"), 2), (("a", "x", "y", "z", "w"), 0)])
    assert info["a"] == {"success": 1, "total": 2, "success_rate": 0.5} and info["c"]["total"] == 1 and "d" not in info


def test_scripted_chains_of_0_2_and_5_score_average_length_7_over_3(tmp_path):
    seqs = calvin.chain_sequences(3)
    env, pol = FakeCalvinEnv(), ScriptedPolicy([0, 2, 5])
    cfg = CalvinEvalConfig(num_sequences=3, ep_len=12, videos=2)
    res = evaluate_calvin(pol, env, FakeOracle(), seqs, cfg, tmp_path, settings={"sequences": "vidman"}, progress=False)
    assert res["avg_len"] == pytest.approx(7 / 3)
    assert res["chain_sr"] == pytest.approx({"1": 2 / 3, "2": 2 / 3, "3": 1 / 3, "4": 1 / 3, "5": 1 / 3})
    assert [c["completed"] for c in res["chains"]] == [0, 2, 5]
    assert [c["steps"] for c in res["chains"]] == [[12], [3, 3, 12], [3, 3, 3, 3, 3]]  # a failure takes all 12 steps
    assert env.steps == 12 + 18 + 15 and len(env.resets) == 3  # one env reset per chain, none between subtasks
    robot, scene = calvin.initial_state(seqs[1][0])
    assert np.array_equal(env.resets[1][0], robot) and np.array_equal(env.resets[1][1], scene)
    assert all(a[-1] == 1.0 for a in env.actions)  # the gripper binarised as CalvinEnvWrapper does
    instructions = [calvin.VAL_INSTRUCTIONS[t] for t in seqs[1][1][:3]]
    assert pol.seen[12:12 + 3] == [instructions[0]] * 3 and pol.seen[18:30] == [instructions[2]] * 12
    first = seqs[0][1][0]
    assert res["task_info"][first]["total"] >= 1
    assert sum(v["success"] for v in res["task_info"].values()) == 7
    assert sum(v["total"] for v in res["task_info"].values()) == 7 + 2  # two chains ended in a failure
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["complete"] and saved["avg_len"] == res["avg_len"] and saved["settings"]["ep_len"] == 12
    assert saved["chains"][1]["videos"] == [f"videos/chain_0001_{k + 1}_{t}.mp4" for k, t in enumerate(seqs[1][1][:3])]
    from vidman.data.video import decode_all

    video = decode_all(tmp_path / saved["chains"][1]["videos"][0])
    assert video.shape == (4, 200, 400, 3)  # the start frame and 3 steps: static beside the resized wrist camera
    assert saved["chains"][2]["videos"] == []  # only the first 2 chains are recorded


def test_an_interrupted_evaluation_resumes_with_the_same_chains(tmp_path):
    seqs = calvin.chain_sequences(3)
    cfg = CalvinEvalConfig(num_sequences=3, ep_len=6, videos=0)

    class Dies(ScriptedPolicy):
        def reset(self):
            super().reset()
            if self.c == 2:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate_calvin(Dies([0, 2, 5]), FakeCalvinEnv(), FakeOracle(), seqs, cfg, tmp_path, progress=False)
    partial = json.loads((tmp_path / "results.json").read_text())
    assert not partial["complete"] and partial["chains_done"] == 2
    pol = ScriptedPolicy([0, 2, 5])
    pol.c, pol.j = 1, 2  # where the scripted policy stood after chain 1
    res = evaluate_calvin(pol, FakeCalvinEnv(), FakeOracle(), seqs, cfg, tmp_path, progress=False)
    assert [c["completed"] for c in res["chains"]] == [0, 2, 5] and res["avg_len"] == pytest.approx(7 / 3)
    with pytest.raises(ValueError, match="other settings"):
        evaluate_calvin(pol, FakeCalvinEnv(), FakeOracle(), seqs, CalvinEvalConfig(num_sequences=3, ep_len=7),
                        tmp_path, progress=False)


def test_policy_obs_maps_short_camera_names_and_names_a_missing_one():
    env = FakeCalvinEnv()
    env.reset(np.zeros(15), np.zeros(24))
    obs = policy_obs(env.get_obs(), ["static", "rgb_gripper"], "x")
    assert obs["images"]["static"].shape == (200, 200, 3) and obs["state"].shape == (15,)
    obs = policy_obs(env.get_obs(), ["primary"], "x", {"primary": "rgb_gripper"})
    assert obs["images"]["primary"].shape == (84, 84, 3)
    with pytest.raises(KeyError, match="calvin_env renders"):
        policy_obs(env.get_obs(), ["tactile"], "x")


def test_a_policy_trained_on_converted_calvin_data_runs_the_long_horizon_evaluation(tmp_path, monkeypatch, capsys):
    """The bar's "vidman trains on it": BC for a few steps on the converted synthetic split, then two chains
    through `vidman eval calvin` (calvin_env and its oracle replaced by the fakes)."""
    from vidman.data.calvin import convert_calvin
    from vidman.models import load_policy
    from vidman.training.bc import train_bc
    from vidman.training.configs import BCTrainConfig

    from tests.helpers.calvin import write_calvin_split
    from vidman.config import WindowConfig

    ds = tmp_path / "ds"
    convert_calvin(write_calvin_split(tmp_path / "training"), ds, progress=False)
    window = WindowConfig(cameras=("rgb_static",), wrist_cameras=("rgb_gripper",), future=0, chunk=10)
    cfg = BCTrainConfig.resolve(window=window, model="tiny", image_size=16, steps=3, batch_size=4, val_every=0)
    run = train_bc([str(ds)], tmp_path / "bc", cfg, progress=False)
    policy = load_policy(str(run / "model"))
    assert policy.metadata["action_dim"] == 7 and policy.metadata["state_dim"] == 15
    assert policy.metadata["cameras"] == ["rgb_static", "rgb_gripper"]
    from vidman import cli

    env = FakeCalvinEnv()
    monkeypatch.setattr(calvin, "make_env", lambda data: env)
    monkeypatch.setattr(calvin, "task_oracle", FakeOracle)
    assert cli.main(["eval", "calvin", str(run), "--calvin-data", "task_ABC_D", "--sequences", "2", "--ep-len", "4",
                     "--videos", "1"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["avg_len"] == 0.0 and printed["chains_done"] == 2  # an untrained policy solves nothing
    res = json.loads((run / "eval_calvin" / "results.json").read_text())
    assert env.steps == 8 and len(env.actions[0]) == 7 and res["settings"]["sequences"] == "vidman"
    assert (run / "eval_calvin" / res["chains"][0]["videos"][0]).exists()
