"""Truss physics (sim/truss.py): a flexible peduncle, breakable pedicels, grasps from contact."""

from __future__ import annotations

import copy

import numpy as np
import pybullet as p
import pytest

from controller.kinematics import DualArmKinematics
from sim.scene import Obstacle
from sim.scenebank import load_or_sample
from sim.truss import PULL_M, TWIST_RAD, TrussPhysics, hand_truss

#: the two grippers' jaws, named for what they do in these tests (the same end effector each)
JAWS = ("branch", "tomato")

OPEN = 0.12  # m, the firmware's open jaw width (firmware_stubs.gripper.OPEN_WIDTH)


@pytest.fixture(scope="module")
def scene():
    return hand_truss(load_or_sample([1_000_000])[0])


def far() -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (0.0, 0.0, -5.0)
    return t


def goal_tcp(scene) -> dict[str, np.ndarray]:
    """Each gripper's TCP frame at the scene's IK goal (at its target)."""
    kin, q = DualArmKinematics(), np.array(scene.goal_q)
    idx = {"left": 0, "right": 1}
    return {g: kin.tcp(arm, q[6 * idx[arm]: 6 * idx[arm] + 6])
            for g, arm in (("tomato", scene.tomato_arm), ("branch", scene.branch_arm))}


def run(ph: TrussPhysics, tcp, widths, seconds: float, twist=None, force=None) -> None:
    for _ in range(int(seconds * 60)):
        if force is not None:
            for _k in range(4):
                p.applyExternalForce(ph.body, ph.fruit_link[0], force, ph.fruit_pose(0)[0].tolist(), p.WORLD_FRAME,
                                     physicsClientId=ph.cid)
                ph.step(tcp, widths, ph.dt, twist)
        else:
            ph.step(tcp, widths, 1 / 60, twist)


def test_the_truss_hangs_as_sampled_and_springs_back_after_a_load(scene):
    tcp, w = {"tomato": far(), "branch": far()}, {"tomato": OPEN, "branch": OPEN}
    with TrussPhysics(scene, sleep=False, grippers=JAWS) as ph:
        run(ph, tcp, w, 1.0)
        assert ph.fruit_displacement(0) < 1e-3 and ph.peduncle_deflection() < 1e-3  # the rest pose
        run(ph, tcp, w, 1.0, force=(0.0, 0.0, -5.0))  # 5 N more on the fruit
        loaded = ph.peduncle_deflection()
        assert loaded > 0.01 and 0 not in ph.detached
        run(ph, tcp, w, 4.0)
        assert ph.peduncle_deflection() < 0.2 * loaded


def test_a_fruit_stays_on_below_the_threshold_and_comes_off_above_it(scene):
    tcp, w = {"tomato": far(), "branch": far()}, {"tomato": OPEN, "branch": OPEN}
    weight = 9.81 * 1000 * 4 / 3 * np.pi * scene.tomato_radius ** 3
    below = 0.4 * (scene.truss.detach_force - weight)  # a step load overshoots up to twice its static force
    with TrussPhysics(scene, sleep=False, grippers=JAWS) as ph:
        run(ph, tcp, w, 3.0)
        assert not ph.detached  # gravity alone
        run(ph, tcp, w, 2.0, force=(0.0, 0.0, -below))
        assert not ph.detached
    with TrussPhysics(scene, sleep=False, grippers=JAWS) as ph:
        run(ph, tcp, w, 1.0, force=(0.0, 0.0, -1.5 * scene.truss.detach_force))
        assert ph.detached == {0}
        run(ph, tcp, w, 0.5)
        assert ph.fruit_pose(0)[0][2] < scene.tomato_center[2] - 0.1  # it fell


def test_jaws_closed_on_the_peduncle_hold_it_and_opening_releases_it(scene):
    tcp = goal_tcp(scene)
    tcp["tomato"] = far()
    with TrussPhysics(scene, grippers=JAWS) as ph:
        run(ph, tcp, {"tomato": OPEN, "branch": OPEN}, 0.2)
        got = ph.between_jaws("branch")
        assert got is not None and got[0] == "peduncle"
        assert got[1] == pytest.approx(2 * scene.truss.peduncle_radius, abs=0.002)
        w = {"tomato": OPEN, "branch": got[1]}
        run(ph, tcp, w, 0.2)
        assert ph.grasp("branch") == "peduncle" and ph.holding("branch") == "peduncle"
        pulled = {**tcp, "branch": tcp["branch"].copy()}
        pulled["branch"][:3, 3] -= 0.03 * tcp["branch"][:3, 2]  # 3 cm back along the approach
        run(ph, pulled, w, 1.0)
        held = ph.peduncle_deflection()
        assert held > 0.02
        ph.release("branch")
        run(ph, pulled, {"tomato": OPEN, "branch": OPEN}, 4.0)
        assert ph.holding("branch") is None and ph.peduncle_deflection() < 0.5 * held


def test_clamping_the_peduncle_of_a_heavy_truss_breaks_no_fruit():
    """Jaws at an eight-fruit truss's hold closing on its peduncle and clamping it: the truss
    settles without a jolt (a clamp made on the peduncle while the closing pads still moved it
    once broke a fruit off at 0.84 of its detach force with no pad near it), and the clamp holds."""
    scene = load_or_sample([1_000_014], tier="greenhouse")[0]
    tcp = goal_tcp(scene)
    tcp["tomato"] = far()
    with TrussPhysics(scene, sleep=False, grippers=JAWS) as ph:
        w = {"tomato": OPEN, "branch": 0.045}  # pre-shaped (controller.harvester.BRANCH_PRESHAPE_M)
        run(ph, tcp, w, 0.5)
        kind, width = ph.between_jaws("branch")
        assert kind == "peduncle"
        for k in range(1, 25):  # closed in 0.1 s
            w["branch"] = 0.045 + (width - 0.045) * k / 24
            ph.step(tcp, w, ph.dt)
        assert ph.grasp("branch") == "peduncle" and ph.holding("branch") == "peduncle"
        peak = np.zeros(len(ph.knuckle_link))
        for _ in range(480):  # 2 s held
            ph.step(tcp, w, ph.dt)
            peak = np.maximum(peak, ph.pedicel_loads())
        assert not ph.breaks and peak.max() < 0.5, (ph.breaks, peak)
        assert ph.holding("branch") == "peduncle"


def test_jaws_closed_on_nothing_report_nothing(scene):
    tcp = goal_tcp(scene)
    empty = tcp["tomato"].copy()
    empty[:3, 3] += (0.0, 0.0, 0.4)  # 40 cm above the fruit
    with TrussPhysics(scene, grippers=JAWS) as ph:
        run(ph, {"tomato": empty, "branch": far()}, {"tomato": OPEN, "branch": OPEN}, 0.1)
        assert ph.between_jaws("tomato") is None
        assert ph.grasp("tomato") is None and ph.holding("tomato") is None


def test_a_leaf_between_the_jaws_is_a_leaf(scene):
    s = copy.deepcopy(scene)
    tcp = goal_tcp(s)["tomato"]
    x = tcp[:3, 0]  # the jaw axis
    pos = np.asarray(s.tomato_center) + (s.tomato_radius + 0.004) * x  # between a pad and the fruit
    r = tcp[:3, :3] @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # blade normal along the jaw axis
    quat = p.getQuaternionFromAxisAngle(*_axis_angle(r))
    s.obstacles.append(Obstacle("leaf.test", "leaf", "leaflet", tuple(pos), tuple(quat), (0.03, 0.02, 0.005)))
    with TrussPhysics(s, grippers=JAWS) as ph:
        run(ph, {"tomato": tcp, "branch": far()}, {"tomato": OPEN, "branch": OPEN}, 0.1)
        got = ph.between_jaws("tomato")
        assert got is not None and got[0] == "leaf"
        assert ph.grasp("tomato") == "leaf" and ph.holding("tomato") is None  # pinched, holds nothing


@pytest.mark.parametrize("side", [1, -1])
def test_a_stalk_between_a_pad_and_the_fruit_is_closed_on_with_the_fruit(scene, side):
    """A stalk pressed between either pad and the fruit: the jaws close on the fruit (the gap
    between the stalk and the far pad's hit spans the fruit, not the stalk), to the fruit's width
    and the stalk's together."""
    s = copy.deepcopy(scene)
    tcp = goal_tcp(s)["tomato"]
    x = tcp[:3, 0]  # the jaw axis
    pos = np.asarray(s.tomato_center) + side * (s.tomato_radius + 0.004) * x
    r = tcp[:3, :3] @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    quat = p.getQuaternionFromAxisAngle(*_axis_angle(r))
    s.obstacles.append(Obstacle("stem.test", "stem", "leaflet", tuple(pos), tuple(quat), (0.03, 0.02, 0.004)))
    with TrussPhysics(s, grippers=JAWS) as ph:
        run(ph, {"tomato": tcp, "branch": far()}, {"tomato": OPEN, "branch": OPEN}, 0.1)
        kind, width = ph.between_jaws("tomato")
        assert kind == "fruit:0"
        assert 2 * s.tomato_radius + 0.003 < width < 2 * s.tomato_radius + 0.01  # the stalk is not crushed into it


def _axis_angle(r: np.ndarray) -> tuple[list[float], float]:
    ang = float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return (axis / np.linalg.norm(axis)).tolist() if np.linalg.norm(axis) > 1e-9 else [1.0, 0.0, 0.0], ang


def _pick(scene, hold_branch: bool) -> TrussPhysics:
    """Jaws closed on the fruit (and on the peduncle if `hold_branch`), then the DETACH twist."""
    tcp = goal_tcp(scene)
    ph = TrussPhysics(scene, grippers=JAWS)
    w = {"tomato": OPEN, "branch": OPEN}
    run(ph, tcp, w, 0.2)
    fruit = ph.between_jaws("tomato")
    assert fruit is not None and fruit[0] == "fruit:0"
    w["tomato"] = fruit[1]
    if hold_branch:
        w["branch"] = ph.between_jaws("branch")[1]
    run(ph, tcp, w, 0.2)
    assert ph.grasp("tomato", force=20.0) == "fruit:0"
    if hold_branch:
        assert ph.grasp("branch", force=20.0) == "peduncle"
    for k in range(31):  # the firmware's 0.5 s DETACHING: the wrist turns and draws back
        a = min(1.0, k / 30)
        ph.step(tcp, w, 1 / 60, {"tomato": TWIST_RAD * a}, {"tomato": PULL_M * a})
    return ph


def test_the_twist_detaches_the_fruit_with_the_truss_held(scene):
    ph = _pick(scene, hold_branch=True)
    try:
        assert ph.detached == {0} and ph.holding("tomato") == "fruit:0"
    finally:
        ph.close()


def test_the_physics_is_cheap_enough_for_the_rig_thread(scene):
    import time

    tcp = goal_tcp(scene)
    with TrussPhysics(scene, grippers=JAWS) as ph:
        t0 = time.process_time()
        run(ph, tcp, {"tomato": OPEN, "branch": OPEN}, 1.0)  # jaws at the targets: awake
        cpu = time.process_time() - t0
        assert ph.steps >= 240
        assert ph.steps / cpu > 600  # steps per CPU second; the rig needs 240 (measured ~2,500 here)


def test_without_the_branch_held_the_same_motion_swings_the_truss_far_more(scene):
    """On this scene: held, the fruit comes off in the hand and the peduncle hardly moves; free,
    the truss swings with the gripper (the stalk's give lets the pick succeed all the same)."""
    held, free = _pick(scene, hold_branch=True), _pick(scene, hold_branch=False)
    try:
        assert held.detached == {0} and held.holding("tomato") == "fruit:0" and not held.slipped["tomato"]
        assert held.peduncle_deflection() < 0.03
        assert free.peduncle_deflection() > 3 * held.peduncle_deflection()
    finally:
        held.close()
        free.close()


def test_jaws_off_the_fruits_centre_close_where_they_touch_it_not_on_the_rays_chord(scene):
    """A fruit 1 cm off every ray through the pads: the rays meet a chord 2 mm shorter than the
    fruit; the jaws stop at its full width (both pads touching), so closing does not crush it
    off its stalk."""
    tcp = goal_tcp(scene)["tomato"].copy()
    tcp[:3, 3] += 0.006 * tcp[:3, 1] + 0.008 * tcp[:3, 2]
    with TrussPhysics(scene, grippers=JAWS) as ph:
        run(ph, {"tomato": tcp, "branch": far()}, {"tomato": OPEN, "branch": OPEN}, 0.1)
        kind, width = ph.between_jaws("tomato")
        assert kind == "fruit:0"
        assert width == pytest.approx(2 * scene.tomato_radius, abs=0.0005)
        run(ph, {"tomato": tcp, "branch": far()}, {"tomato": width, "branch": OPEN}, 0.3)
        assert ph.fruit_displacement(0) < 0.005 and not ph.detached


def grip_both(ph: TrussPhysics, tcp, tomato_force: float) -> dict[str, float]:
    """Jaws at the IK goal closed on the fruit (`tomato_force` N a pad) and the peduncle (20 N);
    returns the jaw widths (m)."""
    w = {"tomato": OPEN, "branch": OPEN}
    run(ph, tcp, w, 0.2)
    w = {g: ph.between_jaws(g)[1] for g in w}
    run(ph, tcp, w, 0.2)
    assert ph.grasp("tomato", force=tomato_force) == "fruit:0" and ph.grasp("branch", force=20.0) == "peduncle"
    return w


def test_a_brisk_twist_off_below_what_friction_holds_keeps_the_fruit_in_the_hand(scene):
    """The bend-and-pull in 0.2 s (0.5 s on the firmware) with 20 N a pad: the pedicel breaks and
    the fruit stays in the jaws; the constraint's give while the pads swing, far below the 24 N
    that friction holds, is not the fruit sliding out."""
    tcp = goal_tcp(scene)
    with TrussPhysics(scene, grippers=JAWS) as ph:
        w = grip_both(ph, tcp, tomato_force=20.0)
        n = int(0.2 / ph.dt)
        for k in range(1, n + 1):
            ph.step(tcp, w, ph.dt, {"tomato": TWIST_RAD * k / n}, {"tomato": PULL_M * k / n})
        assert ph.detached == {0} and ph.holding("tomato") == "fruit:0" and not ph.slipped["tomato"]


def test_a_pull_beyond_what_friction_holds_draws_the_fruit_out_of_the_jaws(scene):
    """Gripped with 2 N a pad (2.4 N of friction, far below the pedicel's 20 N), a 5 cm pull with
    the branch held slides the fruit out: the grasp is let go and the pedicel holds."""
    tcp = goal_tcp(scene)
    with TrussPhysics(scene, grippers=JAWS) as ph:
        w = grip_both(ph, tcp, tomato_force=2.0)
        pulled = dict(tcp)
        pulled["tomato"] = tcp["tomato"].copy()
        for k in range(1, 31):
            pulled["tomato"][:3, 3] = tcp["tomato"][:3, 3] - 0.05 * k / 30 * tcp["tomato"][:3, 2]
            ph.step(pulled, w, 1 / 60)
        assert ph.slipped["tomato"] and ph.holding("tomato") is None
        assert not ph.detached
