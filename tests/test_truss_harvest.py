"""A whole truss: the held arm keeps still, the next fruit comes from the held peduncle, records."""

from __future__ import annotations

import sqlite3
import time

import numpy as np
import pytest

from controller.approach import ApproachController, ApproachLimits, Reading
from controller.classes import CLASS_TOMATO, RIPENESS
from controller.expert import hint_policy
from controller.harvester import BRANCH_PRESHAPE_M, preshape_width
from controller.observation import ObservationBuilder
from controller.perception import Localizer, NoTarget, Target
from controller.records import RecordStore, truss_summary
from controller.robot_model import DEFAULT_MODEL
from controller.safety import SafetyLimits
from controller.task import other_arm
from controller.truss_harvest import WAIT_SHORT_M
from firmware_stubs.gripper import OPEN_WIDTH


def _reading(q: np.ndarray) -> Reading:
    return Reading(q=q.copy(), age=0.0, estop=False, protective_stop=False, link_ok=True)


def test_the_held_arm_never_moves_while_the_other_reaches(sampler):
    scene = sampler.sample(1_000_030)
    builder = ObservationBuilder("relative")
    held = other_arm(scene.tomato_arm)
    k = 0 if held == "left" else 1
    q0 = DEFAULT_MODEL.home_dual().copy()
    q0[6 * k: 6 * k + 6] = np.asarray(scene.goal_q)[6 * k: 6 * k + 6]  # the branch arm already holds
    ctl = ApproachController(hint_policy(), builder, np.asarray(scene.tomato_center), np.zeros(3), scene.tomato_arm,
                             q0, ApproachLimits(), SafetyLimits(), period=1 / 30, held=held)
    q = q0.copy()
    for _ in range(400):
        q = ctl.update(_reading(q))
        assert np.abs(q[6 * k: 6 * k + 6] - q0[6 * k: 6 * k + 6]).max() < 1e-9
        if ctl.finished:
            break
    assert ctl.status is None and ctl.finished
    t = 1 - k
    tcp = builder.kin.tcp(scene.tomato_arm, q[6 * t: 6 * t + 6])[:3, 3]
    assert np.linalg.norm(tcp - np.asarray(scene.tomato_center)) < 0.012
    with pytest.raises(ValueError):
        ApproachController(hint_policy(), builder, np.zeros(3), np.zeros(3), "left", q0, ApproachLimits(),
                           SafetyLimits(), period=1 / 30, held="left")


def test_the_tomato_arm_waiting_short_stops_there_while_the_branch_arm_arrives(sampler):
    scene = sampler.sample(1_000_030)
    builder = ObservationBuilder("relative")
    q0 = DEFAULT_MODEL.home_dual().copy()
    centre, short = np.asarray(scene.tomato_center), scene.tomato_radius + WAIT_SHORT_M
    ctl = ApproachController(hint_policy(), builder, centre, np.asarray(scene.branch_point), scene.tomato_arm,
                             q0, ApproachLimits(), SafetyLimits(), period=1 / 30, wait_short=short)
    t = 0 if scene.tomato_arm == "left" else 1
    q, stood = q0.copy(), None
    for _ in range(600):
        q = ctl.update(_reading(q))
        if ctl.waiting is not None and stood is None:
            stood = ctl.guard.q_cmd[6 * t: 6 * t + 6].copy()
        if stood is not None:  # from the cycle it stopped, the tomato arm is commanded nowhere else
            assert np.abs(ctl.guard.q_cmd[6 * t: 6 * t + 6] - stood).max() < 1e-9
        if ctl.finished:
            break
    assert ctl.status is None and ctl.finished and ctl.waiting == scene.tomato_arm
    d = float(np.linalg.norm(builder.kin.tcp(scene.tomato_arm, q[6 * t: 6 * t + 6])[:3, 3] - centre))
    assert short - 0.02 < d <= short + 1e-3, d  # stopped near the fruit, never into it
    b = 1 - t
    bp = builder.kin.tcp(other_arm(scene.tomato_arm), q[6 * b: 6 * b + 6])[:3, 3]
    assert np.linalg.norm(bp - np.asarray(scene.branch_point)) < 0.012  # the branch arm went all the way
    with pytest.raises(ValueError):
        ApproachController(hint_policy(), builder, centre, np.zeros(3), "left", q0, ApproachLimits(),
                           SafetyLimits(), period=1 / 30, held="right", wait_short=short)


@pytest.fixture(scope="module")
def truss_frame():
    from sim.camera import CameraConfig, depth_to_mm16, render
    from sim.scenebank import load_or_sample
    from sim.world import HarvestWorld

    scene = load_or_sample([1_000_008], tier="greenhouse")[0]
    world = HarvestWorld()
    world.load_scene(scene)
    cfg = CameraConfig()
    fr = render(world, cfg)
    world.close()
    return scene, Localizer(cfg.intrinsics, cfg.cam_to_robot()), depth_to_mm16(fr.depth), fr.mask


def test_the_next_fruit_hangs_from_the_held_peduncle(truss_frame):
    scene, loc, depth, mask = truss_frame
    first = loc.locate(depth, mask)
    assert isinstance(first, Target), getattr(first, "reason", "")
    ped = first.details["peduncle_points"]
    assert 0 < len(ped) <= 400
    centres = np.array([f.center for f in scene.truss.fruits])
    top = loc.locate_on(depth, mask, ped, first.branch_point)
    assert isinstance(top, Target)
    assert top.details["hanging"] >= 2
    assert np.allclose(top.branch_point, first.branch_point)  # the hold stays where it is
    assert np.linalg.norm(top.tomato_center - first.tomato_center) < 1e-9  # the same rule as the first look
    assert np.linalg.norm(centres - top.tomato_center, axis=1).min() < 0.006  # a fruit of this truss
    # "nearest": the fruit nearest the tool, whichever that is
    far = centres[np.argmin(centres[:, 2])] + np.array([0.0, 0.0, -0.05])
    near = loc.locate_on(depth, mask, ped, first.branch_point, order="nearest", tool=far)
    assert isinstance(near, Target)
    assert near.tomato_center[2] <= top.tomato_center[2]
    # a fruit tried before (its attempt failed) is left: the next one is another
    other = loc.locate_on(depth, mask, ped, first.branch_point, skip=[top.tomato_center])
    assert isinstance(other, Target) and np.linalg.norm(other.tomato_center - top.tomato_center) > 0.03
    assert np.linalg.norm(centres - other.tomato_center, axis=1).min() < 0.006
    # nothing hangs from a peduncle somewhere else
    gone = loc.locate_on(depth, mask, ped + np.array([0.0, 0.0, 1.0]), first.branch_point)
    assert isinstance(gone, NoTarget) and "held truss" in gone.reason
    # every fruit of it green: none to pick, and what was seen is the truss's fruits
    green = np.where(mask == CLASS_TOMATO, RIPENESS.index("green"), -1)
    unripe = loc.locate_on(depth, mask, ped, first.branch_point, green, ("ripe",))
    assert isinstance(unripe, NoTarget) and "ripe enough" in unripe.reason and "held truss" in unripe.reason
    assert set(unripe.seen) == {"green"} and 2 <= unripe.seen["green"] <= len(centres)
    ripe = loc.locate_on(depth, mask, ped, first.branch_point, np.where(green >= 0, RIPENESS.index("ripe"), -1),
                         ("ripe",))
    assert isinstance(ripe, Target) and np.linalg.norm(ripe.tomato_center - top.tomato_center) < 1e-9


def test_a_first_look_after_a_failed_try_takes_another_fruit_of_the_truss_if_it_has_one(truss_frame):
    scene, loc, depth, mask = truss_frame
    first = loc.locate(depth, mask)
    centres = np.array([f.center for f in scene.truss.fruits])
    other = loc.locate(depth, mask, avoid=[first.tomato_center])
    assert isinstance(other, Target) and np.linalg.norm(other.tomato_center - first.tomato_center) > 0.03
    assert np.linalg.norm(centres - other.tomato_center, axis=1).min() < 0.006  # of the same truss
    assert other.tomato_center[2] < first.tomato_center[2]  # the next one down
    # the truss offers no other: the failed one is taken again
    every = [np.asarray(f["center"]) for f in first.details["truss_fruits"]]
    again = loc.locate(depth, mask, avoid=every)
    assert isinstance(again, Target) and np.linalg.norm(again.tomato_center - first.tomato_center) < 1e-9


def test_a_fruit_hidden_behind_the_arm_is_remembered_and_one_gone_is_not(truss_frame):
    """After the first pick something near the camera (the arm holding the truss) hides every
    other fruit: the truss's fruits as the first look saw them are still the candidates, the
    highest first; where the camera sees through to the background instead, they are gone."""
    scene, loc, depth, mask = truss_frame
    first = loc.locate(depth, mask)
    memory = first.details["truss_fruits"]
    assert len(memory) >= 3 and all({"center", "radius", "ripeness", "confidence"} <= set(f) for f in memory)
    rest = [f for f in memory if np.linalg.norm(f["center"] - first.tomato_center) > 0.03]
    assert len(rest) == len(memory) - 1
    tomato = mask == CLASS_TOMATO
    hidden_d, hidden_m = depth.copy(), mask.copy()
    hidden_d[tomato], hidden_m[tomato] = 250, 0  # mm: an arm 25 cm from the camera, no fruit in sight
    nxt = loc.locate_on(hidden_d, hidden_m, first.details["peduncle_points"], first.branch_point, remembered=rest)
    assert isinstance(nxt, Target), getattr(nxt, "reason", "")
    assert nxt.details["remembered"] and nxt.details["hanging"] == 0
    highest = max(rest, key=lambda f: f["center"][2])
    assert np.allclose(nxt.tomato_center, highest["center"])
    assert len(nxt.details["truss_fruits"]) == len(rest) and all(f["hidden"] for f in nxt.details["truss_fruits"])
    # a green fruit hangs against the highest: its remembered place could be either, so not it
    staged = [{**f, "ripeness": "ripe"} for f in rest]
    top = max(staged, key=lambda f: f["center"][2])
    green = {**top, "ripeness": "green", "center": top["center"] + np.array([0.0, 2 * top["radius"] + 0.01, 0.0])}
    careful = loc.locate_on(hidden_d, hidden_m, first.details["peduncle_points"], first.branch_point,
                            pick=("ripe",), remembered=[*staged, green])
    assert isinstance(careful, NoTarget) or not np.allclose(careful.tomato_center, top["center"])
    gone_d = depth.copy()
    gone_d[tomato] = 1900  # mm: the background behind them
    gone = loc.locate_on(gone_d, hidden_m, first.details["peduncle_points"], first.branch_point, remembered=rest)
    assert isinstance(gone, NoTarget)
    # in plain view, the fruits seen now come first and the memory takes their new fits
    seen = loc.locate_on(depth, mask, first.details["peduncle_points"], first.branch_point, remembered=rest,
                         skip=[first.tomato_center])
    assert isinstance(seen, Target) and not seen.details["remembered"]
    assert not any(f.get("hidden") for f in seen.details["truss_fruits"])


def _fruit(outcome: str, cause: str | None = None) -> dict:
    return {"scene_id": "x", "outcome": outcome, "failure_state": "PICK" if cause else None,
            "failure_cause": cause, "tomato_arm": "left", "target": {}, "timings": {"PICK": 1.0}, "models": {}}


def test_trusses_are_recorded_with_their_fruits(tmp_path):
    db = tmp_path / "r.sqlite"
    store = RecordStore(db)
    store.add(_fruit("success"))  # a single-fruit attempt beside them
    store.add_truss({"truss_id": "t1", "outcome": "done", "end_cause": "no fruit left to pick", "order": "top-down",
                     "fruits": [_fruit("success"), _fruit("success")], "seen": {"ripe": 2, "green": 3},
                     "seen_last": {"green": 3}, "seconds": 14.0, "home_s": 2.0})
    store.add_truss({"truss_id": "t2", "outcome": "failed", "end_cause": "PICK: slipped", "order": "top-down",
                     "fruits": [_fruit("success"), _fruit("failed", "slipped")], "seen": {"ripe": 3},
                     "seen_last": {}, "seconds": 20.0})
    # a later fruit failed and was left; the truss went on, and its last look still sees that fruit
    store.add_truss({"truss_id": "t3", "outcome": "done", "end_cause": "no fruit left to pick", "order": "top-down",
                     "fruits": [_fruit("success"), _fruit("failed", "slipped"), _fruit("success")],
                     "seen": {"ripe": 3}, "seen_last": {"ripe": 1}, "seconds": 18.0})
    rows, trusses = store.attempts(), store.trusses()
    store.close()
    assert [r["truss_id"] for r in rows] == [None, "t1", "t1", "t2", "t2", "t3", "t3", "t3"]
    assert [(t["picked"], t["failed"]) for t in trusses] == [(2, 0), (1, 1), (2, 1)]
    s = truss_summary(trusses)
    assert s["trusses"] == 3 and s["fruits_picked"] == 5 and s["left_unripe"] == 3
    assert s["outcomes"] == {"done": 2, "failed": 1}
    assert s["seconds_per_fruit"]["p50"] == pytest.approx(9.0)  # 7, 20 and 9 s per fruit
    assert s["yield_per_truss"]["min"] == pytest.approx(0.5)  # t2: the failure ended it, 1 of 2
    assert s["yield_per_truss"]["p50"] == pytest.approx(2 / 3)  # t3: 2 of 3 (the left fruit counted once)
    assert truss_summary([]) is None


def test_a_truss_that_fails_to_record_leaves_nothing_half_written(tmp_path):
    store = RecordStore(tmp_path / "r.sqlite")
    with pytest.raises(KeyError):
        store.add_truss({"truss_id": "t", "outcome": "done", "fruits": [_fruit("success"), {"outcome": "success"}]})
    with pytest.raises(sqlite3.IntegrityError):
        store.add_truss({"truss_id": "t", "outcome": "nonsense", "fruits": []})
    assert store.attempts() == [] and store.trusses() == []
    store.close()


def test_an_older_database_gains_the_truss_table_and_keeps_its_rows(tmp_path):
    from controller.records import MIGRATIONS

    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    for v in (1, 2):
        for stmt in MIGRATIONS[v]:
            con.execute(stmt)
    con.execute("INSERT INTO attempts (started, scene_id, outcome, target_json, timings_json, models_json) "
                "VALUES (1.0, 'old', 'success', '{}', '{}', '{}')")
    con.execute("PRAGMA user_version=2")
    con.commit()
    con.close()
    ro = RecordStore(db, readonly=True)
    assert ro.trusses() == [] and len(ro.attempts()) == 1  # a report on it changes nothing
    ro.close()
    store = RecordStore(db)
    assert store.version() == 3 and store.attempts()[0]["truss_id"] is None and store.trusses() == []
    store.close()


def test_a_truss_harvest_on_the_rig_picks_and_brings_both_arms_home():
    """A one-fruit truss (a simple scene), `hold_first`: the tomato arm waits short of the fruit
    while the branch is closed on, then goes on to it, the one approach in two parts; the pick, the tomato arm to the bin
    alone, the next look (taken on the way to the bin, once the arm no longer hides the truss)
    finds nothing left, the branch arm lets go and comes home."""
    import dataclasses

    from rig.hil import SimulatedRig, hil_harvest_config
    from sim.scenebank import load_or_sample

    rig = SimulatedRig(render_process=True)
    try:
        cfg = dataclasses.replace(hil_harvest_config(), hold_first=True)
        h = rig.connect_controller(hint_policy(), config=cfg, truss=True)
        scene = load_or_sample([1_000_000])[0]
        rig.load(scene)
        time.sleep(0.1)
        looks, taken = [], h._taken_ahead

        def spy(att, ahead, deadline):
            got = taken(att, ahead, deadline)
            looks.append((dict(att.phases), ahead.look.q.copy() if ahead.look else None))
            return got
        h._taken_ahead = spy
        waited, stabilize = [], h._stabilize

        def spy_hold(att):  # where the tomato TCP stands as the branch jaws close
            q = rig.emu.shared.q
            k = 0 if att.tomato_arm == "left" else 1
            waited.append(float(np.linalg.norm(h.kin.tcp(att.tomato_arm, q[6 * k: 6 * k + 6])[:3, 3]
                                               - np.asarray(scene.tomato_center))))
            stabilize(att)
        h._stabilize = spy_hold
        res = h.harvest_truss("t")
        assert res.outcome == "done", (res.end_cause, [(a.failure_state, a.failure_cause) for a in res.fruits])
        assert res.picked == 1 and rig.picked and len(res.fruits) == 1
        # short of the fruit by its radius and WAIT_SHORT_M, within the close-in's 1 cm
        assert waited and waited[0] > scene.tomato_radius + WAIT_SHORT_M - 0.012, waited
        assert len(looks) == 1 and looks[0][0]["look_ahead"] == "taken", looks
        # asked for on the way: the tomato arm still away from the bin, and not in front of the truss
        q_asked = looks[0][1]
        k = 0 if res.fruits[0].tomato_arm == "left" else 1
        assert np.abs(q_asked[6 * k: 6 * k + 6] - DEFAULT_MODEL.home_dual()[6 * k: 6 * k + 6]).max() > np.radians(1)
        assert looks[0][0]["frame_ms"] < looks[0][0]["look_ahead_frame_ms"]
        assert list(res.fruits[0].timings) == ["PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE", "PICK", "RETREAT", "BIN"]
        assert res.home_s is not None and res.seconds > res.home_s
        q = rig.emu.shared.q
        assert np.abs(q - DEFAULT_MODEL.home_dual()).max() < np.radians(2.0)
        tomato = rig.grippers[res.fruits[0].tomato_arm]
        branch = rig.grippers[other_arm(res.fruits[0].tomato_arm)]
        assert branch.state == "OPEN" and tomato.state == "OPEN"
        # both jaws closed from where the approach pre-shaped them (this scene's fruit is too big for
        # less than wide open)
        target = res.fruits[0].target
        assert tomato.closed_from == [
            pytest.approx(min(preshape_width(target["tomato_radius"]), OPEN_WIDTH), abs=2e-3)]
        assert branch.closed_from == [pytest.approx(BRANCH_PRESHAPE_M, abs=2e-3)]
    finally:
        rig.close()


def test_a_first_fruit_that_fails_is_tried_again_from_home_with_a_fresh_look():
    """The first fruit's approach meets a protective stop: both arms back out home, and the fruit
    is tried again from a fresh look (`truss_first_tries`), and picked; with one try the truss
    ends there."""
    import dataclasses
    import threading

    from rig.hil import SimulatedRig, hil_harvest_config
    from sim.scenebank import load_or_sample

    scene = load_or_sample([1_000_000])[0]
    rig = SimulatedRig(render_process=True)
    try:
        for tries in (2, 1):
            cfg = dataclasses.replace(hil_harvest_config(), truss_first_tries=tries)
            h = rig.connect_controller(hint_policy(), config=cfg, truss=True)
            rig.load(scene)
            time.sleep(0.1)
            arm = rig.emu.left if scene.tomato_arm == "left" else rig.emu.right

            def stop_first_approach() -> None:
                deadline = time.monotonic() + 60
                while h.state != "APPROACH" and time.monotonic() < deadline:
                    time.sleep(0.01)
                time.sleep(0.3)
                arm.inject("protective_stop")

            threading.Thread(target=stop_first_approach, daemon=True).start()
            res = h.harvest_truss("t")
            outcomes = [(a.outcome, a.failure_state, a.phases.get("recovery")) for a in res.fruits]
            assert outcomes[0] == ("failed", "APPROACH", "home"), outcomes
            if tries == 2:
                assert len(res.fruits) == 2 and res.fruits[1].outcome == "success", outcomes
                assert res.outcome == "done" and res.picked == 1 and rig.picked and res.recovery is None
                assert [a.scene_id for a in res.fruits] == ["t/1", "t/2"]
            else:
                assert len(res.fruits) == 1 and res.outcome == "failed" and not rig.picked, outcomes
            assert np.abs(rig.emu.shared.q - DEFAULT_MODEL.home_dual()).max() < np.radians(2.0)
            rig._controller[0].leave_servo()
            for part in rig._controller:
                part.close()
            del rig._controller
    finally:
        rig.close()


def test_the_way_back_starts_behind_where_the_arms_stopped():
    from controller.harvester import backout_path

    path = [np.full(12, 0.01 * i) for i in range(50)]
    q = np.full(12, 0.303)  # stopped between points 30 and 31, commands up to 49 sent
    back = backout_path(path, q)
    assert len(back) == 30 and np.allclose(back[-1], path[29])  # nothing ahead of the stop is retraced
    assert backout_path(path[:1], q) == path[:1] and backout_path([], q) == []


def test_the_way_back_with_a_fruit_keeps_one_policy_step_a_cycle():
    from controller.harvester import paced

    step = np.radians(1.0)
    path = [np.zeros(12), np.full(12, np.radians(2.0)), np.full(12, np.radians(2.5)), np.full(12, np.radians(6.5))]
    out = paced(path, step)
    assert all(np.abs(b - a).max() <= step + 1e-12 for a, b in zip(out, out[1:]))
    assert len(out) == 1 + 2 + 5  # only as many put in between as the pace needs; 2.5° passed over
    assert np.allclose(out[-1], path[-1]) and np.allclose(out[2], path[1])
    # the arms at rest while they arrived (the approach's last points repeat) and the close-in's
    # creep are not walked one a cycle: no cycle of the way back stands still, and none crawls
    arrived = [np.full(12, np.radians(6.5 + 0.1 * k)) for k in range(1, 4)] + [np.full(12, np.radians(6.8))] * 8
    back = paced(list(reversed(path + arrived)), step)
    assert all(np.abs(b - a).max() >= 0.5 * step for a, b in zip(back, back[1:]))
    assert np.allclose(back[0], arrived[-1]) and np.allclose(back[-1], path[0])  # from where it stood, to the start
    assert len(back) == 1 + 5 + 3  # 6.8° to 2.5° (4.3°) and on to 0° (2.5°), 1° a cycle at most
    assert paced([], step) == [] and len(paced(path[:1], step)) == 1


def test_an_estop_mid_truss_stops_both_arms_and_the_record_keeps_the_pick(tmp_path):
    """The e-stop comes while the tomato arm carries its picked fruit to the bin: both arms stop
    where they are, nothing moves again until an operator resets it, and the truss's record says
    what happened to which fruit."""
    import threading

    from rig.hil import SimulatedRig
    from sim.scenebank import load_or_sample

    rig = SimulatedRig(render_process=True)
    try:
        h = rig.connect_controller(hint_policy(), truss=True)
        rig.load(load_or_sample([1_000_001])[0])
        time.sleep(0.1)

        def press() -> None:
            deadline = time.monotonic() + 60
            while h.state != "BIN" and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
            rig.emu.right.inject("estop")

        threading.Thread(target=press, daemon=True).start()
        res = h.harvest_truss("t")
        att = res.fruits[0]
        assert res.outcome == "failed" and att.failure_state == "BIN", (att.failure_state, att.failure_cause)
        assert att.timings.get("PICK") and rig.picked  # the fruit came off before the stop
        assert res.recovery.startswith("stuck")  # an e-stop needs an operator: no recovery motion
        q0 = rig.emu.shared.q.copy()
        time.sleep(0.5)
        assert np.abs(rig.emu.shared.q - q0).max() < 1e-6  # neither arm moves
        store = RecordStore(tmp_path / "r.sqlite")  # as the service records it
        store.add_truss({**res.__dict__, "fruits": [dict(a.__dict__) for a in res.fruits]})
        (row,) = store.trusses()
        (rec,) = store.attempts()
        store.close()
        assert row["outcome"] == "failed" and "BIN" in row["end_cause"]
        assert rec["failure_state"] == "BIN" and rec["timings"]["PICK"] > 0
    finally:
        rig.emu.right.inject("release_estop")
        rig.close()


@pytest.mark.slow
def test_a_later_fruit_that_fails_is_left_and_the_truss_goes_on():
    """A greenhouse truss (the simulator's masks: every fruit a candidate): the second fruit's
    approach meets a protective stop; the tomato arm alone backs out to the bin, the branch stays
    held, and the truss goes on with another fruit."""
    import dataclasses
    import threading

    from rig.hil import SimulatedRig, hil_harvest_config
    from sim.scenebank import load_or_sample

    rig = SimulatedRig(render_process=True)
    try:
        cfg = dataclasses.replace(hil_harvest_config(), truss_max_fruits=2)
        h = rig.connect_controller(hint_policy("goal", "goal"), config=cfg, truss=True)
        scene = load_or_sample([1_000_002], tier="greenhouse")[0]
        rig.load(scene)
        time.sleep(0.1)
        tomato = rig.emu.left if scene.tomato_arm == "left" else rig.emu.right

        def stop_second_approach() -> None:
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                if h.state == "APPROACH" and rig.picked_fruits:
                    time.sleep(0.3)
                    tomato.inject("protective_stop")
                    return
                time.sleep(0.01)

        threading.Thread(target=stop_second_approach, daemon=True).start()
        res = h.harvest_truss("t")
        outcomes = [(a.outcome, a.failure_state) for a in res.fruits]
        assert outcomes[0] == ("success", None) and outcomes[1] == ("failed", "APPROACH"), outcomes
        assert res.fruits[1].phases["recovery"] == "bin"
        assert len(res.fruits) == 3 and res.outcome == "done", (res.end_cause, outcomes)  # two picked: enough
        assert res.picked >= 2 and len(rig.picked_fruits) >= 2
        assert rig.grippers[other_arm(res.fruits[0].tomato_arm)].state == "OPEN"  # let go only at the end
    finally:
        rig.close()


def test_a_later_fruit_is_left_only_after_its_last_try():
    """One failed try at a fruit leaves it a candidate; a second within 3 cm of the first (the
    truss swung a little) leaves it; a failure at another fruit counts for that one alone."""
    from controller.truss_harvest import tried_out

    a, a_swung, b = np.array([0.6, 0.0, 0.4]), np.array([0.6, 0.02, 0.39]), np.array([0.6, 0.1, 0.3])
    assert tried_out([], 2) == [] and tried_out([a], 2) == []
    left = tried_out([a, b, a_swung], 2)
    assert len(left) == 2 and all(np.linalg.norm(p - a) < 0.03 for p in left)
    assert len(tried_out([a, b], 1)) == 2


def test_a_fruit_seen_too_poorly_is_passed_over_for_the_next_not_the_end_of_the_truss():
    """A fruit of the held truss half hidden by the holding arm fits too poorly to go for
    (`min_confidence`): the same look's next fruit is taken; only when none fits well enough does
    the truss end, and the record says why."""
    from types import SimpleNamespace

    from controller.harvester import Attempt, HarvestConfig
    from controller.truss_harvest import TrussHarvester

    poor, good = np.array([0.6, 0.0, 0.45]), np.array([0.6, 0.05, 0.35])
    calls = []

    def localizer_factory(intrinsics, cam_to_robot):
        def locate_on(depth, mask, peduncle, grasp, ripeness, pick, order, tool, skip, skip_radius, remembered):
            calls.append([np.asarray(p) for p in skip])
            left = [c for c in fruits if all(np.linalg.norm(c[0] - p) > skip_radius for p in skip)]
            if not left:
                return NoTarget("no fruit to pick hangs from the held truss")
            centre, conf = max(left, key=lambda c: c[0][2])  # top-down
            return Target(centre, 0.03, np.asarray(grasp), np.zeros(3), conf, details={"seen": {"ripe": len(left)}})
        return SimpleNamespace(locate_on=locate_on)

    h = TrussHarvester.__new__(TrussHarvester)
    h.cfg, h.localizer_factory, h._why_none = HarvestConfig(), localizer_factory, None
    h._enter = lambda state, att: 0.0
    h._leave = lambda state, t0, att: None
    h._bounded = lambda fn, deadline: fn()
    h._remember_look = lambda frame: None
    frame = SimpleNamespace(intrinsics=None, cam_to_robot=np.eye(4), depth_mm=None, stamp=0.0)
    h._look = lambda att, deadline, ahead: (frame, None, np.zeros((1, 1)))

    fruits = [(poor, 0.1), (good, 0.8)]
    att = Attempt(scene_id="t/2")
    nxt = h._perceive_next(att, np.zeros((0, 3)), np.array([0.6, 0.0, 0.5]), "top-down", np.zeros(3))
    assert nxt is not None and np.allclose(nxt.tomato_center, good)
    assert att.phases["weak_fits_passed"] == 1 and len(calls) == 2

    fruits = [(poor, 0.1)]
    att = Attempt(scene_id="t/3")
    assert h._perceive_next(att, np.zeros((0, 3)), np.array([0.6, 0.0, 0.5]), "top-down", np.zeros(3)) is None
    assert "1 seen with confidence below" in h._why_none, h._why_none
