"""Which way a DETACH turns the wrist (controller/twist.py): away from the truss's other fruits."""

from __future__ import annotations

import numpy as np
import pytest

from controller.twist import DETACH_TURN_RAD, PIVOT_ABOVE_M, swing, twist_way

FORWARD = np.array([1.0, 0.0, 0.0])  # the approach axis: straight ahead, level
FRUIT = np.array([0.6, 0.0, 0.5])
R = 0.035


def fruit_at(dy: float, dz: float = 0.0, r: float = R) -> dict:
    return {"center": FRUIT + np.array([0.0, dy, dz]), "radius": r}


def test_the_positive_turn_swings_the_fruit_up_to_the_left_of_a_forward_approach():
    path = swing(FORWARD, FRUIT, R, 1)
    end = path[-1]
    assert end[1] > 0.05 and end[2] > FRUIT[2]  # right hand about +x: the hanging fruit goes to +y and up
    pivot = FRUIT + np.array([0.0, 0.0, R + PIVOT_ABOVE_M])
    assert np.allclose(np.linalg.norm(path - pivot, axis=1), R + PIVOT_ABOVE_M)  # an arc about the pivot
    turned = np.arccos((end - pivot) @ (FRUIT - pivot) / (R + PIVOT_ABOVE_M) ** 2)
    assert turned == pytest.approx(DETACH_TURN_RAD)
    assert np.allclose(swing(FORWARD, FRUIT, R, -1)[:, 1], -path[:, 1])


@pytest.mark.parametrize("truss, way", [
    ([], 1),                                      # nothing near: the positive way
    ([fruit_at(0.0)], 1),                         # the held fruit itself is not a neighbour
    ([fruit_at(0.08)], -1),                       # a fruit on the left: turn right
    ([fruit_at(-0.08)], 1),                       # on the right: turn left
    ([fruit_at(0.08), fruit_at(-0.12)], -1),      # both sides: towards the farther one
    ([fruit_at(0.12), fruit_at(-0.08)], 1),
    ([fruit_at(0.08), fruit_at(-0.08)], 1),       # as near both ways: the positive way
])
def test_the_wrist_turns_away_from_the_nearer_fruits(truss, way):
    assert twist_way(FORWARD, FRUIT, R, truss) == way


def test_the_rig_gripper_turns_as_far_as_the_controller_expects():
    from sim.truss import TWIST_RAD

    assert TWIST_RAD == DETACH_TURN_RAD


def test_the_pads_swing_with_the_fruit_and_their_sweep_can_decide_the_way():
    from controller.twist import PAD_HALF_M, clearance, pad_swing

    jaw = np.array([0.0, 1.0, 0.0])  # the jaws close across the fruit, level
    pads = pad_swing(FORWARD, jaw, FRUIT, R, 1)
    assert pads.shape == (6, 6, 3)
    pivot = FRUIT + np.array([0.0, 0.0, R + PIVOT_ABOVE_M])
    start = np.array([FRUIT + side * (R + PAD_HALF_M[0]) * jaw + d * PAD_HALF_M[2] * FORWARD
                      for side in (1, -1) for d in (-1, 0, 1)])
    # each pad point stays as far from the pivot as it started: the pads turn with the wrist
    assert np.allclose(np.linalg.norm(pads - pivot, axis=2), np.linalg.norm(start - pivot, axis=1)[None])
    # a fruit above and ahead on the left that the fruit's swing passes by, but the leading pad's
    # would meet (turning +1), and one on the right as near as the fruit's swing sees it
    truss = [fruit_at(0.035, 0.085), fruit_at(-0.09)]
    truss[0]["center"] = truss[0]["center"] + np.array([0.03, 0.0, 0.0])
    assert twist_way(FORWARD, FRUIT, R, truss) == 1
    assert twist_way(FORWARD, FRUIT, R, truss, jaw=jaw) == -1
    assert clearance(pad_swing(FORWARD, jaw, FRUIT, R, 1).reshape(-1, 3), PAD_HALF_M[1], truss[:1]) < \
        clearance(swing(FORWARD, FRUIT, R, 1), R, truss[:1])


def test_the_rig_pads_are_the_ones_the_controller_expects():
    from controller.twist import PAD_HALF_M
    from sim.truss import JAW_PAD_HALF

    assert tuple(JAW_PAD_HALF) == tuple(PAD_HALF_M)


def test_the_pads_swing_away_from_the_peduncle_too():
    from controller.harvester import PEDUNCLE_MAX_M
    from controller.twist import PEDUNCLE_RADIUS_M

    jaw = np.array([0.0, 1.0, 0.0])
    stem = np.array([FRUIT + np.array([dx, 0.06, 0.0]) for dx in np.arange(-0.05, 0.051, 0.01)])
    assert twist_way(FORWARD, FRUIT, R, [], jaw=jaw) == 1
    assert twist_way(FORWARD, FRUIT, R, [], jaw=jaw, peduncle=stem) == -1  # on the left: turn right
    assert twist_way(FORWARD, FRUIT, R, [], jaw=jaw, peduncle=stem * [1, -1, 1]) == 1
    assert twist_way(FORWARD, FRUIT, R, [], peduncle=stem) == 1  # without the jaw axis, no pads to swing
    assert PEDUNCLE_RADIUS_M == PEDUNCLE_MAX_M / 2
