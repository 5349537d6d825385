"""Robot model and kinematics against the JAKA references (jaka.md §3)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.kinematics import ArmKinematics, DualArmKinematics, flange_pose_mm_deg, matrix_to_rpy, rpy_to_matrix
from controller.robot_model import DEFAULT_MODEL


def _angle_diff_deg(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def test_fk_matches_real_zu5_controller_reading():
    # jaka.md §3.3: logged from a real Zu 5s (controller 1.5.14, tool 0)
    pos, rpy = flange_pose_mm_deg([-263.40, 106.91, 75.55, 89.83, -93.43, -13.41])
    np.testing.assert_allclose(pos, [-49.97, -612.25, 404.48], atol=1.0)
    assert _angle_diff_deg(rpy, [176.98, -2.80, -159.85]).max() <= 0.1


def test_fk_reference_poses():
    pos, _ = flange_pose_mm_deg([0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(pos, [798.5, 7.0, 6.6], atol=0.1)
    pos, _ = flange_pose_mm_deg([0, 90, 0, 90, 0, 0])
    assert abs(pos[2] - 1032.0) < 0.5


def test_fk_is_vectorised():
    kin = ArmKinematics(DEFAULT_MODEL.arm, DEFAULT_MODEL.tool.length)
    q = np.random.default_rng(0).uniform(-3, 3, (4, 5, 6))
    batch = kin.tcp(q)
    assert batch.shape == (4, 5, 4, 4)
    np.testing.assert_allclose(batch[2, 3], kin.tcp(q[2, 3]), atol=1e-12)


def test_rpy_round_trip():
    rpy = np.random.default_rng(1).uniform([-3, -1.5, -3], [3, 1.5, 3], (200, 3))
    np.testing.assert_allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-9)


def test_jacobian_matches_finite_differences():
    kin = ArmKinematics(DEFAULT_MODEL.arm, DEFAULT_MODEL.tool.length)
    q = np.array([0.3, 1.9, -1.7, 0.4, -1.2, 0.5])
    jac, _ = kin.jacobian(q)
    eps = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        num = (kin.tcp(q + dq)[:3, 3] - kin.tcp(q - dq)[:3, 3]) / (2 * eps)
        np.testing.assert_allclose(jac[:3, i], num, atol=1e-6)


def test_tcp_is_tool_length_along_flange_z():
    kin = ArmKinematics(DEFAULT_MODEL.arm, DEFAULT_MODEL.tool.length)
    q = np.random.default_rng(2).uniform(-2, 2, 6)
    f, t = kin.flange(q), kin.tcp(q)
    np.testing.assert_allclose(t[:3, 3] - f[:3, 3], DEFAULT_MODEL.tool.length * f[:3, 2], atol=1e-12)


def test_ik_reaches_random_reachable_targets_with_orientation():
    dual = DualArmKinematics()
    rng = np.random.default_rng(3)
    home = DEFAULT_MODEL.home_dual()[:6]
    for _ in range(10):
        q_true = home + rng.normal(0, 0.3, 6)
        t = dual.tcp("left", q_true)
        seeds = np.vstack([home, home + rng.normal(0, 0.5, (7, 6))])
        res = dual.ik("left", t[:3, 3], seeds, target_rot=t[:3, :3], iters=200)
        assert res.ok.any()
        best = res.q[res.ok][0]
        t2 = dual.tcp("left", best)
        assert np.linalg.norm(t2[:3, 3] - t[:3, 3]) < 1e-3
        assert np.allclose(t2[:3, :3], t[:3, :3], atol=2e-3)


def test_ik_axis_target_leaves_roll_free_and_respects_limits():
    dual = DualArmKinematics()
    target, axis = np.array([0.6, -0.3, 0.4]), np.array([1.0, 0.0, 0.0])
    res = dual.ik("right", target, np.tile(DEFAULT_MODEL.home_dual()[:6], (4, 1)), target_axis=axis)
    assert res.ok.any()
    q = res.q[res.ok][0]
    assert np.all(q >= DEFAULT_MODEL.arm.lower - 1e-12) and np.all(q <= DEFAULT_MODEL.arm.upper + 1e-12)
    t = dual.tcp("right", q)
    assert np.dot(t[:3, 2], axis) > np.cos(np.radians(0.1))


def test_mounting_and_joint_order():
    m = DEFAULT_MODEL
    assert m.mount("left").xyz[1] == pytest.approx(0.3) and m.mount("right").xyz[1] == pytest.approx(-0.3)
    assert m.joint_names()[0] == "left_j1" and m.joint_names()[6] == "right_j1"
    assert m.arm.max_joint_speed == pytest.approx(np.pi)
    with pytest.raises(ValueError):
        m.mount("middle")
    with pytest.raises(ValueError):
        DualArmKinematics().split(np.zeros(11))
