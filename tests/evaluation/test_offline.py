"""Offline action metrics on hand-made arrays with known answers (Octo's definitions)."""

import json
import math

import numpy as np
import pytest

from vidman.evaluation import offline as om


def test_xyz_angle_known_values_and_zero_vectors():
    a = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]])
    p = np.array([[2.0, 0, 0], [0, 1, 0], [-1, 0, 0], [1, 0, 0], [0, 0, 0]])
    ang = om.xyz_angle(a, p)
    # the 1e-6 in the denominators shrinks |cos| by ~1.5e-6, i.e. ~2e-3 rad at 0 and pi (Octo's formula)
    np.testing.assert_allclose(ang[:3], [0.0, np.pi / 2, np.pi], atol=3e-3)
    assert 0 < ang[0] < 3e-3
    # zero-norm vectors: the 1e-6 guard gives cos 0 -> pi/2, no NaN
    np.testing.assert_allclose(ang[3:], [np.pi / 2, np.pi / 2], atol=1e-6)
    assert np.all(np.isfinite(ang))


def _rotated(theta):
    return np.array([np.cos(theta), np.sin(theta), 0.0])


def test_angle_threshold_is_strict():
    a = np.stack([_rotated(0.0)] * 3)
    # nudge around 0.5 rad; exactly 0.5 is only representable up to rounding, so test the test's
    # threshold on the computed angle itself too
    p = np.stack([_rotated(0.49), _rotated(0.51), _rotated(0.5)])
    acc = om.angle_accuracy(a, p)
    assert acc[0] and not acc[1]
    exact = om.xyz_angle(a[2:], p[2:])[0]
    assert not om.angle_accuracy(a[2:], p[2:], threshold=exact)[0]  # angle == threshold -> not accurate
    assert om.angle_accuracy(a[2:], p[2:], threshold=np.nextafter(exact, 1.0))[0]


def test_xyz_accuracy_length_ratio_boundaries():
    a = np.array([[1.0, 0, 0]] * 5)
    p = np.array([[0.5, 0, 0], [0.51, 0, 0], [2.0, 0, 0], [1.99, 0, 0], [1.0, 0.01, 0]])
    # |p| = 0.5|a| exactly -> fails (strict); 0.51 passes; |a| = 0.5|p| exactly -> fails; 1.99 passes
    np.testing.assert_array_equal(om.xyz_accuracy(a, p), [False, True, False, True, True])
    # direction wrong but lengths equal -> xyz fails as well
    assert not om.xyz_accuracy(np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))[0]


def test_moving_mask_strict():
    a = np.array([[0.01, 0, 0, 1], [0.0101, 0, 0, 1], [0, 0, 0, 1]])
    np.testing.assert_array_equal(om.moving_mask(a), [False, True, False])
    assert not om.moving_mask(np.array([[0.01, 0, 0]]))[0]


def test_rotation_accuracy_and_metaworld_none():
    a = np.array([[0, 0, 0, 1.0, 0, 0, 1], [0, 0, 0, 0, 1, 0, 1]])
    p = np.array([[0, 0, 0, 2.0, 0.1, 0, 1], [0, 0, 0, 1, 0, 0, 1]])
    np.testing.assert_array_equal(om.rotation_angle_accuracy(a, p), [True, False])
    mw = np.zeros((3, 4))
    assert om.rotation_angle_accuracy(mw, mw) is None
    assert om.rotation_angle_accuracy(a, p, dims=()) is None


def test_action_mse_on_normalised_values():
    an = np.array([[0.0, 0, 0, 0], [1, 1, 1, 1]])
    pn = np.array([[1.0, 2, 0, 0], [1, 1, 1, 4]])
    # step 0: 1 + 4 = 5; step 1: 9 -> mean 7 (sum over dims, mean over steps, no mask)
    assert om.action_mse(an, pn) == pytest.approx(7.0)
    assert math.isnan(om.action_mse(np.zeros((0, 4)), np.zeros((0, 4))))


def test_gripper_accuracy_conventions():
    a = np.array([[0, 0, 0, 1.0], [0, 0, 0, 0.0], [0, 0, 0, 0.5]])
    p = np.array([[0, 0, 0, 0.6], [0, 0, 0, 0.4], [0, 0, 0, 0.9]])
    # standardised gripper: threshold 0.5, strict -> 0.5 counts as closed
    np.testing.assert_array_equal(om.gripper_accuracy(a, p), [True, True, False])
    mw_a = np.array([[0, 0, 0, -1.0], [0, 0, 0, 1.0]])
    mw_p = np.array([[0, 0, 0, -0.2], [0, 0, 0, -0.1]])
    np.testing.assert_array_equal(
        om.gripper_accuracy(mw_a, mw_p, threshold=om.GRIPPER_THRESHOLD_METAWORLD), [True, False]
    )
    with pytest.raises(ValueError, match="gripper index 7"):
        om.gripper_accuracy(a, p, index=7)


def test_offline_metrics_masked_mean_over_concatenated_trajectories():
    # trajectory 1: one moving accurate step, one still step (ignored by xyz/angle)
    t1_gt = np.array([[1.0, 0, 0, 1], [0.0, 0, 0, 1]])
    t1_pr = np.array([[1.0, 0.1, 0, 1], [0.0, 5, 0, 0]])
    # trajectory 2: right direction but too long (angle ok, xyz wrong); opposite direction
    t2_gt = np.array([[0, 1.0, 0, 0], [0, 0, 1.0, 0]])
    t2_pr = np.array([[0, 3.0, 0, 0], [0, 0, -1.0, 0]])
    gt, pred = [t1_gt, t2_gt], [t1_pr, t2_pr]
    m = om.offline_metrics(gt, pred, gt, pred, rotation_dims=(3, 4, 5), gripper_index=-1, gripper_threshold=0.5)
    assert m["num_steps"] == 4 and m["num_moving"] == 3
    assert m["angle_accuracy"] == pytest.approx(2 / 3)
    assert m["xyz_accuracy"] == pytest.approx(1 / 3)
    assert m["xyz_angle_avg"] == pytest.approx(0.5)
    assert math.isnan(m["rotation_accuracy"]) and m["num_rotating"] == 0  # 4-d actions
    assert m["gripper_accuracy"] == pytest.approx(3 / 4)
    expected_mse = np.mean([0.01, 25 + 1, 4, 4])
    assert m["mse"] == pytest.approx(expected_mse)


def test_offline_metrics_empty_mask_is_nan():
    gt = np.zeros((3, 7))
    m = om.offline_metrics(gt, gt + 0.001, None, None)
    assert m["num_moving"] == 0
    assert math.isnan(m["xyz_accuracy"]) and math.isnan(m["angle_accuracy"]) and math.isnan(m["mse"])
    assert math.isnan(m["rotation_accuracy"])  # 7-d but nothing rotates
    assert m["gripper_accuracy"] == 1.0


def test_shape_mismatch_names_shapes():
    with pytest.raises(ValueError, match=r"\(2, 4\).*\(2, 3\)"):
        om.offline_metrics(np.zeros((2, 4)), np.zeros((2, 3)), None, None)


def test_save_offline_writes_nan_as_null_and_the_episode_arrays(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(6, 4))
    m = om.offline_metrics(gt, gt + 1.0, gt / 2.0, (gt + 1.0) / 2.0, rotation_dims=None, gripper_threshold=0.0)
    assert m["mse"] == pytest.approx(4 * 0.25) and math.isnan(m["rotation_accuracy"])  # 4 dims x (1/2)^2; no rotation dims
    path = om.save_offline(tmp_path / "offline.json", m, gt, gt + 1.0, ["x", "y", "z", "g"])
    loaded = json.loads(path.read_text())
    assert loaded["rotation_accuracy"] is None and loaded["num_steps"] == 6
    npz = np.load(tmp_path / "offline_episode.npz")
    assert npz["gt"].shape == (6, 4) and np.array_equal(npz["pred"], gt + 1.0)
    assert list(npz["dim_names"]) == ["x", "y", "z", "g"]
