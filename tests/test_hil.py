"""The controller against the simulated hardware over TCP, CAN and the camera socket."""

from __future__ import annotations

import time

import numpy as np
import pytest
from approach_probe import ApproachProbe

from controller.expert import hint_policy
from controller.robot_model import DEFAULT_MODEL
from rig.hil import SimulatedRig, score
from sim.scenebank import load_or_sample


@pytest.fixture(scope="module")
def rig():
    r = SimulatedRig()
    r.harvester = r.connect_controller(hint_policy())
    yield r
    r.close()


def attempt(rig, scene, name):
    """One attempt on a freshly loaded scene. No retry: a timing halt (stale state, overrun) is a
    failure of the attempt, and the test that meets it says so."""
    rig.load(scene)
    return rig.harvester.harvest(name)


@pytest.fixture(scope="module")
def scenes():
    return load_or_sample(list(range(1_000_000, 1_000_004)))


def test_a_full_harvest(rig, scenes):
    att = attempt(rig, scenes[0], "t0")
    rec = score(rig, att)
    assert rec["success"], rec
    assert list(att.timings) == ["PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE", "PICK", "RETREAT", "RELEASE", "HOME"]
    assert att.tomato_arm == scenes[0].tomato_arm
    # the loop reports its timing (the goal of no missed cycle is `harvest bench hil`'s, not a test's)
    assert att.loop["cycles"] > 30 and 0 <= att.loop["missed_cycles"] < att.loop["cycles"]
    assert att.statuses.get("OK", 0) > 30
    assert {"read_ms", "observe_ms", "infer_ms", "guard_ms", "smooth_ms", "write_ms"} <= set(att.phases)
    # the approach ended at rest with both TCPs inside the close-in radius of their targets
    from controller.kinematics import DualArmKinematics

    q_end, kin = np.array(att.trace[-1]), DualArmKinematics()
    tcp = {a: kin.tcp(a, q_end[6 * k: 6 * k + 6])[:3, 3] for k, a in enumerate(("left", "right"))}
    branch_arm = "left" if att.tomato_arm == "right" else "right"
    limit = rig.harvester.cfg.approach.close_in_radius + 0.002  # + the last cycle's tracking lag
    assert np.linalg.norm(tcp[att.tomato_arm] - att.target["tomato_center"]) <= limit
    assert np.linalg.norm(tcp[branch_arm] - att.target["branch_point"]) <= limit


def test_gripper_stall_fails_with_its_cause_and_recovers(rig, scenes):
    node = rig.grippers[scenes[1].tomato_arm]  # the end effector that is to take the fruit
    node.inject("stall")
    try:
        att = attempt(rig, scenes[1], "t1")
    finally:
        node.inject("clear")
    assert att.outcome == "failed" and att.failure_state == "PICK" and "STALL" in att.failure_cause
    rig.harvester.grippers.reset("tomato")
    assert score(rig, attempt(rig, scenes[1], "t1b"))["success"]


def test_estop_mid_approach_halts_with_that_cause(rig, scenes):
    rig.load(scenes[2])
    # pressed at the approach's 15th healthy cycle (0.5 s at 30 Hz), from the control thread
    with ApproachProbe(rig.harvester, lambda: rig.emu.left.inject("estop"), cycle=15) as probe:
        att = rig.harvester.harvest("t2")
    assert probe.fired_in == "APPROACH", probe.why_not(att)
    assert att.outcome == "failed" and att.failure_state == "APPROACH"
    assert att.failure_cause in ("HALT_ESTOP", "HALT_LINK_LOST")
    # the next attempt refuses to move until an operator resets the e-stop
    rig.load(scenes[2])
    att2 = rig.harvester.harvest("t2b")
    assert att2.failure_state == "PREPARE" and "e-stop" in att2.failure_cause
    rig.emu.left.inject("release_estop")
    time.sleep(0.2)  # the operator's reset reaches the controller with the next state frames
    assert score(rig, attempt(rig, scenes[3], "t3"))["success"]


def test_a_hung_loop_stops_petting_the_watchdog(rig, scenes):
    from controller.notify import notify  # noqa: F401  (the service pets through Harvester.healthy)

    pets = []
    good_policy = rig.harvester.policy
    rig.harvester.healthy = lambda: pets.append(rig.harvester.state)

    def hung(obs):
        time.sleep(0.5)  # 15 periods per cycle: the loop is stuck
        return good_policy(obs)

    rig.harvester.policy = hung
    try:
        rig.load(scenes[0])
        att = rig.harvester.harvest("hung")
    finally:
        rig.harvester.policy = good_policy
        rig.harvester.healthy = lambda: None
    assert att.failure_state == "APPROACH" and att.failure_cause in ("HALT_STALE_POLICY", "HALT_OVERRUN")
    assert att.loop["missed_cycles"] >= 3
    assert pets.count("APPROACH") <= 1, "no watchdog pets from a loop that misses its deadlines"
    # the recovery afterwards streams healthy cycles back home, and those may pet it
    assert np.abs(rig.emu.shared.q - DEFAULT_MODEL.home_dual()).max() < np.radians(1.0), "recovered to home"


def test_the_approach_probe_fires_once_at_the_nth_healthy_approach_cycle():
    """The injection point the fault tests rely on (tests/approach_probe.py), on a stand-in harvester."""
    import threading

    class Stub:
        state = "IDLE"

        def __init__(self):
            self.calls = []
            self.healthy = lambda: self.calls.append(self.state)

    h = Stub()
    fired = []
    with ApproachProbe(h, lambda: fired.append((h.state, threading.get_ident())), cycle=3) as probe:
        for state in ("IDLE", "PERCEIVE", "APPROACH", "APPROACH", "RECOVER", "APPROACH", "APPROACH", "APPROACH"):
            h.state = state
            h.healthy()
    assert fired == [("APPROACH", threading.get_ident())]  # the 3rd APPROACH tick, on the caller's thread, once
    assert probe.fired_in == "APPROACH" and probe.cycles == 3
    assert len(h.calls) == 8, "the harvester's own callback must still run every time"
    h.healthy()
    assert len(h.calls) == 9 and fired == [("APPROACH", threading.get_ident())], "not restored on exit"
    h2 = Stub()
    with ApproachProbe(h2, lambda: fired.append("late"), cycle=3) as late:
        h2.state = "APPROACH"
        h2.healthy()
        h2.healthy()
    assert late.fired_in is None and "before cycle 3" in late.why_not(type("A", (), {"failure_state": "APPROACH",
                                                                                       "failure_cause": "HALT_OVERRUN"}))
