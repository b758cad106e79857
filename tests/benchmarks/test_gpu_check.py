"""benchmarks/gpu_check.py on a machine without CUDA: the tiny preset, labelled, JSON, exit 0."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_check_runs_the_tiny_preset_on_a_cpu_and_says_so(tmp_path):
    out = tmp_path / "check.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--out", str(out), "--steps", "1",
                        "--calls", "2", "--batch-size", "2"], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "CPU ONLY: tiny preset" in r.stdout
    rep = json.loads(out.read_text())
    assert rep["preset"] == "tiny" and "CPU ONLY" in rep["label"]
    assert rep["stage1"]["samples_per_s"] > 0 and rep["stage1_compiled"]["compile"] is True
    assert rep["stage2"]["samples_per_s"] > 0
    assert [r["method"] for r in rep["latency"]] == ["ddim-5", "ddim-10", "video+act"]
    assert [r["preset"] for r in rep["ratio"]] == ["tiny", "small"] and all(r["ratio"] > 1 for r in rep["ratio"])
