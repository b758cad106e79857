import numpy as np
import torch
import pytest

from vidman.models.vidman import VidManPolicy

from tests.helpers.tiny import random_obs, tiny_policy


def test_from_pretrained_round_trip_gives_identical_actions(tmp_path):
    pol = tiny_policy()
    obs = random_obs()
    a = pol.predict_action_chunk(obs)
    pol.save_pretrained(tmp_path / "model")
    assert not (tmp_path / "model.tmp").exists()
    back = VidManPolicy.from_pretrained(tmp_path / "model")
    b = back.predict_action_chunk(obs)
    assert a.shape == (4, 4) and np.array_equal(a, b)
    assert back.metadata["chunk"] == 4 and back.metadata["cameras"] == ["corner", "gripperPOV"]


def test_from_pretrained_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        VidManPolicy.from_pretrained(tmp_path)


@pytest.mark.parametrize("name", ["model.safetensors", "normalizer.safetensors"])
def test_corrupt_weights_name_the_file(tmp_path, name):
    tiny_policy().save_pretrained(tmp_path / "model")
    f = tmp_path / "model" / name
    f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])  # truncated, as by a full disk or a cut download
    with pytest.raises(ValueError, match=f"{f}: not a readable safetensors file"):
        VidManPolicy.from_pretrained(tmp_path / "model")


def test_bad_observations_raise_clear_errors():
    pol = tiny_policy()
    obs = random_obs()
    with pytest.raises(KeyError, match="gripperPOV"):
        pol.predict_action_chunk({**obs, "images": {"corner": obs["images"]["corner"]}})
    with pytest.raises(KeyError, match="unknown instruction"):
        pol.predict_action_chunk({**obs, "instruction": "juggle"})
    with pytest.raises(RuntimeError, match="offline-only"):
        tiny_policy(future_input="clean").predict_action_chunk(obs)


def test_select_action_queue_and_history_encoding():
    pol = tiny_policy()  # n_action_steps defaults to the frame interval s = 3
    pol.reset()
    acts = [pol.select_action(random_obs(seed=t)) for t in range(12)]
    assert all(a.shape == (4,) for a in acts)
    # 4 chunks (t = 0, 3, 6, 9); each needs the current frame and the one s = 3 steps back, which was
    # already encoded for the previous chunk: the history is never re-encoded
    assert pol.history.encoded == 4
    pol.reset()
    again = [pol.select_action(random_obs(seed=t)) for t in range(12)]
    assert all(np.array_equal(x, y) for x, y in zip(acts, again))  # per-episode seeding


def test_temporal_ensemble_runs():
    pol = tiny_policy(temporal_ensemble=0.1)
    pol.reset()
    out = [pol.select_action(random_obs(seed=t)) for t in range(5)]
    assert all(np.isfinite(a).all() and a.shape == (4,) for a in out)


def test_set_execution_overrides_the_receding_horizon_and_checks_its_range():
    from vidman.errors import InvalidInput

    pol = tiny_policy()
    calls = []
    sample = pol.sample_chunk
    pol.sample_chunk = lambda *a, **k: calls.append(1) or sample(*a, **k)
    assert pol.set_execution(n_action_steps=1) is pol and pol.metadata["n_action_steps"] == 1
    for t in range(6):
        pol.select_action(random_obs(seed=t))
    assert len(calls) == 6  # a chunk at every step
    h = pol.window.chunk
    pol.set_execution(n_action_steps=h)
    for t in range(2 * h):
        pol.select_action(random_obs(seed=t))
    assert len(calls) == 6 + 2  # a whole chunk executed before the next
    with pytest.raises(InvalidInput, match=r"n_action_steps must be in \[1, chunk=\d+\], got 0"):
        pol.set_execution(n_action_steps=0)
    with pytest.raises(InvalidInput, match="temporal_ensemble must be >= 0, got -1"):
        pol.set_execution(temporal_ensemble=-1)


def test_only_finite_actions_leave_predict_action_chunk():
    import torch

    pol = tiny_policy()
    obs = random_obs()
    with pytest.raises(ValueError, match=r"state \(as float32\): non-finite values .* float64"):
        pol.predict_action_chunk({**obs, "state": np.array([1e300, 0.0, 0.0, 0.0])})
    pol.normalizer.stats["observation.state"]["std"][:] = 1e-3  # 3e38 is finite, but not once normalised
    with pytest.raises(ValueError, match="state after normalisation: non-finite values"):
        pol.predict_action_chunk({**obs, "state": np.array([3e38, 0, 0, 0], np.float32)})
    pol.net.sample_actions = lambda batch, **kw: torch.full((1, 4, 4), float("nan"))  # a diverged network
    with pytest.raises(ValueError, match="actions: non-finite values .* refusing to return them"):
        pol.predict_action_chunk(obs)


def test_state_range_is_a_multiple_of_the_training_statistics():
    from vidman.data.normalize import Normalizer

    low, high = tiny_policy().state_range(10.0)  # mean 0, std 1
    np.testing.assert_allclose(low, -10.0) and np.testing.assert_allclose(high, 10.0)
    mm = Normalizer({"s": {"min": np.array([0.0]), "max": np.array([2.0])}}, {"s": "min_max"})
    np.testing.assert_allclose(mm.bounds("s", 3.0), ([-2.0], [4.0]), atol=1e-6)  # centre 1, half-range 1
    assert Normalizer({}, {"s": "identity"}).bounds("s", 3.0) is None


def test_history_is_bounded_and_a_step_going_backwards_starts_a_new_episode():
    pol = tiny_policy()
    h = pol.new_history()  # interval 3, 2 history frames: at most the frames in [step - 3, step] plus one older
    img = {"corner": np.zeros((4, 4, 3), np.uint8)}
    rng = np.random.default_rng(0)
    step = 0
    for _ in range(2000):  # the steps a careless client sends: forwards, jumps, backwards, repeats
        step = max(0, step + int(rng.integers(-40, 41)))
        h.observe(img, step)
        assert len(h.raw) <= 5 and all(s <= h.step for s in h.raw)
    assert h.episodes > 100
    h = pol.new_history()
    for t in range(0, 31, 3):
        a = pol.predict_action_chunk({**random_obs(seed=t), "step": t}, h)
    again = pol.predict_action_chunk({**random_obs(seed=99), "step": 0}, h)  # the environment started over
    fresh = pol.predict_action_chunk({**random_obs(seed=99), "step": 0}, pol.new_history())
    assert np.array_equal(again, fresh) and not np.array_equal(a, fresh)


def test_wrist_history_reads_the_history_frames_of_the_wrist_camera_once():
    pol = tiny_policy(wrist_history=True)
    assert pol.net.wrist_pos.shape[0] == 2  # one camera x m = 2 history frames
    obs = [random_obs(seed=t) for t in range(7)]
    hist = pol.new_history()
    batches = [pol.observation_batch(obs[t], hist) for t in (0, 3, 6)]  # queries every s = 3 steps
    assert batches[-1]["wrist"].shape[:2] == (1, 2)
    # the older wrist frame of the query at t = 6 is the current wrist frame of the query at t = 3
    assert torch.equal(batches[-1]["wrist"][0, 0], batches[-2]["wrist"][0, 1])
    assert hist.encoded == 6  # corner + wrist, once per queried frame: nothing is re-encoded
    a = pol.predict_action_chunk(obs[0])
    assert np.isfinite(a).all()
