"""Meta-World v3: task names, instructions, task sets, and the one observation wrapper.

`MetaWorldEnv` is used by scripted-expert collection *and* closed-loop evaluation, so a policy sees
exactly the observations it was trained on (docs/DESIGN.md "Observation format"):
upright RGB images per camera, ``state = obs[0:4]`` (hand xyz + gripper opening; wider state leaks
object and goal positions, docs/METHOD.md section 7) and the task's instruction.

Configurations: ``gym.make("Meta-World/MT1", env_name=task, seed=config_seed).tasks`` holds 50
configurations (object/goal placements) per config seed; a configuration is addressed as
``(config_seed, config_index)``. ``reset(seed=...)`` is ignored by Meta-World, so configurations are
always chosen explicitly and training / evaluation configurations come from disjoint seed ranges.
"""

from __future__ import annotations

import atexit
import difflib
import warnings
import os
from collections.abc import Mapping

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

import numpy as np

from vidman.errors import InvalidInput

def _metaworld_cameras() -> tuple[str, ...]:
    """The cameras of the installed Meta-World: 3.1 added corner4 (3.0.0 is what lerobot[metaworld] pins)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major_minor = tuple(int(v) for v in version("metaworld").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        major_minor = (3, 1)
    corners = ("corner", "corner2", "corner3", "corner4") if major_minor >= (3, 1) else ("corner", "corner2", "corner3")
    return (*corners, "topview", "behindGripper", "gripperPOV")


CAMERAS = _metaworld_cameras()
# MuJoCo renders these with the world upside down; img[::-1, ::-1] makes the table sit at the bottom.
ROTATED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
CONFIGS_PER_SEED = 50  # metaworld's _N_GOALS: configurations generated per MT1 seed
EVAL_SEED_OFFSET = 1_000_000  # evaluation config seeds live in [seed + 1e6, ...), training below

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the basket",
    "bin-picking-v3": "pick up the puck from one bin and place it into the other bin",
    "box-close-v3": "pick up the lid and place it on the box to close it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top, reaching past the wall",
    "button-press-v3": "press the button from the front",
    "button-press-wall-v3": "press the button from the front, reaching past the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug out from under the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut up off the peg",
    "door-close-v3": "close the door by pushing it shut",
    "door-lock-v3": "lock the door by turning the lock down",
    "door-open-v3": "open the door by pulling its handle",
    "door-unlock-v3": "unlock the door by turning the lock",
    "hand-insert-v3": "insert the gripper into the hole in the table",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "turn the faucet handle counter-clockwise to open it",
    "faucet-close-v3": "turn the faucet handle clockwise to close it",
    "hammer-v3": "pick up the hammer and hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the goal",
    "plate-slide-side-v3": "slide the plate sideways into the goal",
    "plate-slide-back-v3": "slide the plate back out of the goal",
    "plate-slide-back-side-v3": "slide the plate back sideways out of the goal",
    "peg-insert-side-v3": "pick up the peg and insert it sideways into the hole",
    "peg-unplug-side-v3": "pull the peg out of the hole sideways",
    "soccer-v3": "push the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and use it to push the bottle to the goal",
    "stick-pull-v3": "grasp the stick and use it to pull the bottle to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

MT50: list[str] = sorted(INSTRUCTIONS)
# metaworld.env_dict.MT10_V3, in its order.
MT10: list[str] = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
]  # fmt: skip

# Difficulty groups of the published image-based MT50 tables (GR-1, VPP: Easy 28 / Middle 11 /
# Hard 11). Source: Seo et al. 2022, "Masked World Models for Visual Control" (CoRL), appendix
# task categorisation (easy / medium / hard / very hard); "hard" here = their hard + very hard.
_EASY = (
    "button-press button-press-topdown button-press-topdown-wall button-press-wall coffee-button "
    "dial-turn door-close door-lock door-open door-unlock drawer-close drawer-open faucet-close "
    "faucet-open handle-press handle-press-side handle-pull handle-pull-side lever-pull plate-slide "
    "plate-slide-back plate-slide-back-side plate-slide-side reach reach-wall window-close "
    "window-open peg-unplug-side"
)
_MEDIUM = (
    "basketball bin-picking box-close coffee-pull coffee-push hammer peg-insert-side push-wall "
    "soccer sweep sweep-into"
)
_HARD = (
    "assembly hand-insert pick-out-of-hole pick-place push push-back "  # MWM "hard"
    "shelf-place disassemble stick-pull stick-push pick-place-wall"  # MWM "very hard"
)
DIFFICULTY: dict[str, list[str]] = {
    group: [f"{name}-v3" for name in names.split()]
    for group, names in (("easy", _EASY), ("medium", _MEDIUM), ("hard", _HARD))
}


def resolve_tasks(spec: str | list[str]) -> list[str]:
    """ "mt10" | "mt50" | "easy"/"medium"/"hard" | "a,b,c" (or a list) -> task names; unknown raises."""
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key in ("mt10", "mt50"):
            return list(MT10 if key == "mt10" else MT50)
        if key in DIFFICULTY:
            return list(DIFFICULTY[key])
        names = [s.strip() for s in spec.split(",") if s.strip()]
    else:
        names = list(spec)
    if not names:
        raise InvalidInput(f"no Meta-World task in {spec!r}")
    for name in names:
        if name not in INSTRUCTIONS:
            close = difflib.get_close_matches(name, MT50, n=3, cutoff=0.5)
            if not close and f"{name}-v3" in INSTRUCTIONS:
                close = [f"{name}-v3"]
            raise InvalidInput(f"unknown Meta-World task {name!r}; close matches: {close or 'none'}")
    if len(set(names)) != len(names):
        raise InvalidInput(f"duplicate task in {names}")
    return names


def split_configs(seed: int, n_train: int, n_eval: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Disjoint (config_seed, config_index) lists: training from seeds seed*1000 + k, eval from
    EVAL_SEED_OFFSET + seed*1000 + k, 50 configurations per config seed, in order."""
    if n_train < 0 or n_eval < 0:
        raise ValueError(f"split_configs needs n_train, n_eval >= 0, got {n_train}, {n_eval}")
    if seed < 0 or seed >= 1000:
        raise ValueError(f"split_configs seed must be in [0, 1000) so seed ranges stay disjoint, got {seed}")

    def block(base: int, n: int) -> list[tuple[int, int]]:
        return [(base + i // CONFIGS_PER_SEED, i % CONFIGS_PER_SEED) for i in range(n)]

    return block(seed * 1000, n_train), block(EVAL_SEED_OFFSET + seed * 1000, n_eval)


def upright(camera: str, frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) raw MuJoCo frame -> the same frame upright (corner* cameras are rotated 180 deg)."""
    return np.ascontiguousarray(frame[::-1, ::-1]) if camera in ROTATED_CAMERAS else frame


class Frames(Mapping):
    """An observation's images, camera -> (H, W, 3) uint8, each rendered when first read.

    A policy that predicts every few steps reads few frames, and rendering is most of a rollout's
    simulator time. A frame is a pure function of the simulator state (docs/guide/reliability.md), so
    rendering it later gives the same pixels, as long as the state has not moved: reading a frame after
    the environment stepped or reset is an error, not the new state's frame. ``dict(frames)`` renders all."""

    def __init__(self, env: MetaWorldEnv) -> None:
        self._env, self._version, self._frames = env, env._version, {}

    def __getitem__(self, camera: str) -> np.ndarray:
        if camera not in self._frames:
            if camera not in self._env.cameras:
                raise KeyError(camera)
            if self._env._version != self._version:
                raise RuntimeError(f"{self._env.task}: frame {camera!r} of an earlier observation read after the environment "
                                   "moved on; read (or copy) an observation's images before the next step or reset")
            self._frames[camera] = self._env.render(camera)
        return self._frames[camera]

    def __contains__(self, camera: object) -> bool:  # without rendering (Mapping's default reads the frame)
        return camera in self._env.cameras

    def __iter__(self):
        return iter(self._env.cameras)

    def __len__(self) -> int:
        return len(self._env.cameras)

    def __repr__(self) -> str:
        return f"Frames({list(self._env.cameras)}, rendered={list(self._frames)})"


class MetaWorldEnv:
    """One Meta-World task with fast offscreen rendering and vidman's observation dict.

    reset(config) -> obs; step(action) -> (obs, reward, success, done); expert_action() -> (4,).
    With ``raw_obs=True`` the obs dict also carries ``"_raw"`` (39,) for the scripted expert only.
    With ``lazy_frames=True`` its images are ``Frames``, rendered when read and readable only until the
    next step (closed-loop rollouts, whose policies read few frames); otherwise a dict rendered at once.
    """

    def __init__(
        self,
        task: str,
        cameras: tuple[str, ...] | list[str] = ("corner",),
        size: int = 64,
        max_steps: int = 500,
        raw_obs: bool = False,
        fast_render: bool = True,
        lazy_frames: bool = False,
    ) -> None:
        resolve_tasks([task])
        self.check_settings(cameras, size, max_steps)
        self.cameras = tuple(cameras)
        self.task, self.size, self.max_steps, self.raw_obs = task, size, max_steps, raw_obs
        self.lazy_frames = lazy_frames
        self.instruction = INSTRUCTIONS[task]
        self._env = self._make(0)
        self._tasks: dict[int, list] = {0: list(self._env.get_wrapper_attr("tasks"))}  # seed -> 50 Tasks
        self._env.unwrapped.set_task(self._tasks[0][0])
        self._sim = self._env.unwrapped  # the raw SawyerXYZEnv: set_task / reset / step
        self._renderer = self._make_renderer(fast_render)
        self._raw: np.ndarray | None = None
        self._policy = None
        self._t = 0
        self._version = 0  # bumped by every reset and step: an earlier observation's unread frames are stale

    @staticmethod
    def check_settings(cameras: tuple[str, ...] | list[str], size: int, max_steps: int) -> None:
        """Raise ValueError naming an unknown camera, an odd/small image size or a bad horizon."""
        bad = [c for c in cameras if c not in CAMERAS]
        if bad or not cameras or isinstance(cameras, str):
            raise InvalidInput(f"unknown camera(s) {bad or cameras!r}; Meta-World cameras: {list(CAMERAS)}")
        if size < 8 or size % 2:
            raise InvalidInput(f"image size must be even and >= 8 (H.264 yuv420p), got {size}")
        if not 1 <= max_steps <= 500:
            raise InvalidInput(f"max_steps must be in [1, 500] (Meta-World's horizon), got {max_steps}")

    # ---------------------------------------------------------------- construction
    def _make(self, config_seed: int):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* ids)

        env = gym.make("Meta-World/MT1", env_name=self.task, seed=config_seed, disable_env_checker=True)
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        return env

    def _configs(self, config_seed: int) -> list:
        """The 50 configurations of a config seed. Only the Task list is cached: one simulator serves
        every seed (set_task replaces the whole placement; reset draws nothing from the env's rng)."""
        if config_seed not in self._tasks:
            env = self._make(config_seed)
            self._tasks[config_seed] = list(env.get_wrapper_attr("tasks"))
            env.close()
        return self._tasks[config_seed]

    def _make_renderer(self, fast: bool):
        import mujoco

        model = self._sim.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.size)
        if fast:
            model.vis.quality.offsamples = 0  # no multisampling: ~10x faster with llvmpipe
        renderer = mujoco.Renderer(model, self.size, self.size)
        if fast:
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return renderer

    # ---------------------------------------------------------------- episode API
    def render(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 upright RGB frame of the current simulator state."""
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; Meta-World cameras: {list(CAMERAS)}")
        self._renderer.update_scene(self._sim.data, camera=camera)
        return upright(camera, self._renderer.render())

    def _obs(self) -> dict:
        self._version += 1
        obs = {
            "images": Frames(self) if self.lazy_frames else {c: self.render(c) for c in self.cameras},
            "state": self._raw[0:4].astype(np.float32),  # hand xyz + gripper opening only
            "instruction": self.instruction,
        }
        if self.raw_obs:
            obs["_raw"] = self._raw.copy()
        return obs

    def reset(self, config: tuple[int, int]) -> dict:
        config_seed, index = (int(v) for v in config)
        if not 0 <= index < CONFIGS_PER_SEED:
            raise ValueError(f"config index must be in [0, {CONFIGS_PER_SEED}), got {index} in {config}")
        self._sim.set_task(self._configs(config_seed)[index])
        raw, _ = self._sim.reset()
        self._raw, self._t = np.asarray(raw, dtype=np.float64), 0
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool]:
        if self._raw is None:
            raise RuntimeError("MetaWorldEnv.step called before reset(config)")
        if self._t >= self.max_steps:
            raise RuntimeError(f"episode already ended after {self._t} steps; call reset(config)")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (4,) or not np.all(np.isfinite(action)):
            raise ValueError(f"Meta-World action must be 4 finite floats, got {action!r}")
        raw, reward, _, _, info = self._sim.step(np.clip(action, -1.0, 1.0))
        self._raw, self._t = np.asarray(raw, dtype=np.float64), self._t + 1
        success = bool(info["success"])
        return self._obs(), float(reward), success, success or self._t >= self.max_steps

    def expert_action(self) -> np.ndarray:
        """(4,) scripted-expert action for the latest raw observation (unclipped, as the expert says)."""
        if self._raw is None:
            raise RuntimeError("MetaWorldEnv.expert_action called before reset(config)")
        return expert_action(self.task, self._raw)

    @property
    def steps(self) -> int:
        return self._t

    def close(self) -> None:
        # Free the GL context explicitly: letting __del__ do it at interpreter exit raises EGL errors.
        self._version = getattr(self, "_version", 0) + 1  # no frame is rendered after this
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_CACHED: dict = {}


def cached_env(task: str, cameras: tuple[str, ...], size: int, max_steps: int, raw_obs: bool = False,
               lazy_frames: bool = False) -> MetaWorldEnv:
    """A process-wide env, rebuilt only when the task or settings change (workers see tasks in order)."""
    key = (task, tuple(cameras), size, max_steps, raw_obs, lazy_frames)
    if _CACHED.get("key") != key:
        if "env" in _CACHED:
            _CACHED.pop("env").close()
        _CACHED.update(key=key, env=MetaWorldEnv(task, cameras, size, max_steps, raw_obs=raw_obs, lazy_frames=lazy_frames))
        if not _CACHED.get("atexit"):
            # Registered after mujoco.egl's own atexit hook, so it runs first (LIFO) while EGL is alive.
            atexit.register(close_cached_env)
            _CACHED["atexit"] = True
    return _CACHED["env"]


def close_cached_env() -> None:
    """Close the process-wide env (frees its GL context before interpreter exit)."""
    if "env" in _CACHED:
        _CACHED.pop("env").close()
        _CACHED.pop("key", None)


_EXPERTS: dict[str, object] = {}


def expert_action(task: str, raw_obs: np.ndarray) -> np.ndarray:
    """metaworld.policies.ENV_POLICY_MAP[task] on a (39,) raw observation -> (4,) float32."""
    if task not in _EXPERTS:
        from metaworld.policies import ENV_POLICY_MAP

        _EXPERTS[task] = ENV_POLICY_MAP[task]()
    with warnings.catch_warnings():  # experts routinely exceed [-1, 1]; callers clip
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        return np.asarray(_EXPERTS[task].get_action(raw_obs), dtype=np.float32)
