"""The controller against the simulated hardware over TCP, CAN and the camera socket."""

from __future__ import annotations

import threading
import time

import pytest

from sim.hil import SimulatedRig, hint_policy, score
from sim.scenebank import load_or_sample


@pytest.fixture(scope="module")
def rig():
    r = SimulatedRig()
    r.harvester = r.connect_controller(hint_policy())
    yield r
    r.close()


@pytest.fixture(scope="module")
def scenes():
    return load_or_sample(list(range(1_000_000, 1_000_004)))


def test_a_full_harvest(rig, scenes):
    rig.load(scenes[0])
    att = rig.harvester.harvest("t0")
    rec = score(rig, att)
    assert rec["success"], rec
    assert list(att.timings) == ["PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE", "PICK", "RETREAT", "RELEASE", "HOME"]
    assert att.tomato_arm == scenes[0].tomato_arm
    assert att.loop["missed_cycles"] == 0 and att.statuses.get("OK", 0) > 30
    assert {"read_ms", "observe_ms", "infer_ms", "guard_ms", "smooth_ms", "write_ms"} <= set(att.phases)


def test_gripper_stall_fails_with_its_cause_and_recovers(rig, scenes):
    rig.load(scenes[1])
    rig.grippers["tomato"].inject("stall")
    try:
        att = rig.harvester.harvest("t1")
    finally:
        rig.grippers["tomato"].inject("clear")
    assert att.outcome == "failed" and att.failure_state == "PICK" and "STALL" in att.failure_cause
    rig.harvester.grippers.reset("tomato")
    rig.load(scenes[1])
    assert score(rig, rig.harvester.harvest("t1b"))["success"]


def test_estop_mid_approach_halts_with_that_cause(rig, scenes):
    rig.load(scenes[2])
    def press():
        while rig.harvester.state != "APPROACH":
            time.sleep(0.01)
        time.sleep(0.5)
        rig.emu.left.inject("estop")
    t = threading.Thread(target=press)
    t.start()
    att = rig.harvester.harvest("t2")
    t.join()
    assert att.outcome == "failed" and att.failure_state == "APPROACH"
    assert att.failure_cause in ("HALT_ESTOP", "HALT_LINK_LOST")
    # the next attempt refuses to move until an operator resets the e-stop
    rig.load(scenes[2])
    att2 = rig.harvester.harvest("t2b")
    assert att2.failure_state == "PREPARE" and "e-stop" in att2.failure_cause
    rig.emu.left.inject("release_estop")
    time.sleep(0.2)  # the operator's reset reaches the controller with the next state frames
    rig.load(scenes[3])
    assert score(rig, rig.harvester.harvest("t3"))["success"]
