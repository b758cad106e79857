"""benchmarks/stage2_profile.py: its op-group shares and its GELU forms (the profile itself is a benchmark run)."""
import types

import pytest

from tests.helpers.benchmarks import load_benchmark


def _module():
    return load_benchmark("stage2_profile")


def test_shares_group_the_self_times_and_sum_to_one():
    ev = [types.SimpleNamespace(key=k, self_cpu_time_total=t) for k, t in
          [("aten::copy_", 2e6), ("aten::mm", 3e6), ("aten::bmm", 1e6), ("aten::gelu", 1e6), ("aten::weird", 3e6)]]
    share, seconds = _module().shares(ev)
    assert seconds == pytest.approx(10.0)
    assert share["copies (casts, layout)"] == pytest.approx(0.2) and share["matmuls"] == pytest.approx(0.4)
    assert share["GELU (tanh form)"] == pytest.approx(0.1) and share["other"] == pytest.approx(0.3)
    assert sum(share.values()) == pytest.approx(1.0)


def test_gelu_forms_time_both_forms():
    forms = _module().gelu_forms((2, 8), repeats=3)
    assert set(forms) == {"tanh (the presets')", "erf (exact)"} and all(v > 0 for v in forms.values())


def test_the_setup_is_the_step_benchmarks_own():
    net, source, cfg = load_benchmark("stage2_step").setup(3, 4)
    assert (cfg.steps, cfg.batch_size) == (3, 4) and len(list(net.trainable_parameters())) > 0
