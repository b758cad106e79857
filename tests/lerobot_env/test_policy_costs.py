"""benchmarks/policy_costs.py whole, in the lerobot environment (skipped elsewhere): LeRobot's act and
diffusion built as lerobot-train builds them, beside VidMan's stage 2 and image BC, one round of one
step each on a tiny dataset written by vidman's writer, each in a worker process of its own."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_vidman")

from tests.helpers.lerobot_fixtures import write_tiny_dataset  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.lerobot]
ROOT = Path(__file__).resolve().parents[2]


def test_the_four_policies_are_timed_side_by_side(tmp_path):
    from vidman.models.vae import FrameTokenizer, VAEConfig

    data = write_tiny_dataset(tmp_path / "ds")
    vae = tmp_path / "vae"
    FrameTokenizer.from_config(VAEConfig(image_size=64, block_out_channels=(8, 8, 8, 8), norm_num_groups=4)).save_pretrained(vae)
    out = tmp_path / "costs.json"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
           "VIDMAN_CACHE": str(tmp_path / "cache"), "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "policy_costs.py"), str(data), "--vae", str(vae),
                        "--rounds", "1", "--steps", "1", "--warmup", "1", "--chunks", "1", "--ddpm-chunks", "1",
                        "--batch-size", "4", "--json", str(out)], env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    rec = json.loads(out.read_text())
    rows = rec["rows"]
    assert list(rows) == ["act", "diffusion", "vidman", "bc"] and list(rec["rounds"][0]) == list(rows)
    assert rows["act"]["batch_size"] == rows["diffusion"]["batch_size"] == 8 and rows["vidman"]["batch_size"] == 4
    assert set(rows["diffusion"]["chunk_s"]) == {"ddpm10", "ddpm100"}
    assert rows["diffusion"]["chunk_s"]["ddpm100"] > rows["diffusion"]["chunk_s"]["ddpm10"]  # 10x the denoising passes
    assert rows["act"]["params"] > rows["vidman"]["params"] > rows["bc"]["params"] > 0
    assert all(len(row["steps"]) == 1 and row["step_s"] > 0 for row in rows.values())
    assert rec["versions"]["lerobot"] and rec["machine"]["cpu_count"] and rec["threads"] == 1
    assert "| LeRobot `diffusion` |" in r.stdout and "at 100 DDPM steps" in r.stdout and "(1.0x)" in r.stdout
