"""benchmarks/rollout_frames.py: eager against lazy frames on the same episodes (the same actions, fewer renders)."""
from tests.helpers.benchmarks import load_benchmark
from tests.helpers.tiny import tiny_policy


def test_compare_runs_both_and_the_lazy_episodes_render_the_prediction_steps_only():
    res = load_benchmark("rollout_frames").compare(tiny_policy(), episodes=1, rounds=2, cameras=("corner", "gripperPOV"),
                                                   size=16, max_steps=9)
    assert res["eager"]["renders"] == [20, 20]  # 10 observations x 2 cameras
    assert res["lazy"]["renders"] == [6, 6]  # chunks at t = 0, 3, 6 read both cameras; nothing else is read
    assert res["ratio_lazy_to_eager"] > 0
