"""benchmarks/serve_latency.py runs end to end on the synthetic policy and reports consistent numbers."""

from __future__ import annotations

import json

import pytest

from tests.helpers.benchmarks import load_benchmark

pytestmark = pytest.mark.timeout(60)


def test_serve_latency_fake(tmp_path, capsys):
    mod = load_benchmark("serve_latency")
    out = tmp_path / "lat.json"
    result = mod.main(["--fake", "-n", "8", "--warmup", "2", "--image-size", "32", "--json", str(out)])
    assert json.loads(out.read_text()) == result
    assert result["cameras"] == {"corner": [32, 32, 3], "gripperPOV": [32, 32, 3]}
    for key in ("in_process", "round_trip", "server_infer"):
        assert result[key]["p50_ms"] > 0 and result[key]["p99_ms"] >= result[key]["p50_ms"]
    overhead = result["round_trip"]["p50_ms"] - result["in_process"]["p50_ms"]
    assert result["overhead"]["p50_ms"] == pytest.approx(overhead)
    ratio = result["round_trip"]["p50_ms"] / result["in_process"]["p50_ms"]
    assert result["ratio"]["round_trip_p50"] == pytest.approx(ratio)
    assert "caller_pool" not in result  # a numpy policy has no OpenMP pool to keep
    text = capsys.readouterr().out
    assert "protocol overhead" in text and "served / in-process" in text and "reproduce: python" in text and "--fake" in text
    with pytest.raises(SystemExit):
        mod.main([])  # neither RUN_DIR nor --fake
