"""VidMan-GPT end to end through the command line on a tiny LeRobot dataset: ``vidman pretrain --backbone
gpt``, then ``vidman finetune --init`` (which reads the backbone from the stage-1 run), then the policy
and the stage-1 model in use."""
import json

import numpy as np
import pytest

from vidman.cli import main
from vidman.training.configs import VAETrainConfig
from vidman.training.vae import train_vae_on_dataset

from tests.helpers.lerobot_fixtures import write_tiny_dataset
from tests.helpers.tiny import random_obs


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = write_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")
    vae = tmp_path_factory.mktemp("vae") / "vae"
    train_vae_on_dataset(str(root), str(vae), VAETrainConfig.resolve(steps=2, batch_size=4), progress=False)
    return str(root), str(vae)


def test_pretrain_backbone_gpt_then_finetune_then_act(data, tmp_path, capsys):
    from vidman.evaluation.runs import PredictConfig, predict_video
    from vidman.models.gpt import GPTWorldModel
    from vidman.models.policy import load_policy
    from vidman.models.world_model import load_world_model

    root, vae = data
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    assert main(["pretrain", "--data", root, "--out", str(s1), "--vae", vae, "--backbone", "gpt",
                 "--steps", "2", "--batch-size", "4"]) == 0
    world = json.loads((s1 / "run.json").read_text())["config"]["world"]
    assert world["gpt"]["mlp_ratio"] > 4 and world["stdit"]["depth"] == 4  # the tiny preset's shape
    model, *_ = load_world_model(s1)
    assert isinstance(model, GPTWorldModel)
    pred = predict_video(str(s1), root, PredictConfig(samples=2, steps=1))  # the autoregressive rollout, scored as STDiT's
    assert pred["psnr"] is not None and pred["latent_mse"] >= 0
    assert main(["finetune", "--data", root, "--out", str(s2), "--init", str(s1), "--steps", "2", "--batch-size", "4",
                 "--wrist-cameras", "gripperPOV"]) == 0
    policy = load_policy(s2 / "model")
    assert isinstance(policy.net.world, GPTWorldModel)
    chunk = policy.predict_action_chunk(random_obs(size=32, instruction="pick up the block"))
    assert chunk.shape == (policy.cfg.world.window.chunk, 4) and np.isfinite(chunk).all()
    capsys.readouterr()
    # an STDiT-only stage-2 setting on this backbone is one line naming it
    assert main(["finetune", "--data", root, "--out", str(tmp_path / "bad"), "--init", str(s1), "--steps", "1",
                 "--variant", "no_adapter"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "VidMan-GPT" in err[0] and "no_adapter" in err[0]
