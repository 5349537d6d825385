"""The fault matrix: each fault injected into the simulated hardware during a real harvest attempt.

For every fault: the expected outcome (state and cause) is asserted, the arms stop within the stated
bound after the fault, and every attempt recorded before it is still in the SQLite store. Faults
mid-approach go in at the approach's 12th healthy cycle, from the control thread
(tests/approach_probe.py); an approach that ends before then fails the test, it is not retried.

| fault                         | expected outcome                                     | arms still within |
|-------------------------------|------------------------------------------------------|-------------------|
| JAKA command link drop        | APPROACH fails: HALT_LINK_LOST / HALT_STALE_STATE    | 0.5 s (emulator)  |
| state feed freeze             | APPROACH fails: HALT_STALE_STATE                     | 1.0 s             |
| command replies delayed 0.3 s | harvest completes or fails with a named cause        | 1.0 s after end   |
| protective stop               | APPROACH fails: HALT_PROTECTIVE_STOP; after 0.5 s    | 0.6 s (the other  |
|                               | the stop is cleared and the arms back out home       | arm's smooth halt)|
| arms away from home at start  | PREPARE fails: "… deg from home"; nothing perceived   | no motion         |
| e-stop                        | tests/test_hil.py (HALT_ESTOP, reset needed)         |                   |
| gripper stall                 | tests/test_hil.py (PICK fails: STALL)                |                   |
| missing CAN heartbeat         | fails before the pick, cause names the gripper       | arms back home    |
| lost perception (camera)      | PERCEIVE fails: "camera: …"; the arms never move     | no motion         |
| NaN from the policy           | APPROACH fails: HALT_INVALID                         | 1.0 s             |
| SIGKILL of the service        | tests/test_sigkill.py (link-loss stop within 0.5 s;  |                   |
|                               | no motion until a fresh handshake)                   |                   |
| SIGTERM, corrupt model, malformed config: tests/test_service.py                                        |
"""

from __future__ import annotations

import sqlite3
import time

import numpy as np
import pytest
from approach_probe import ApproachProbe, wait_still

from controller.expert import hint_policy
from controller.records import RecordStore
from controller.robot_model import DEFAULT_MODEL
from rig.hil import SimulatedRig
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


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = RecordStore(tmp_path_factory.mktemp("rec") / "records.sqlite")
    yield s
    s.close()


def harvest_with(rig, store, scene, name, action=None, cycle: int = 12):
    """One attempt, recorded, with `action` injected at the approach's `cycle`-th healthy cycle
    (0.4 s at 30 Hz) from the control thread (tests/approach_probe.py); the probe's `result` says
    how long the arms took to stop after it. No retry: an approach that ends before that cycle (a
    timing halt under CPU contention) fails the test with that cause, instead of being tried again."""
    rig.load(scene)
    if action is None:
        att = rig.harvester.harvest(name)
        store.add({**att.__dict__})
        return att, None
    with ApproachProbe(rig.harvester, action, cycle,
                       measure=lambda: {"stop_s": wait_still(rig.emu.shared)}) as probe:
        att = rig.harvester.harvest(name)
    store.add({**att.__dict__})
    assert probe.fired_in == "APPROACH", probe.why_not(att)
    return att, probe


def recover(rig):
    """Clear the emulators' injected conditions; the controller's own recovery (reconnect, clear the
    protective stop, fresh servo handshake in `Harvester.prepare`) is what the next test relies on."""
    for e in (rig.emu.left, rig.emu.right):
        e.inject("unfreeze_feed")
        e.reply_delay = 0.0
    time.sleep(0.3)


def test_link_drop_mid_approach(rig, store, scenes):
    try:
        att, probe = harvest_with(rig, store, scenes[0], "link", lambda: rig.emu.left.inject("drop_link"))
    finally:
        recover(rig)
    assert att.failure_state == "APPROACH" and att.failure_cause in ("HALT_LINK_LOST", "HALT_STALE_STATE"), att
    assert probe.result["stop_s"] <= 0.5


def test_state_feed_freeze(rig, store, scenes):
    def freeze():
        rig.emu.left.inject("freeze_feed")
        rig.emu.right.inject("freeze_feed")

    try:
        att, probe = harvest_with(rig, store, scenes[1], "freeze", freeze)
    finally:
        recover(rig)
    assert att.failure_state == "APPROACH" and att.failure_cause in ("HALT_STALE_STATE", "HALT_LINK_LOST"), att
    assert probe.result["stop_s"] <= 1.0


def test_delayed_replies_end_cleanly(rig, store, scenes):
    def slow():
        rig.emu.left.reply_delay = 0.3

    try:
        att, probe = harvest_with(rig, store, scenes[2], "delay", slow)
    finally:
        recover(rig)
    assert att.outcome in ("success", "failed")
    if att.outcome == "failed":
        assert att.failure_state and att.failure_cause  # one named cause
    assert wait_still(rig.emu.shared) <= 1.0


def test_protective_stop(rig, store, scenes):
    att, probe = harvest_with(rig, store, scenes[3], "pstop", lambda: rig.emu.right.inject("protective_stop"))
    assert att.failure_state == "APPROACH" and att.failure_cause == "HALT_PROTECTIVE_STOP", att
    # the record keeps what the arm's controller said of the stop, in its own words
    assert "injected" in att.phases["arm_faults"]["right"], att.phases.get("arm_faults")
    assert probe.result["stop_s"] <= 0.6
    # recovery: after its pause it cleared the stop, made a fresh handshake and backed out home
    assert np.abs(rig.emu.shared.q - DEFAULT_MODEL.home_dual()).max() < np.radians(1.0)
    assert not rig.emu.right.protective


def test_an_attempt_away_from_home_does_not_start(rig, store, scenes):
    """Arms left off home (say a recovery that could not finish) must not perceive or move: the
    camera's view and the recorded way back both assume home."""
    rig.load(scenes[0])
    q_off = DEFAULT_MODEL.home_dual()
    q_off[1] += np.radians(10.0)
    rig.emu.left.teleport(q_off[:6])
    time.sleep(0.1)
    att = rig.harvester.harvest("off-home")
    store.add({**att.__dict__})
    assert att.failure_state == "PREPARE" and "from home" in att.failure_cause, att
    assert "PERCEIVE" not in att.timings
    assert np.abs(rig.emu.shared.q[:6] - q_off[:6]).max() < 1e-6, "no motion"
    rig.load(scenes[0])


def test_missing_heartbeat(rig, store, scenes):
    node = rig.grippers[scenes[0].branch_arm]  # the end effector that is to hold the branch
    node.inject("mute_heartbeat")
    try:
        att, _ = harvest_with(rig, store, scenes[0], "heartbeat")
    finally:
        node.inject("clear")
    assert att.outcome == "failed"
    assert att.failure_state in ("PREPARE", "PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE"), att
    assert "branch" in (att.failure_cause or "").lower() or "heartbeat" in (att.failure_cause or "").lower(), att
    assert wait_still(rig.emu.shared) <= 1.0
    time.sleep(0.5)  # heartbeats resume


def test_lost_perception_never_moves(rig, store, scenes):
    rig.load(scenes[1])
    q0 = rig.emu.shared.q.copy()
    rig.camera.fail_next = 10
    try:
        att = rig.harvester.harvest("camera")
    finally:
        rig.camera.fail_next = 0
    store.add({**att.__dict__})
    assert att.failure_state == "PERCEIVE" and att.failure_cause.startswith("camera"), att
    assert np.abs(rig.emu.shared.q - q0).max() < 1e-4


def test_nan_from_the_policy(rig, store, scenes):
    good = rig.harvester.policy
    calls = {"n": 0}

    def poisoned(obs):
        calls["n"] += 1
        a = np.asarray(good(obs), dtype=float)
        return np.full_like(a, np.nan) if calls["n"] > 20 else a

    rig.harvester.policy = poisoned
    try:
        att, _ = harvest_with(rig, store, scenes[2], "nan")
    finally:
        rig.harvester.policy = good
    assert att.failure_state == "APPROACH" and att.failure_cause == "HALT_INVALID", att
    assert wait_still(rig.emu.shared) <= 1.0


def test_nothing_recorded_is_lost(store):
    names = [r["scene_id"] for r in store.attempts()]
    assert {"link", "freeze", "delay", "pstop", "heartbeat", "camera", "nan"} <= set(names)
    db = sqlite3.connect(str(store.path))
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    db.close()
