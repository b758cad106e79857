"""The policy contract (vidman/models/policy.py): the action queue, the shared select_action, and
loading a saved policy by the type its directory records."""
import json

import numpy as np
import pytest

from vidman.models import ActionQueue, BCPolicy, VidManPolicy, load_policy
from vidman.models.policy import Policy, policy_cameras

from tests.helpers.tiny import random_obs, tiny_bc_policy, tiny_policy


# -- ActionQueue on hand-made chunks ---------------------------------------------------------------

def _chunks(calls):
    """A chunk predictor whose chunk at step t is [[t*10 + i] for i in 0..3], recording each call."""
    def predict(t):
        calls.append(t)
        return (10.0 * t + np.arange(4, dtype=np.float64))[:, None]  # (h=4, A=1)
    return predict


def test_queue_executes_the_first_n_actions_of_each_chunk_and_observes_in_between():
    calls, seen = [], []
    q = ActionQueue(n_action_steps=3)
    acts = [q.next(_chunks(calls), seen.append)[0] for _ in range(7)]
    assert calls == [0, 3, 6] and seen == [1, 2, 4, 5]
    assert acts == [0, 1, 2, 30, 31, 32, 60] and q.t == 7
    q.reset()
    assert q.t == 0 and q.next(_chunks(calls))[0] == 0  # a new episode predicts at once
    with pytest.raises(ValueError, match="n_action_steps must be >= 1, got 0"):
        ActionQueue(0)


def test_queue_temporal_ensemble_weights_older_chunks_more():
    calls = []
    q = ActionQueue(n_action_steps=1, temporal_ensemble=np.log(2.0))  # weights 1, 1/2, 1/4, ... oldest first
    a0, a1 = q.next(_chunks(calls))[0], q.next(_chunks(calls))[0]
    assert calls == [0, 1] and a0 == 0
    assert a1 == pytest.approx((1 * 1 + 0.5 * 10) / 1.5)  # chunk 0's action for step 1, then chunk 1's own first


# -- select_action is the same queue for both policy types -----------------------------------------

@pytest.mark.parametrize("make", [tiny_policy, tiny_bc_policy])
def test_select_action_executes_the_chunk_predicted_from_the_same_history(make):
    pol = make()
    obs = [random_obs(seed=t) for t in range(7)]
    pol.reset()
    acts = [pol.select_action(o) for o in obs]
    assert pol.t == 7 and pol.executed_steps == 3
    hist = pol.new_history()  # the same observations at the steps select_action predicted at
    for t in range(7):
        if t % 3 == 0:
            chunk = pol.predict_action_chunk({**obs[t], "step": t}, hist)
        else:
            hist.observe({c: obs[t]["images"][c] for c in pol.history_cameras}, t)
        np.testing.assert_array_equal(acts[t], chunk[t % 3])


def test_wrist_history_keeps_the_wrist_frames_of_steps_that_do_not_predict():
    pol = tiny_policy(wrist_history=True, n_action_steps=2)  # chunks at t = 0, 2, 4: t = 4 reads step 1's frames
    pol.reset()
    for t in range(5):
        assert np.isfinite(pol.select_action(random_obs(seed=t))).all()
    assert set(pol.history.raw[1]) == {"corner", "gripperPOV"}


# -- saving and loading by the recorded policy type ------------------------------------------------

@pytest.mark.parametrize("make, cls", [(tiny_policy, VidManPolicy), (tiny_bc_policy, BCPolicy)])
def test_load_policy_builds_the_class_the_directory_records(tmp_path, make, cls):
    pol = make()
    obs = random_obs()
    pol.save_pretrained(tmp_path / "run" / "model", extra={"val_episodes": [3]})
    cfg = json.loads((tmp_path / "run" / "model" / "config.json").read_text())
    assert cfg["policy_type"] == pol.policy_type and cfg["origin"] == {"val_episodes": [3]}
    for path in (tmp_path / "run", tmp_path / "run" / "model"):  # a run directory or its model directory
        back = load_policy(path)
        assert type(back) is cls and back.metadata == pol.metadata
        np.testing.assert_array_equal(back.predict_action_chunk(obs), pol.predict_action_chunk(obs))
    assert type(Policy.from_pretrained(tmp_path / "run" / "model")) is cls
    assert policy_cameras(tmp_path / "run") == ("corner", "gripperPOV") == tuple(pol.metadata["cameras"])


def test_loading_errors_name_the_file_and_the_value(tmp_path):
    tiny_bc_policy().save_pretrained(tmp_path / "bc")
    with pytest.raises(ValueError, match="format 'vidman-bc-policy/2' is not 'vidman-policy/2' \\(or the older 'vidman-policy/1'\\)"):
        VidManPolicy.from_pretrained(tmp_path / "bc")
    (tmp_path / "world").mkdir()
    (tmp_path / "world" / "config.json").write_text(json.dumps({"format": "vidman-world-model/1"}))
    with pytest.raises(ValueError, match=r"world/config.json: not a saved policy .*'vidman-world-model/1'"):
        load_policy(tmp_path / "world")
    cfg = json.loads((tmp_path / "bc" / "config.json").read_text())
    (tmp_path / "bc" / "config.json").write_text(json.dumps({**cfg, "policy_type": "rt2"}))
    with pytest.raises(ValueError, match="policy_type 'rt2'"):
        load_policy(tmp_path / "bc")
    with pytest.raises(FileNotFoundError, match="no model directory"):
        load_policy(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty/config.json"):
        load_policy(tmp_path / "empty")


def test_bc_policy_guards_state_and_actions_as_vidman_does():
    pol = tiny_bc_policy()
    obs = random_obs()
    with pytest.raises(ValueError, match=r"state \(as float32\): non-finite values"):
        pol.predict_action_chunk({**obs, "state": np.array([1e300, 0.0, 0.0, 0.0])})
    pol.net.predict = lambda batch: batch["state"][:, None, :].expand(-1, 4, -1) * float("nan")  # a diverged network
    with pytest.raises(ValueError, match="actions: non-finite values .* refusing to return them"):
        pol.predict_action_chunk(obs)
    low, high = pol.state_range(10.0)
    np.testing.assert_allclose(low, -10.0) and np.testing.assert_allclose(high, 10.0)


def test_history_knows_which_frames_between_predictions_a_later_window_reads():
    from vidman.models.policy import History

    h = History(interval=3, history=2, stride=3)
    assert [t for t in range(12) if h.read_later(t, every=3)] == [0, 3, 6, 9]  # only prediction steps: none between
    assert [t for t in range(8) if h.read_later(t, every=2)] == [1, 3, 5, 7]
    assert [t for t in range(7) if History(2, 3, 1).read_later(t, every=4)] == [0, 2, 4, 6]  # t + 2j for j = 1, 2
    assert not any(History(3, 1, 3).read_later(t, every=3) for t in range(6))  # m = 1: the current frame only
