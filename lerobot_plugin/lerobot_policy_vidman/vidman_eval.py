"""Any LeRobot policy directory (act, diffusion, vidman, ...) under vidman's Meta-World evaluator, on the
held-out configurations of a vidman collection, so LeRobot's own policies and vidman's are scored by
one evaluator on the same episodes::

    python -m lerobot_policy_vidman.vidman_eval --policy DIR --data DATASET --out OUT [--seed 0]

DIR is what lerobot-train saved (``.../checkpoints/NNNNNN/pretrained_model``); DATASET the vidman
Meta-World collection the policy was trained on (its ``meta/vidman_collection.json`` names the tasks,
cameras, frame size and held-out configurations). Writes OUT/eval.json as ``vidman eval metaworld`` does.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import torch

from .configuration_vidman import IMAGE_PREFIX, camera_feature


class LeRobotPolicyForVidman:
    """A LeRobot policy with its processors, behind vidman's evaluator interface (``reset``,
    ``select_action(obs)`` on vidman's observation format: uint8 HWC frames by camera, the state,
    the instruction)."""

    def __init__(self, path: str | Path, device: str = "cpu"):
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        path = str(path)
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.pretrained_path, cfg.device = Path(path), device
        self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=path)
        self.cameras = tuple(k.removeprefix(IMAGE_PREFIX) for k in cfg.image_features)
        self.has_state = cfg.robot_state_feature is not None

    def reset(self) -> None:
        self.policy.reset()

    def select_action(self, obs: dict) -> np.ndarray:
        batch = {camera_feature(c): torch.from_numpy(np.ascontiguousarray(obs["images"][c])).permute(2, 0, 1).float() / 255
                 for c in self.cameras}
        if self.has_state:
            batch["observation.state"] = torch.from_numpy(np.asarray(obs["state"], dtype=np.float32))
        batch["task"] = obs["instruction"]
        with torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(batch)))
        return action[0].float().cpu().numpy()


def main(argv: list[str] | None = None) -> dict:
    from vidman.evaluation.closed_loop import evaluate_metaworld
    from vidman.sim.collect import read_collection

    ap = argparse.ArgumentParser(prog="python -m lerobot_policy_vidman.vidman_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="a LeRobot policy directory (config.json, model.safetensors, processors)")
    ap.add_argument("--data", required=True, help="the vidman Meta-World collection it was trained on")
    ap.add_argument("--out", required=True, help="where eval.json (and videos) go")
    ap.add_argument("--episodes-per-task", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="the evaluation seed (vidman's runs use their training seed)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--videos-per-task", type=int, default=1)
    a = ap.parse_args(argv)
    collection = read_collection(a.data)
    probe = LeRobotPolicyForVidman(a.policy)
    res = evaluate_metaworld(functools.partial(LeRobotPolicyForVidman, a.policy), collection["tasks"], a.episodes_per_task,
                             cameras=probe.cameras, size=int(collection.get("size", 64)), seed=a.seed, out_dir=a.out,
                             workers=a.workers, max_steps=a.max_steps, collection_meta=a.data,
                             videos_per_task=a.videos_per_task,
                             policy_settings={"lerobot_policy": type(probe.policy).__name__})
    print(json.dumps({"mean_success": res["mean_success"],
                      "tasks": {t: v["success_rate"] for t, v in res["tasks"].items()}}))
    return res


if __name__ == "__main__":
    main()
