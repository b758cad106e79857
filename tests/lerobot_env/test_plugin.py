"""vidman's LeRobot plugin under LeRobot's own tools (run by scripts/test_env.sh lerobot; skipped
where lerobot or the plugin is not installed): registration, lerobot-train on a dataset the
official lerobot wrote, lerobot-eval in LeRobot's Meta-World environment, and the same actions
through LeRobot's processors as through vidman's own ``predict_action_chunk``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_vidman")

from tests.helpers.tiny import random_obs, tiny_bc_policy, tiny_policy  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.lerobot]
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
BIN = Path(sys.executable).parent  # this environment's lerobot-train, lerobot-eval, vidman
ATOL = 1e-5  # float32: LeRobot un-normalises with x * std + mean, vidman with x * (std + 1e-8) + mean


def _run(cmd: list[str], cwd: Path, timeout: int = 900) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd[0]} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return r.stdout + r.stderr


def _lerobot_version() -> tuple[int, int]:
    from importlib.metadata import version

    return tuple(int(v) for v in version("lerobot").split(".")[:2])


# lerobot-train's logger switch: trackio since 0.7, wandb before
NO_LOGGER = "--trackio.enable=false" if _lerobot_version() >= (0, 7) else "--wandb.enable=false"


def _tiny_vae(path: Path) -> Path:
    from vidman.models.vae import FrameTokenizer, VAEConfig

    FrameTokenizer.from_config(VAEConfig(image_size=64, block_out_channels=(8, 8, 8), norm_num_groups=4)).save_pretrained(path)
    return path


def test_plugin_is_found_by_lerobot():
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.import_utils import register_third_party_plugins

    import lerobot_policy_vidman.modeling_vidman as modeling
    import vidman  # noqa: F401  (both import into one environment)

    register_third_party_plugins()
    assert get_policy_class("vidman") is modeling.VidManPolicy
    assert get_policy_class("vidman_bc") is modeling.VidManBCPolicy


def _lerobot_batch(obs: dict, cameras) -> dict:
    """What LeRobot's environment wrapper hands the preprocessor: float [0, 1] CHW frames, the state, the task."""
    batch = {f"observation.images.{c}": torch.from_numpy(obs["images"][c]).permute(2, 0, 1).float() / 255 for c in cameras}
    batch["observation.state"] = torch.from_numpy(obs["state"])
    batch["task"] = obs["instruction"]
    return batch


@pytest.mark.parametrize("kind", ["vidman", "bc"])
def test_exported_policy_gives_vidmans_actions(tmp_path, kind):
    """The same observations, step after step: LeRobot's pipeline (preprocessor -> the plugin ->
    postprocessor) returns the chunks vidman's predict_action_chunk returns, to ATOL."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_vidman.modeling_vidman import VidManBCPolicy, VidManPolicy, export_lerobot

    policy = tiny_policy() if kind == "vidman" else tiny_bc_policy()
    run = policy.save_pretrained(tmp_path / "run" / "model").parent
    out = export_lerobot(run, tmp_path / "lerobot")
    assert (out / "config.json").is_file() and (out / "model" / "config.json").is_file() and (out / "run.json").is_file()
    cls = VidManPolicy if kind == "vidman" else VidManBCPolicy
    lr_policy = cls.from_pretrained(out)
    pre, post = make_pre_post_processors(lr_policy.config, pretrained_path=str(out))
    history = policy.new_history()
    for step in range(3):
        obs = random_obs(seed=step)
        want = policy.predict_action_chunk(obs, history)  # (h, A), vidman's own path
        got = post(lr_policy.predict_action_chunk(pre(_lerobot_batch(obs, policy.cameras))))
        np.testing.assert_allclose(got[0].numpy(), want, atol=ATOL, rtol=0)


def test_lerobot_train_on_official_fixture_then_vidman_loads_it(tmp_path):
    """lerobot-train --policy.type=vidman, from scratch on a VAE and from a vidman stage-1 run, on a
    dataset the official lerobot wrote; vidman's load_policy and LeRobot both read what it saved."""
    from vidman.models.policy import load_policy

    data = FIXTURES / "v30_multifile"
    vae = _tiny_vae(tmp_path / "vae")
    _run([str(BIN / "vidman"), "pretrain", "--data", str(data), "--vae", str(vae), "--out", str(tmp_path / "s1"),
          "--preset", "tiny", "--steps", "2", "--batch-size", "2", "--cameras", "front"], tmp_path)
    for name, source in (("scratch", f"--policy.vae={vae}"), ("stage1", f"--policy.world_model={tmp_path / 's1'}")):
        out = tmp_path / name
        log = _run([str(BIN / "lerobot-train"), "--policy.type=vidman", source, "--policy.device=cpu",
                    "--policy.push_to_hub=false", "--dataset.repo_id=local/v30_multifile", f"--dataset.root={data}",
                    "--steps=6", "--batch_size=4", "--num_workers=0", "--save_freq=6", "--log_freq=1",
                    f"--output_dir={out}", NO_LOGGER], tmp_path)
        losses = [float(part.split(":")[1]) for part in log.split() if part.startswith("loss:")]
        assert len(losses) == 6 and all(np.isfinite(losses)), log[-2000:]
        saved = out / "checkpoints" / "000006" / "pretrained_model"
        pol = load_policy(saved)  # vidman reads the LeRobot checkpoint (a vidman run directory too)
        run = json.loads((saved / "run.json").read_text())
        assert run["stage"] == "stage2" and run["data"] == [str(data.resolve())] and run["lerobot_type"] == "vidman"
        assert run["init"] == (str((tmp_path / "s1").resolve()) if name == "stage1" else None)
        assert pol.policy_type == "vidman" and pol.metadata["cameras"][0] == "front"
        cfg = json.loads((saved / "config.json").read_text())
        assert cfg["type"] == "vidman" and cfg["history"] == 2 and cfg["instructions"]
        obs = {"images": {c: np.full((32, 32, 3), 100, np.uint8) for c in pol.cameras},
               "state": np.zeros(4, np.float32), "instruction": cfg["instructions"][0]}
        assert np.isfinite(pol.predict_action_chunk(obs)).all()
    if name == "stage1":  # the stage-1 backbone was loaded: its weights are what stage 2 started from
        from vidman.models.world_model import load_world_model

        world = load_world_model(tmp_path / "s1")[0]
        assert world.cfg.window.cameras == ("front",)
    # vidman's own evaluation takes the checkpoint as a run (run.json names the dataset)
    _run([str(BIN / "vidman"), "eval", "offline", str(saved), "--episodes", "3"], tmp_path)
    assert json.loads((saved / "offline.json").read_text())


def test_lerobot_eval_runs_a_vidman_policy_in_lerobots_metaworld(tmp_path):
    """lerobot-eval --policy.path=DIR (a vidman policy exported for LeRobot) in LeRobot's own
    Meta-World environment: 2 episodes, results written."""
    pytest.importorskip("metaworld")
    from lerobot_policy_vidman.modeling_vidman import export_lerobot

    cam = "observation.image"  # LeRobot's Meta-World camera feature; vidman's camera names are free
    try:
        from lerobot.sim.integrations.metaworld import TASK_DESCRIPTIONS  # lerobot 0.7
    except ImportError:
        from lerobot.envs.metaworld import TASK_DESCRIPTIONS  # lerobot 0.6
    policy = tiny_policy(instructions=(TASK_DESCRIPTIONS["push-v3"],), wrist=())
    policy.cfg.world.window.cameras = (cam,)
    policy.cameras = policy.history_cameras = (cam,)
    policy.input_image_size = 480
    run = policy.save_pretrained(tmp_path / "run" / "model").parent
    out = export_lerobot(run, tmp_path / "lerobot")
    _run([str(BIN / "lerobot-eval"), f"--policy.path={out}", "--policy.device=cpu", "--env.type=metaworld",
          "--env.task=push-v3", "--eval.n_episodes=2", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}",
          *(["--eval.max_episode_steps=15"] if _lerobot_version() >= (0, 7) else [])], tmp_path)  # 0.6: 500 steps
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info, "lerobot-eval wrote an empty eval_info.json"
    text = json.dumps(info)
    assert "pc_success" in text or "success" in text
    shutil.rmtree(tmp_path / "eval" / "videos", ignore_errors=True)


def test_vidman_eval_scores_a_lerobot_act_trained_on_a_vidman_collection(tmp_path):
    """run.sh's path for the comparison with LeRobot's own policies: lerobot-train --policy.type=act on a vidman
    Meta-World collection, then ``python -m lerobot_policy_vidman.vidman_eval`` runs it under vidman's evaluator
    on the collection's held-out configurations (lazy frames: the adapter reads every camera on every step)."""
    pytest.importorskip("metaworld")
    data = tmp_path / "data"
    _run([str(BIN / "vidman"), "collect", "metaworld", "--tasks", "reach-v3", "--episodes-per-task", "2", "--cameras",
          "corner,gripperPOV", "--image-size", "32", "--seed", "0", "--workers", "1", "--out", str(data)], tmp_path)
    _run([str(BIN / "lerobot-train"), "--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
          "--policy.push_to_hub=false", "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
          "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.chunk_size=10", "--policy.n_action_steps=10",
          "--dataset.repo_id=local/reach", f"--dataset.root={data}", "--steps=2", "--batch_size=2", "--num_workers=0",
          "--save_freq=2", f"--output_dir={tmp_path / 'act'}", NO_LOGGER], tmp_path)
    ckpt = tmp_path / "act" / "checkpoints" / "000002" / "pretrained_model"
    out = tmp_path / "eval"
    log = _run([sys.executable, "-m", "lerobot_policy_vidman.vidman_eval", "--policy", str(ckpt), "--data", str(data),
                "--out", str(out), "--episodes-per-task", "2", "--max-steps", "12", "--videos-per-task", "1"], tmp_path)
    res = json.loads((out / "eval.json").read_text())
    assert res["settings"]["lerobot_policy"] == "ACTPolicy" and res["settings"]["cameras"] == ["corner", "gripperPOV"]
    assert len(res["episodes"]) == 2 and all(1 <= e["length"] <= 12 for e in res["episodes"])
    printed = [json.loads(line) for line in log.splitlines() if line.startswith('{"mean_success"')]
    assert printed and printed[-1]["tasks"].keys() == {"reach-v3"}
    assert list(out.rglob("*.mp4"))  # the recorded episode (every frame read)
