"""The rig's scene clock: when the plant in front of the robot is swapped for the next one."""

from __future__ import annotations

import math

from rig.scene_clock import SceneClock

AWAY, HOME = math.radians(20.0), 0.0


def test_a_try_again_from_home_within_the_dwell_keeps_the_scene():
    """The arms come home after a failed try and set out again 2 s later: with a 6 s dwell the
    scene goes on; once they stay home 6 s it is over, and its time ends when they came home."""
    c = SceneClock(0.0, scene_timeout=100.0, advance_on_home=True, home_dwell=6.0)
    assert c.update(AWAY, False, 5.0) == (False, False)
    assert c.update(HOME, False, 10.0) == (False, False)  # home after the first try
    assert c.update(HOME, False, 12.0) == (False, False)
    assert c.update(AWAY, False, 12.5) == (False, False)  # the second try sets out
    assert c.update(HOME, True, 30.0) == (False, False)
    assert c.update(HOME, True, 35.9) == (False, False)
    assert c.update(HOME, True, 36.0) == (True, False)
    assert c.elapsed(36.0, True) == 30.0
    c.next(40.0)
    assert c.update(HOME, False, 41.0) == (False, False)  # a new scene: the arms have not left home yet


def test_without_a_dwell_the_scene_ends_as_the_arms_arrive_and_idle_scenes_time_out():
    c = SceneClock(0.0, scene_timeout=100.0, idle_timeout=25.0, advance_on_home=True)
    c.update(AWAY, False, 1.0)
    assert c.update(HOME, False, 9.0) == (True, False) and c.elapsed(9.0, True) == 9.0
    idle = SceneClock(0.0, scene_timeout=100.0, idle_timeout=25.0)
    assert idle.update(HOME, False, 24.0) == (False, False)
    assert idle.update(HOME, False, 26.0) == (False, True)  # never left home: over, timed out
    stuck = SceneClock(0.0, scene_timeout=100.0)
    stuck.update(AWAY, False, 1.0)
    assert stuck.update(AWAY, False, 101.0) == (False, True) and stuck.elapsed(101.0, False) == 101.0


def test_a_scene_timed_from_its_first_look_leaves_out_the_pause_before_it():
    """The controller pauses 1 s after the plant is put there, looks, and is home 9 s after the
    look: 9 s from the first look (a look from the scene before does not count; the time-outs
    still run from when the plant was put there)."""
    c = SceneClock(10.0, scene_timeout=100.0, advance_on_home=True, from_first_look=True)
    c.looked(9.5)  # the last scene's
    assert c.start == 10.0
    c.looked(11.0)
    c.looked(14.0)  # a later look keeps the first
    c.update(AWAY, False, 12.0)
    assert c.update(HOME, True, 20.0) == (True, False) and c.elapsed(20.0, True) == 9.0
    c.next(30.0)
    assert c.first_look is None and c.start == 30.0
    plain = SceneClock(10.0, advance_on_home=True)
    plain.looked(11.0)
    plain.update(AWAY, False, 12.0)
    assert plain.update(HOME, True, 20.0) == (True, False) and plain.elapsed(20.0, True) == 10.0
    assert SceneClock(0.0, scene_timeout=5.0, from_first_look=True).update(HOME, False, 6.0) == (False, True)


def test_a_scenes_render_wait_is_that_of_the_attempts_begun_within_it():
    from rig.bench_truss import render_wait

    attempts = [{"started": 100.0, "phases": {"frame_ms": 1500.0}}, {"started": 110.0, "phases": {"frame_ms": 1200.0}},
                {"started": 131.0, "phases": {"frame_ms": 900.0}}, {"started": 112.0, "phases": {}}]
    assert abs(render_wait(attempts, 100.0, 130.0) - 2.7) < 1e-9  # the third began after the scene
    assert render_wait(attempts, 200.0, 230.0) == 0.0


def test_state_medians_split_first_fruits_from_later_ones():
    from rig.bench_truss import state_medians

    first = {"PERCEIVE": 1.5, "ASSIGN": 0.0, "APPROACH": 3.0, "STABILIZE": 0.7, "PICK": 0.8, "RETREAT": 0.7, "BIN": 2.5}
    later = [{"PERCEIVE": p, "APPROACH": 2.5, "PICK": 0.8, "RETREAT": 0.8, "BIN": 2.0} for p in (0.2, 0.6, 1.0)]
    got = state_medians([{"timings": first}] + [{"timings": t} for t in later])
    assert got["first"] == {"n": 1, **first}
    assert got["later"]["n"] == 3 and got["later"]["PERCEIVE"] == 0.6 and list(got["later"])[1:] == list(later[0])
    assert state_medians([]) == {"first": {"n": 0}, "later": {"n": 0}}
