"""Looks taken ahead (controller/lookahead.py) and whether an arm hides the truss (controller/view.py)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from controller.camera_model import Intrinsics, look_at
from controller.harvester import Attempt, Harvester
from controller.kinematics import DualArmKinematics
from controller.lookahead import LookAhead
from controller.pregrasp import solve_pregrasp
from controller.safety import SafetyLimits
from controller.view import arm_hides

KIN = DualArmKinematics()
HOME = KIN.model.home_dual()
CAM = look_at(np.array([0.15, 0.0, 0.95]), np.array([0.60, 0.0, 0.26]))
TRUSS = np.array([[0.55, 0.0, 0.35], [0.57, 0.03, 0.30], [0.56, -0.02, 0.28], [0.55, 0.0, 0.42]])


@pytest.mark.parametrize("arm", ["left", "right"])
def test_an_arm_hides_the_truss_at_the_fruit_and_not_at_home(arm):
    k = 0 if arm == "left" else 1
    at_fruit = HOME.copy()
    at_fruit[6 * k: 6 * k + 6] = solve_pregrasp(KIN, arm, TRUSS[1], back=0.0).q
    assert not arm_hides(KIN, HOME, arm, TRUSS, Intrinsics(), CAM)
    assert arm_hides(KIN, at_fruit, arm, TRUSS, Intrinsics(), CAM)
    # the other arm at home hides nothing, wherever this one is
    assert not arm_hides(KIN, at_fruit, "right" if arm == "left" else "left", TRUSS, Intrinsics(), CAM)


def test_a_region_behind_the_camera_is_hidden_and_an_empty_one_is_an_error():
    behind = np.array([[0.15, 0.0, 1.5]]) @ np.eye(3)  # above the camera, which looks down
    assert arm_hides(KIN, HOME, "left", behind, Intrinsics(), look_at(np.array([0.15, 0, 0.95]),
                                                                        np.array([0.15, 0.01, 0.0])))
    with pytest.raises(ValueError, match="empty"):
        arm_hides(KIN, HOME, "left", np.zeros((0, 3)), Intrinsics(), CAM)


def _frame(stamp: float):
    return SimpleNamespace(stamp=stamp, intrinsics=Intrinsics(), cam_to_robot=CAM, mask=np.zeros((2, 2), np.uint8))


def test_a_look_ahead_keeps_the_joints_it_was_asked_at_and_times_its_parts():
    def camera():
        time.sleep(0.05)
        return _frame(time.monotonic())

    ahead = LookAhead(camera, lambda fr: (fr.mask, None), np.arange(12.0))
    look = ahead.wait(2.0)
    assert look is not None and ahead.done and ahead.error is None
    assert np.array_equal(look.q, np.arange(12.0)) and look.frame_s >= 0.05 and look.ripeness is None


def test_a_failed_or_late_look_ahead_gives_nothing_and_says_why():
    def broken():
        raise ConnectionError("camera gone")

    ahead = LookAhead(broken, lambda fr: (fr.mask, None), np.zeros(12))
    assert ahead.wait(2.0) is None and "camera gone" in ahead.error
    ticks = []
    slow = LookAhead(lambda: time.sleep(0.6) or _frame(time.monotonic()), lambda fr: (fr.mask, None), np.zeros(12))
    assert slow.wait(0.25, tick=lambda: ticks.append(1)) is None and not slow.done and ticks


def _harvester_stub():
    return SimpleNamespace(healthy=lambda: None, cfg=SimpleNamespace(safety=SafetyLimits(max_perception_age=1.0)),
                           _look_q=None, last_camera=None)


def test_a_look_ahead_too_old_for_the_approach_is_not_taken():
    """A frame older than LOOK_AHEAD_AGE of the approach's frame-age limit is left (the next look is
    taken afresh); a young one is taken, with the joints it was asked at."""
    h = _harvester_stub()
    old = LookAhead(lambda: _frame(time.monotonic() - 0.9), lambda fr: (fr.mask, None), np.ones(12))
    att = Attempt(scene_id="t/2")
    assert Harvester._taken_ahead(h, att, old, time.monotonic() + 2.0) is None
    assert att.phases["look_ahead"].endswith("s old") and h._look_q is None
    young = LookAhead(lambda: _frame(time.monotonic()), lambda fr: (fr.mask, None), np.ones(12))
    got = Harvester._taken_ahead(h, att, young, time.monotonic() + 2.0)
    assert got is not None and att.phases["look_ahead"] == "taken" and np.array_equal(h._look_q, np.ones(12))
    assert h.last_camera[1] is CAM


def test_an_arm_between_two_fruits_in_the_picture_hides_neither():
    """Two fruits 50 cm apart across the image: an arm reaching between them hides neither (the
    box round both would have it hide the truss); a point where it reaches is hidden."""
    pair = np.array([[0.55, -0.25, 0.30], [0.55, 0.25, 0.30]])
    between = np.array([0.55, 0.05, 0.30])
    for arm in ("left", "right"):
        k = 0 if arm == "left" else 1
        q = HOME.copy()
        q[6 * k: 6 * k + 6] = solve_pregrasp(KIN, arm, between, back=0.0).q
        assert not arm_hides(KIN, q, arm, pair, Intrinsics(), CAM)
        assert arm_hides(KIN, q, arm, np.vstack([pair, [between]]), Intrinsics(), CAM)
