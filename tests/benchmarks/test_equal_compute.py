"""benchmarks/equal_compute.py: the per-step time it prices a run with, from a run's metrics.jsonl."""
import json

import pytest

from tests.helpers.benchmarks import load_benchmark


def _module():
    return load_benchmark("equal_compute")


def test_seconds_per_step_leaves_out_the_first_logged_steps(tmp_path):
    # 10 slow first steps (allocation), then 0.5 s a step: the figure is 0.5, not the 1-in-the-mean
    rows = [{"step": 10, "time": 10.0}] + [{"step": s, "time": 10.0 + 0.5 * (s - 10)} for s in (20, 30, 40, 50, 60)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert _module().seconds_per_step(tmp_path) == pytest.approx(0.5)


def test_seconds_per_step_needs_steps_after_the_warm_up(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 5, "time": 1.0}) + "\n")
    with pytest.raises(ValueError, match="metrics.jsonl"):
        _module().seconds_per_step(tmp_path)
