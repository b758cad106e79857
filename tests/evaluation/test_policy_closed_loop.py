"""The real VidMan policy in closed loop: in-process, and behind the websocket server."""
import functools
import json

import numpy as np
import pytest

from vidman.evaluation.closed_loop import evaluate_metaworld
from vidman.models import load_policy
from vidman.serving.client import Client, make_client
from vidman.serving.server import ServerThread
from vidman.sim.metaworld import INSTRUCTIONS, MetaWorldEnv

from tests.helpers.tiny import tiny_bc_policy, tiny_policy

TASK = "reach-v3"


def _episodes(path):
    rows = json.loads((path / "eval.json").read_text())["episodes"]
    return [{k: v for k, v in r.items() if k != "video"} for r in rows]


def test_select_action_over_a_metaworld_episode_encodes_each_frame_once():
    pol = tiny_policy(instructions=(INSTRUCTIONS[TASK],))
    env = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), size=32, max_steps=24)
    obs = env.reset((0, 0))
    pol.reset()
    for _ in range(24):
        obs, _, _, done = env.step(pol.select_action(obs))
        if done:
            break
    env.close()
    assert pol.t == 24
    assert pol.history.encoded == 8  # one encode per chunk (every s = 3 steps): history frames are reused


def _rollout(pol, lazy: bool, steps: int = 14):
    """The actions of one episode on an env of eager or lazy frames, and the frames it rendered."""
    env = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), size=16, max_steps=steps, lazy_frames=lazy)
    renders, render = [], env.render
    env.render = lambda cam: renders.append(cam) or render(cam)
    obs, acts, done = env.reset((0, 4)), [], False
    pol.reset()
    while not done:
        acts.append(pol.select_action(obs))
        obs, _, _, done = env.step(acts[-1])
    env.close()
    return np.stack(acts), renders


@pytest.mark.parametrize("make, kw, renders", [
    (tiny_policy, {}, 2 * 5),  # s = 3, a chunk every 3 steps: only the frames of the 5 predictions are read
    # a chunk every 2 steps, s = 3: the odd steps' frames are read by the window 3 steps on (t = 13's would be at 16)
    (tiny_policy, {"wrist_history": True, "n_action_steps": 2}, 2 * 7 + 2 * 7),
    (tiny_bc_policy, {}, 2 * 5),
])
def test_lazy_frames_give_the_same_actions_and_render_only_what_the_windows_read(make, kw, renders):
    pol = make(instructions=(INSTRUCTIONS[TASK],), **kw)
    eager, all_frames = _rollout(pol, lazy=False)
    lazy, read = _rollout(pol, lazy=True)
    np.testing.assert_array_equal(lazy, eager)  # bit-identical
    assert len(all_frames) == 2 * 15 and len(read) == renders


def test_server_gives_the_same_chunks_and_eval_as_in_process(tmp_path):
    pol = tiny_policy(instructions=(INSTRUCTIONS[TASK],))
    pol.save_pretrained(tmp_path / "model")
    env = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), size=32, max_steps=10)
    obs_seq = [env.reset((0, 1))] + [env.step(np.zeros(4, np.float32))[0] for _ in range(3)]
    env.close()
    local = load_policy(str(tmp_path / "model"))
    with ServerThread(load_policy(str(tmp_path / "model"))) as st:
        client = Client(st.uri)
        hist = local.new_history()
        for t, obs in enumerate(obs_seq):
            obs = {**obs, "step": 3 * t}
            assert np.array_equal(local.predict_action_chunk(obs, hist), client.predict_action_chunk(obs))
        client.close()
        kw = dict(tasks=TASK, episodes_per_task=2, cameras=("corner", "gripperPOV"), size=32, seed=0, workers=1,
                  max_steps=15, videos_per_task=0)
        evaluate_metaworld(functools.partial(load_policy, str(tmp_path / "model")), out_dir=tmp_path / "a", **kw)
        evaluate_metaworld(functools.partial(make_client, st.uri), out_dir=tmp_path / "b", **kw)
    evaluate_metaworld(functools.partial(load_policy, str(tmp_path / "model")), out_dir=tmp_path / "c", **kw)
    assert _episodes(tmp_path / "a") == _episodes(tmp_path / "b")
    assert (tmp_path / "a" / "eval.json").read_text() == (tmp_path / "c" / "eval.json").read_text()  # deterministic


def test_a_bc_policy_is_served_and_evaluated_through_the_server_as_in_process(tmp_path):
    from vidman.evaluation.runs import EvalConfig, eval_metaworld
    from vidman.models.bc import BCPolicy
    from vidman.serving.server import load_policy as server_load_policy

    from tests.helpers.tiny import tiny_bc_policy

    tiny_bc_policy(instructions=(INSTRUCTIONS[TASK],)).save_pretrained(tmp_path / "run" / "model")
    served = server_load_policy(tmp_path / "run")  # what `vidman serve RUN_DIR` loads
    assert isinstance(served, BCPolicy)
    kw = dict(episodes_per_task=2, seed=0, workers=1, max_steps=12, videos_per_task=0)
    env = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), size=16, max_steps=10)
    obs_seq = [env.reset((0, 1))] + [env.step(np.full(4, 0.5, np.float32))[0] for _ in range(3)]
    env.close()
    with ServerThread(served) as st:
        with Client(st.uri) as client:
            assert client.metadata["policy"] == "bc"
            local = load_policy(tmp_path / "run")
            hist = local.new_history()
            chunks = [local.predict_action_chunk({**obs, "step": 3 * t}, hist) for t, obs in enumerate(obs_seq)]
            for t, obs in enumerate(obs_seq):
                np.testing.assert_array_equal(client.predict_action_chunk({**obs, "step": 3 * t}), chunks[t])
            assert not np.allclose(chunks[0], chunks[-1])  # the actions follow the observations
        # `vidman eval metaworld --server URI --tasks T --out DIR`: cameras and frame size from the server's metadata
        remote = eval_metaworld(None, EvalConfig(TASK, server=st.uri, out=str(tmp_path / "remote"), **kw))
    local = evaluate_metaworld(functools.partial(load_policy, str(tmp_path / "run")), TASK, cameras=("corner", "gripperPOV"),
                               size=16, out_dir=tmp_path / "local", **kw)
    assert remote["settings"]["cameras"] == ["corner", "gripperPOV"] and remote["settings"]["size"] == 16
    assert _episodes(tmp_path / "remote") == _episodes(tmp_path / "local") and len(_episodes(tmp_path / "local")) == 2


def test_eval_metaworld_cli_overrides_the_execution_into_its_own_directory(tmp_path, capsys):
    from vidman.cli import main

    tiny_policy(instructions=(INSTRUCTIONS[TASK],)).save_pretrained(tmp_path / "run" / "model")
    (tmp_path / "run" / "run.json").write_text(json.dumps({"data": []}))
    args = ["eval", "metaworld", str(tmp_path / "run"), "--tasks", TASK, "--episodes-per-task", "1", "--max-steps", "6",
            "--workers", "1", "--videos-per-task", "0"]
    main([*args, "--n-action-steps", "1"])
    main([*args, "--temporal-ensemble", "0.5"])
    n1 = json.loads((tmp_path / "run" / "eval_n1" / "eval.json").read_text())
    te = json.loads((tmp_path / "run" / "eval_te0.5" / "eval.json").read_text())
    assert n1["settings"]["execution"] == {"n_action_steps": 1} and te["settings"]["execution"] == {"temporal_ensemble": 0.5}
    assert not (tmp_path / "run" / "eval").exists()  # the default evaluation's directory is left alone
