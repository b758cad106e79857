"""The budgets of ``vidman quickstart`` and ``vidman ablate``: which tasks, how many demos and steps.

A profile is recorded in OUT/profile.json, and a re-run under another profile is refused
(``quickstart.write_profile``). The VAE's defaults are ``VAETrainConfig``'s; stage settings a
profile leaves None take the preset's (``training.configs``).
"""

from __future__ import annotations

from dataclasses import dataclass

from vidman.errors import InvalidInput
from vidman.training.configs import VAETrainConfig, ShiftedViews


@dataclass
class Profile(ShiftedViews):
    tasks: list[str]  # target tasks: stage-2 demos and closed-loop evaluation
    pretrain_tasks: list[str]  # extra tasks whose videos only stage 1 sees (pretraining on more than the target)
    demos_per_task: int  # scripted demos per target task (low-data regime)
    pretrain_episodes_per_task: int  # video episodes per extra task
    stage1_steps: int  # video-pretraining optimizer steps
    stage2_steps: int  # action fine-tuning optimizer steps
    eval_episodes: int  # held-out closed-loop episodes per task
    preset: str = "tiny"  # model/optimisation preset (vidman.training.presets)
    size: int = 64  # rendered frame size (the tiny preset's image size)
    cameras: tuple[str, ...] = ("corner",)  # video cameras (stage 1 and 2)
    wrist_cameras: tuple[str, ...] = ("gripperPOV",)  # stage-2-only cameras
    vae_steps: int = VAETrainConfig.steps  # VAE training steps (VAETrainConfig: the one default of every entry point)
    vae_batch_size: int = VAETrainConfig.batch_size  # VAE batch
    vae_lr: float = VAETrainConfig.lr  # VAE AdamW peak LR
    batch_size: int = 32  # per-step batch
    max_steps: int = 300  # episode step limit (closed loop and collection)
    seed: int = 0  # one seed for data, training and evaluation
    stage1_prediction_type: str | None = None  # None: the preset's (vidman.training.presets)
    stage1_residual: bool | None = None  # None: the preset's
    shift_views: int = 0  # image augmentation of stage 2 and of BC alike (Stage2Config / BCTrainConfig.shift_views)
    shift_pad: int = 4  # the most pixels a shifted view moves each way


MT10_EXTRA = ["reach-v3", "pick-place-v3", "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3",
              "window-open-v3", "window-close-v3"]

PROFILES: dict[str, Profile] = {
    # a minute or two: only proves the pipeline runs (used by the slow end-to-end test)
    "smoke": Profile(tasks=["drawer-close-v3"], pretrain_tasks=["drawer-open-v3"], demos_per_task=3,
                     pretrain_episodes_per_task=2, stage1_steps=20, stage2_steps=20, eval_episodes=2, vae_steps=30,
                     batch_size=8, max_steps=150),
    # the README's main job: ~30 minutes on 2 CPU cores
    "quick": Profile(tasks=["door-open-v3", "drawer-open-v3", "push-v3"], pretrain_tasks=MT10_EXTRA,
                     demos_per_task=15, pretrain_episodes_per_task=8, stage1_steps=1000, stage2_steps=1200,
                     eval_episodes=10),
    # a few hours on a CPU: more tasks, more steps
    "full": Profile(tasks=["door-open-v3", "drawer-open-v3", "push-v3", "pick-place-v3", "window-open-v3"],
                    pretrain_tasks=MT10_EXTRA, demos_per_task=25, pretrain_episodes_per_task=25,
                    stage1_steps=8000, stage2_steps=8000, eval_episodes=25, max_steps=500, vae_steps=4000),
    # a GPU: MT10 targets, all of MT50 as pretraining video, the small preset at 128 px
    "gpu": Profile(tasks=["mt10"], pretrain_tasks=["mt50"], demos_per_task=25, pretrain_episodes_per_task=25,
                   stage1_steps=30000, stage2_steps=30000, eval_episodes=50, preset="small", size=128,
                   batch_size=64, max_steps=500, vae_steps=4000),
}


def profile(name: str) -> Profile:
    if name not in PROFILES:
        raise InvalidInput(f"unknown budget {name!r}; choose one of {sorted(PROFILES)}")
    return PROFILES[name]


# -- profiles ------------------------------------------------------------------------------------

ABLATE_PROFILES: dict[str, Profile] = {
    # The default: hard target tasks with reliable scripted experts (docs/METHOD.md section 7), 10 demos
    # each (8 train, 2 held out), stage 1 also on videos of every other MT50 task. Several hours on 2 CPU cores.
    "ablate": Profile(tasks=["pick-place-v3", "push-v3", "peg-insert-side-v3", "door-open-v3"], pretrain_tasks=["mt50"],
                      demos_per_task=10, pretrain_episodes_per_task=5, stage1_steps=3000, stage2_steps=2000,
                      eval_episodes=10, vae_steps=1500, max_steps=300),
    # ~3.5 hours of one CPU core (212 min recorded; OMP_NUM_THREADS=1 --workers 1, two processes on
    # disjoint --variants halve the wall time): every variant at a small budget on the
    # quickstart's data (same tasks, demos and videos, so a quickstart run's collection phases can be
    # reused; the VAE is the 800-step one of the recorded run, 26.4 dB, not the quickstart's 2000-step one).
    # Short stage 1 (300 steps) and stage 2 (400 steps), 5 held-out episodes per task: a smoke-level
    # estimate of each axis, not a replication (docs/results/README.md). Stage 1 is the paper's
    # epsilon-prediction, as in the recorded run.
    "ablate-cpu": Profile(tasks=["door-open-v3", "drawer-open-v3", "push-v3"], pretrain_tasks=MT10_EXTRA,
                          demos_per_task=15, pretrain_episodes_per_task=8, stage1_steps=300, stage2_steps=400,
                          eval_episodes=5, vae_steps=800, stage1_prediction_type="epsilon", stage1_residual=False),
    # Minutes: proves the wiring end to end, numbers mean nothing.
    "ablate-smoke": Profile(tasks=["drawer-close-v3"], pretrain_tasks=["drawer-open-v3"], demos_per_task=5,
                            pretrain_episodes_per_task=2, stage1_steps=20, stage2_steps=20, eval_episodes=2,
                            vae_steps=30, batch_size=8, max_steps=120),
    # A GPU: MT10 targets in the low-data regime, all of MT50 as video, the small preset at 128 px.
    "ablate-gpu": Profile(tasks=["mt10"], pretrain_tasks=["mt50"], demos_per_task=10, pretrain_episodes_per_task=25,
                          stage1_steps=30000, stage2_steps=20000, eval_episodes=25, preset="small", size=128,
                          batch_size=64, max_steps=500),
}


def ablate_profile(name: str) -> Profile:
    """An ablation profile by name (the quickstart's profiles are accepted too)."""
    if name in ABLATE_PROFILES:
        return ABLATE_PROFILES[name]
    if name in PROFILES:
        return PROFILES[name]
    raise InvalidInput(f"unknown budget {name!r}; choose one of {sorted(ABLATE_PROFILES) + sorted(PROFILES)}")
