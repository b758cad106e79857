"""End to end through the CLI, as a user with their own LeRobot dataset would run it: dataset info,
train-vae, pretrain, finetune, eval offline, then serve the policy and query it over websocket.
The dataset is the official-lerobot fixture: a video camera ``observation.image`` and a PNG wrist
camera ``observation.wrist`` (48x64), 8-D state, 7-D actions, three tasks."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vidman.cli import main

FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot" / "v30_image_wrist"


@pytest.mark.slow
def test_own_dataset_from_train_vae_to_serving(tmp_path, capsys):
    ds = Path(shutil.copytree(FIXTURE, tmp_path / "ds"))
    assert main(["dataset", "info", str(ds)]) == 0
    assert "image            observation.image  video 48x64" in capsys.readouterr().out
    assert main(["train-vae", "--data", str(ds), "--steps", "10", "--batch-size", "8"]) == 0
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    assert main(["pretrain", "--data", str(ds), "--out", str(s1), "--cameras", "image", "--interval", "2",
                 "--steps", "4", "--batch-size", "4"]) == 0
    assert main(["finetune", "--data", str(ds), "--out", str(s2), "--init", str(s1), "--wrist-cameras",
                 "observation.wrist", "--chunk", "4", "--steps", "4", "--batch-size", "4"]) == 0
    capsys.readouterr()
    assert main(["eval", "offline", str(s2)]) == 0
    off = json.loads(capsys.readouterr().out)
    assert off["windows"] > 0 and np.isfinite(off["mse"])

    # bad inputs fail with one line naming the file and the key
    assert main(["pretrain", "--data", str(ds), "--out", str(tmp_path / "bad"), "--cameras", "top", "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "ds/meta/info.json: no camera 'top'. Cameras here: image (observation.image), wrist (observation.wrist)" in err
    assert main(["pretrain", "--data", str(ds), "--out", str(tmp_path / "bad"), "--cameras", "action", "--steps", "1"]) == 2
    assert "feature 'action' has dtype 'float32'; a camera must be one of" in capsys.readouterr().err

    from vidman.models.vidman import VidManPolicy
    from vidman.serving.client import Client
    from vidman.serving.server import ServerThread

    policy = VidManPolicy.from_pretrained(s2 / "model")
    rng = np.random.default_rng(0)
    # cameras keep the names they were trained under: "image" (short name), "observation.wrist" (full key)
    obs = {"images": {c: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for c in ("image", "observation.wrist")},
           "state": np.zeros(8, np.float32), "instruction": "push the button"}
    with ServerThread(policy) as st, Client(st.uri) as client:
        assert client.metadata["image_size"] == [48, 64] and client.metadata["action_dim"] == 7
        chunk = client.predict_action_chunk(obs)
    assert chunk.shape == (4, 7) and np.isfinite(chunk).all()
