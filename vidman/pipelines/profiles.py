"""The budgets of ``vidman quickstart`` and ``vidman ablate``: which tasks, how many demos and steps.

A profile is recorded in OUT/profile.json, and a re-run under another profile is refused
(``quickstart.write_profile``). The VAE's defaults are ``VAETrainConfig``'s; stage settings a
profile leaves None take the preset's (``training.configs``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    val_every: int = 5  # every stage holds out every k-th episode of each task for offline metrics (0: none)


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


# -- the data-efficiency study (pipelines/efficiency.py) ---------------------------------------------

ARMS = ("vidman", "cotrain", "gpt", "stage2_only", "bc")  # pipelines.efficiency's module docstring says what each is
VIDEO_FREE = ("stage2_only", "bc")  # arms that see no action-free video: one run per N


def _expand(tasks: list[str]) -> list[str]:
    from vidman.sim.metaworld import resolve_tasks

    return resolve_tasks(",".join(tasks))


@dataclass
class EfficiencyConfig:
    """The study's cells, arms and budget (``vidman data-efficiency``'s flags)."""

    tasks: list[str]  # the target tasks (chosen before any VidMan run: experiments/data_efficiency/pilot.sh)
    demos: tuple[int, ...] = (3, 10)  # N: labelled demos a target task
    videos: tuple[int, ...] = (0, 100)  # M: action-free videos a target task
    arms: tuple[str, ...] = ARMS
    seeds: int = 3
    first_seed: int = 0
    others: list[str] = field(default_factory=lambda: ["mt50"])  # the other tasks whose videos stage 1 sees too
    others_per_task: int = 5  # videos of each other task
    stage1_steps: int = 1000
    stage2_steps: int = 1200
    eval_episodes: int = 30  # held-out episodes a task and seed
    shift_views: int = 8  # image augmentation of every arm (both VidMan stages and BC)
    shift_pad: int = 4
    max_steps: int = 300  # episode step limit (collection and evaluation)
    workers: int = 1  # simulator processes
    vae_steps: int = VAETrainConfig.steps  # the frame VAE's training steps

    def __post_init__(self) -> None:
        self.tasks = _expand(list(self.tasks))
        self.demos, self.videos, self.arms = tuple(self.demos), tuple(self.videos), tuple(self.arms)
        bad = [a for a in self.arms if a not in ARMS]
        if bad:
            raise InvalidInput(f"data-efficiency: unknown arms {bad}; choose from {', '.join(ARMS)}")
        if not self.demos or min(self.demos) < 1:
            raise InvalidInput(f"data-efficiency: --demos must be positive counts, got {list(self.demos)}")
        if not self.videos or min(self.videos) < 0:
            raise InvalidInput(f"data-efficiency: --videos must be counts >= 0, got {list(self.videos)}")
        self.arms = tuple(a for a in ARMS if a in self.arms)  # the order they run in: bc's budget needs vidman's run
        if "bc" in self.arms and "vidman" not in self.arms:
            raise InvalidInput("data-efficiency: the bc arm's budget is the vidman arm's wall-clock; add the vidman arm")

    def profile(self, n: int) -> Profile:
        """The ablation profile of N demos: the ablate pipeline's configs are built from it."""
        return Profile(tasks=self.tasks, pretrain_tasks=self.others, demos_per_task=n,
                       pretrain_episodes_per_task=self.others_per_task, stage1_steps=self.stage1_steps,
                       stage2_steps=self.stage2_steps, eval_episodes=self.eval_episodes, max_steps=self.max_steps,
                       shift_views=self.shift_views, shift_pad=self.shift_pad, val_every=0, vae_steps=self.vae_steps)

    def cells(self) -> list[tuple[int, int, str]]:
        """(N, M, arm) in the order they run: the video-free arms once per N (under the first M), co-training
        where there are videos, VidMan-GPT in the cells of the most videos."""
        out = []
        for n in self.demos:
            for i, m in enumerate(self.videos):
                for arm in self.arms:
                    if (arm in VIDEO_FREE and i) or (arm == "gpt" and m != max(self.videos)) or (arm == "cotrain" and not m):
                        continue
                    out.append((n, m, arm))
        return out
