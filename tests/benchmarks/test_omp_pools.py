"""benchmarks/omp_pools.py: each case in its own process, timed and its context switches counted."""
import json

import pytest

from tests.helpers.benchmarks import load_benchmark


def test_cases_run_in_fresh_processes_and_report_against_the_main_thread(tmp_path, capsys):
    res = load_benchmark("omp_pools").main(["-n", "2", "--warmup", "1", "--cases", "main,worker_released",
                                            "--json", str(tmp_path / "r.json")])
    assert [r["case"] for r in res["rows"]] == ["main", "worker_released"]
    assert all(r["p50_ms"] > 0 and r["switches_per_call"] >= 0 for r in res["rows"])
    assert json.loads((tmp_path / "r.json").read_text())["rows"] == res["rows"]
    out = capsys.readouterr().out
    assert "1.00x" in out and "reproduce: python" in out


def test_an_unknown_case_is_refused(capsys):
    with pytest.raises(SystemExit):
        load_benchmark("omp_pools").main(["--cases", "main,side"])
    assert "unknown cases ['side']" in capsys.readouterr().err
