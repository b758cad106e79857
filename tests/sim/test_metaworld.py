"""Meta-World task tables, configuration split, camera handling and orientation."""

import numpy as np
import pytest

from vidman.sim.metaworld import (
    CAMERAS, DIFFICULTY, INSTRUCTIONS, MT10, MT50, MetaWorldEnv, resolve_tasks, split_configs, upright,
)


def test_instructions_cover_every_registered_v3_task():
    import metaworld.env_dict as env_dict

    assert set(INSTRUCTIONS) == set(env_dict.ALL_V3_ENVIRONMENTS)
    assert len(MT50) == 50 and all(INSTRUCTIONS[t].strip() for t in MT50)
    assert len(set(INSTRUCTIONS.values())) == 50  # instructions tell the tasks apart
    assert MT10 == list(env_dict.MT10_V3)


def test_difficulty_groups_partition_mt50():
    assert {k: len(v) for k, v in DIFFICULTY.items()} == {"easy": 28, "medium": 11, "hard": 11}
    flat = [t for v in DIFFICULTY.values() for t in v]
    assert sorted(flat) == MT50


def test_resolve_tasks():
    assert resolve_tasks("mt10") == MT10
    assert resolve_tasks("MT50") == MT50
    assert resolve_tasks("reach-v3, push-v3") == ["reach-v3", "push-v3"]
    with pytest.raises(ValueError, match="pick-plce-v3.*pick-place-v3"):
        resolve_tasks("reach-v3,pick-plce-v3")
    with pytest.raises(ValueError, match="'reach'.*reach-v3"):
        resolve_tasks("reach")
    with pytest.raises(ValueError, match="duplicate"):
        resolve_tasks("reach-v3,reach-v3")


def test_split_configs_disjoint_deterministic_and_long_enough():
    train, evals = split_configs(0, 120, 60)
    assert len(train) == 120 and len(evals) == 60
    assert len(set(train)) == 120 and not set(train) & set(evals)
    assert all(0 <= i < 50 for _, i in train + evals)
    assert {s for s, _ in train} == {0, 1, 2}
    assert split_configs(0, 120, 60) == (train, evals)
    other_train, other_eval = split_configs(1, 120, 60)
    assert not set(other_train) & set(evals) and not set(other_eval) & (set(train) | set(evals))
    with pytest.raises(ValueError, match="-1"):
        split_configs(0, -1, 5)


def test_unknown_camera_names_it():
    with pytest.raises(ValueError, match="frontview"):
        MetaWorldEnv("reach-v3", cameras=("corner", "frontview"))


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv("pick-place-v3", cameras=CAMERAS, size=48, max_steps=20, raw_obs=True)
    yield e
    e.close()


def test_observation_format_and_episode_end(env):
    obs = env.reset((0, 3))
    assert set(obs["images"]) == set(CAMERAS)
    assert all(v.shape == (48, 48, 3) and v.dtype == np.uint8 for v in obs["images"].values())
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (4,)
    np.testing.assert_allclose(obs["state"], obs["_raw"][:4], rtol=1e-6)
    assert obs["instruction"] == INSTRUCTIONS["pick-place-v3"]
    # same configuration -> same start; another configuration -> another object placement
    again = env.reset((0, 3))["_raw"]
    np.testing.assert_array_equal(again, obs["_raw"])
    assert not np.allclose(env.reset((0, 4))["_raw"][4:7], obs["_raw"][4:7])
    done, n = False, 0
    while not done:
        _, _, success, done = env.step(np.full(4, 5.0))  # out-of-range actions are clipped, not refused
        n += 1
    assert n == 20 and not success
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4))
    env.reset((0, 3))
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.zeros(3))


def _world_height(model, data, renderer, cam: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel world z of the surface seen in the raw render (pinhole model, depth buffer) and a
    mask of pixels nearer than 3 m (drops the far-plane background)."""
    renderer.update_scene(data, camera=cam)
    depth = renderer.render().copy()  # (H, W) metres along the view axis
    cid = model.camera(cam).id
    f = (size / 2) / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    rows, cols = np.mgrid[0:size, 0:size] + 0.5
    p_cam = np.stack([(cols - size / 2) / f * depth, -(rows - size / 2) / f * depth, -depth], -1)
    world = p_cam @ data.cam_xmat[cid].reshape(3, 3).T + data.cam_xpos[cid]
    return world[..., 2], depth < 3.0


def test_images_are_upright(env):
    """In an upright side view, what is higher in the world is higher in the image: per pixel, world
    height must fall as the row index grows (table at the bottom, arm above). The raw corner renders
    fail this (they are rotated 180 degrees), the wrapper's frames pass it."""
    import mujoco

    env.reset((0, 0))
    model, data = env._sim.model, env._sim.data
    depth = mujoco.Renderer(model, 48, 48)
    depth.enable_depth_rendering()
    rows = np.broadcast_to(np.arange(48)[:, None], (48, 48))
    try:
        for cam in [c for c in ("corner", "corner2", "corner3", "corner4", "behindGripper") if c in CAMERAS]:
            z, near = _world_height(model, data, depth, cam, 48)
            z_up, near_up = upright(cam, z), upright(cam, near)
            corr = np.corrcoef(rows[near_up], z_up[near_up])[0, 1]
            assert corr < -0.5, f"{cam}: height vs row correlation {corr:.2f}; image is upside down"
            if cam.startswith("corner"):
                assert np.corrcoef(rows[near], z[near])[0, 1] > 0.3, f"raw {cam} was expected upside down"
    finally:
        depth.close()


def test_wrapper_frames_equal_oriented_renders(env):
    """The observation images are the fast renderer's frames with the orientation fix applied."""
    import mujoco

    obs = env.reset((0, 1))
    model, data = env._sim.model, env._sim.data
    ref = mujoco.Renderer(model, 48, 48)
    ref.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    ref.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    try:
        for cam in ("corner", "topview", "gripperPOV"):
            ref.update_scene(data, camera=cam)
            np.testing.assert_array_equal(obs["images"][cam], upright(cam, ref.render()))
    finally:
        ref.close()


def test_lazy_frames_render_what_is_read_the_same_pixels_and_refuse_a_moved_env():
    eager = MetaWorldEnv("push-v3", cameras=("corner", "gripperPOV"), size=32, max_steps=20)
    lazy = MetaWorldEnv("push-v3", cameras=("corner", "gripperPOV"), size=32, max_steps=20, lazy_frames=True)
    renders = []
    render = lazy.render
    lazy.render = lambda cam: renders.append(cam) or render(cam)
    try:
        a, b = eager.reset((0, 2)), lazy.reset((0, 2))
        assert isinstance(a["images"], dict) and renders == []  # nothing rendered until read
        assert set(b["images"]) == {"corner", "gripperPOV"} and "topview" not in b["images"] and renders == []
        assert "corner" in b["images"] and renders == []  # a membership test renders nothing
        act = np.array([0.3, -0.2, 0.1, 0.5], np.float32)
        for _ in range(3):  # steps whose frames nobody reads: never rendered
            a, b = eager.step(act)[0], lazy.step(act)[0]
        np.testing.assert_array_equal(b["images"]["gripperPOV"], a["images"]["gripperPOV"])
        assert renders == ["gripperPOV"]
        b["images"]["gripperPOV"]
        assert renders == ["gripperPOV"]  # read twice, rendered once
        full = dict(b["images"])
        assert renders == ["gripperPOV", "corner"]
        np.testing.assert_array_equal(full["corner"], a["images"]["corner"])
        with pytest.raises(KeyError):
            b["images"]["topview"]
        old = b
        lazy.step(act)
        np.testing.assert_array_equal(old["images"]["corner"], a["images"]["corner"])  # read before the step: kept
        stale = lazy.reset((0, 1))  # its frames unread, then the env moves on
        lazy.step(act)
        with pytest.raises(RuntimeError, match="push-v3: frame 'corner' of an earlier observation read after the environment"):
            stale["images"]["corner"]
    finally:
        eager.close()
        lazy.close()
