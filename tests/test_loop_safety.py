"""Safety guard, smoother and the real-time loop (with an injectable clock where timing matters)."""

from __future__ import annotations

import ctypes
import errno
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.loop import RealtimeLoop
from controller.robot_model import DEFAULT_MODEL
from controller.safety import Inputs, SafetyGuard, SafetyLimits, Status
from controller.smoothing import Smoother

HOME = DEFAULT_MODEL.home_dual()


def fresh(dq, **kw):
    base = dict(q_meas=HOME, dq=dq, state_age=0.01, perception_age=0.1, policy_age=0.01)
    base.update(kw)
    return Inputs(**base)


def test_ok_and_step_bound_keeps_direction():
    g = SafetyGuard()
    dq = np.zeros(12)
    dq[0], dq[3] = math.radians(4.0), math.radians(-2.0)
    q, s = g.check(fresh(dq))
    assert s is Status.JOINT_BOUND
    step = q - HOME
    assert abs(step).max() == pytest.approx(math.radians(1.0))
    assert step[3] / step[0] == pytest.approx(-0.5)


@pytest.mark.parametrize("kw,cause", [
    ({"dq": np.full(12, np.nan)}, Status.HALT_INVALID),
    ({"dq": None}, Status.HALT_STALE_POLICY),
    ({"policy_age": 0.5}, Status.HALT_STALE_POLICY),
    ({"state_age": 0.5}, Status.HALT_STALE_STATE),
    ({"perception_age": 5.0}, Status.HALT_STALE_PERCEPTION),
    ({"estop": True}, Status.HALT_ESTOP),
    ({"protective_stop": True}, Status.HALT_PROTECTIVE_STOP),
    ({"link_ok": False}, Status.HALT_LINK_LOST),
])
def test_each_halt_has_its_one_cause_and_latches(kw, cause):
    g = SafetyGuard()
    args = {"dq": np.zeros(12)}
    args.update(kw)
    q, s = g.check(fresh(**args))
    assert s is cause and s.is_halt
    np.testing.assert_array_equal(q, HOME)
    # a later, different problem does not change the cause; a clean cycle does not clear it
    _, s2 = g.check(fresh(np.zeros(12), estop=True))
    _, s3 = g.check(fresh(np.zeros(12)))
    assert s2 is cause and s3 is cause
    g.reset()
    g.seed(HOME)
    assert g.check(fresh(np.zeros(12)))[1] is Status.OK


def test_tracking_error_halts():
    g = SafetyGuard()
    g.seed(HOME)
    far = HOME.copy()
    far[2] += 0.2
    assert g.check(fresh(np.zeros(12), q_meas=far))[1] is Status.HALT_TRACKING


def test_joint_limit_margin():
    g = SafetyGuard(SafetyLimits(limit_margin=math.radians(2)))
    q = HOME.copy()
    q[1] = DEFAULT_MODEL.arm.upper[1] - math.radians(2.5)
    g.seed(q)
    dq = np.zeros(12)
    dq[1] = math.radians(1.0)
    out, s = g.check(fresh(dq, q_meas=q))
    assert s is Status.JOINT_LIMIT
    assert out[1] <= DEFAULT_MODEL.arm.upper[1] - math.radians(2) + 1e-12


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=12, max_size=12))
def test_guard_output_is_always_within_limits(values):
    g = SafetyGuard()
    q, s = g.check(fresh(np.array(values)))
    assert np.all(np.isfinite(q))
    assert np.abs(q - HOME).max() <= math.radians(1.0) + 1e-12
    assert np.all(q >= g.lower - 1e-12) and np.all(q <= g.upper + 1e-12)
    if not np.all(np.isfinite(values)):
        assert s is Status.HALT_INVALID


def test_smoother_is_jerk_limited_and_halts_without_a_velocity_step():
    sm = Smoother(HOME)
    target = HOME + math.radians(20)
    vel = []
    for _ in range(20):
        sm.step(target)
        vel.append(sm.velocity.copy())
    assert np.abs(vel[-1]).max() > 0
    for _ in range(40):
        sm.halt()
        vel.append(sm.velocity.copy())
    assert sm.stopped
    dv = np.abs(np.diff(np.array(vel), axis=0)).max()
    assert dv <= math.radians(300) / 30 + 1e-9  # velocity changes by at most a_max per period


def test_new_smoother_limits_carry_the_motion_on_without_a_step():
    """A walk that goes on at other limits (the way back: among the leaves, then faster) keeps
    moving: no stop between, the speed changes within the acceleration limit."""
    sm = Smoother(np.zeros(1), v_max=math.radians(45))
    goal = np.array([math.radians(60)])
    vel = []
    for _ in range(15):
        sm.step(goal)
        vel.append(float(sm.velocity[0]))
    assert vel[-1] == pytest.approx(math.radians(45), rel=1e-3)
    sm.set_limits(v_max=math.radians(90))
    for _ in range(40):
        sm.step(goal)
        vel.append(float(sm.velocity[0]))
        if sm.stopped:
            break
    assert max(vel) == pytest.approx(math.radians(90), rel=1e-3)
    assert min(vel[:-1]) > 0  # never at rest before the goal
    assert sm.position[0] == pytest.approx(goal[0], abs=1e-6)
    assert np.abs(np.diff(vel)).max() <= math.radians(300) / 30 + 1e-9


def test_smoother_lag_is_a_few_cycles():
    sm = Smoother(np.zeros(1))
    n = 0
    while abs(sm.step(np.array([math.radians(1.0)]))[0] - math.radians(1.0)) > 1e-4 and n < 100:
        n += 1
    assert n <= 6


def test_round_off_at_rest_does_not_wedge_ruckig():
    """The state a servo stream logged in `bench hil`: at the target, with 1e-17 velocities and a
    -5e-15 acceleration left over. ruckig refuses that input; it must be scrubbed, and a refused
    input must never be fed again (the stream held for 179 cycles before the fix)."""
    from ruckig import InputParameter, OutputParameter, Result, Ruckig

    from controller.smoothing import scrub

    q = [-0.06917633456213612, 1.544991848500131, -1.782273051056343, 0.9508723421958465,
         -2.253810103865192, 0.3147733653944821]
    inp, out = InputParameter(6), OutputParameter(6)
    inp.current_position = q
    inp.current_velocity = [0, 2.8e-17, 1.4e-17, 1.1e-16, 2.8e-17, -2.8e-17]
    inp.current_acceleration = [0, 0, 0, -5.329070518200751e-15, 0, 0]
    inp.target_position = [q[0] - 1e-17, q[1], q[2] - 1e-15, q[3], q[4], q[5]]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.57] * 6, [6.28] * 6, [125.7] * 6
    scrub(inp)
    assert Ruckig(6, 0.008).update(inp, out) in (Result.Working, Result.Finished)
    sm = Smoother(np.array(q))
    sm.inp.current_velocity = [float("nan")] * 6  # a refused input: held at rest, then fine again
    held = sm.step(np.array(q) + 0.01)
    assert np.allclose(held, q) and sm.errors == 1
    assert np.abs(sm.step(np.array(q) + 0.01) - q).max() > 0 and sm.errors == 1


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_loop_keeps_absolute_deadlines_and_skips_overruns():
    clock = FakeClock()
    loop = RealtimeLoop(30.0, clock=clock, sleep=clock.sleep)
    starts = []

    def cycle(timer):
        starts.append(clock.t)
        with timer.phase("infer"):
            clock.t += 0.080 if len(starts) == 5 else 0.002  # one cycle overruns by > 2 periods
        return len(starts) < 20

    stats = loop.run(cycle)
    p = 1 / 30
    assert stats.missed_cycles == 2
    assert all(abs(((s - 100.0) / p) - round((s - 100.0) / p)) < 1e-6 for s in starts), "on the grid"
    assert all(b - a >= p - 1e-9 for a, b in zip(starts, starts[1:])), "never a burst"
    assert stats.cycles == 20 and "infer" in loop.timer.stats()


def _locked_kib() -> int:
    """VmLck of this process (kB): memory held by mlock / mlockall."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


def test_loop_real_clock_has_small_lateness():
    """On the real clock and the real kernel: whatever the process may do (root, CAP_SYS_NICE,
    RLIMIT_MEMLOCK or none of them), the report says exactly what the loop got, and it is undone."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    seen = []

    def cycle(timer):
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, _locked_kib()))

    loop = RealtimeLoop(100.0)
    stats = loop.run(cycle, max_cycles=30, realtime=True)
    r = stats.report()
    assert r["cycles"] == 30 and r["wake_lateness_ms"]["p50"] < 5.0
    rt = r["realtime"]
    assert set(rt) == {"sched_fifo", "mlockall"}, rt  # both attempted; no private keys leak out
    policies = {s[:2] for s in seen}
    if rt["sched_fifo"].startswith("ok"):
        assert rt["sched_fifo"] == "ok (priority 40)"
        assert policies == {(os.SCHED_FIFO, 40)}, f"reported {rt['sched_fifo']!r}, ran under {policies}"
    else:
        assert re.fullmatch(r"not permitted: .+", rt["sched_fifo"]), rt
        assert policies == {before}, f"reported {rt['sched_fifo']!r}, ran under {policies}"
    if rt["mlockall"] == "ok":
        assert min(s[2] for s in seen) > 0, "mlockall reported ok but nothing was locked"
    else:
        assert re.fullmatch(r"not permitted: .+", rt["mlockall"]), rt
    # restored afterwards (the loop returns into a longer-lived process)
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    if rt["mlockall"] == "ok":
        assert _locked_kib() == 0, "munlockall not called after the loop"


class FakeLibc:
    """What `apply_realtime` loads with ctypes.CDLL: mlockall succeeds or fails with `errno`."""

    def __init__(self, errno_: int = 0) -> None:
        self.errno, self.calls = errno_, []

    def mlockall(self, flags):
        self.calls.append(("mlockall", flags))
        if self.errno:
            ctypes.set_errno(self.errno)
            return -1
        return 0

    def munlockall(self):
        self.calls.append(("munlockall",))
        return 0


@pytest.fixture
def fake_rt(monkeypatch):
    """Scheduler and libc calls recorded instead of made; `refuse` makes both fail as without
    CAP_SYS_NICE and with RLIMIT_MEMLOCK = 0."""
    import controller.loop as loop_mod

    state = {"sched": [], "refuse": False, "libc": None, "policy": (os.SCHED_OTHER, 0)}

    def setscheduler(pid, policy, param):
        state["sched"].append((pid, policy, param.sched_priority))
        if state["refuse"]:
            raise PermissionError(errno.EPERM, "Operation not permitted")
        state["policy"] = (policy, param.sched_priority)

    def cdll(name, use_errno=False):
        assert name == "libc.so.6"
        if state["libc"] is None:
            state["libc"] = FakeLibc(errno.EPERM if state["refuse"] else 0)
        return state["libc"]

    monkeypatch.setattr(loop_mod.os, "sched_setscheduler", setscheduler)
    monkeypatch.setattr(loop_mod.os, "sched_getscheduler", lambda pid: state["policy"][0])
    monkeypatch.setattr(loop_mod.os, "sched_getparam", lambda pid: os.sched_param(state["policy"][1]))
    monkeypatch.setattr(loop_mod.ctypes, "CDLL", cdll)
    return state


def test_realtime_report_says_what_was_obtained_and_undoes_it(fake_rt):
    during = []
    stats = RealtimeLoop(200.0).run(lambda t: during.append(fake_rt["policy"]), max_cycles=3, realtime=True)
    assert stats.report()["realtime"] == {"sched_fifo": "ok (priority 40)", "mlockall": "ok"}
    assert during == [(os.SCHED_FIFO, 40)] * 3
    # SCHED_FIFO set once and the previous policy put back; memory locked (current + future) and unlocked
    assert fake_rt["sched"] == [(0, os.SCHED_FIFO, 40), (0, os.SCHED_OTHER, 0)]
    assert fake_rt["libc"].calls == [("mlockall", 3), ("munlockall",)]


def test_realtime_report_names_what_was_refused_and_why(fake_rt):
    fake_rt["refuse"] = True
    stats = RealtimeLoop(200.0).run(lambda t: None, max_cycles=3, realtime=True)
    rt = stats.report()["realtime"]
    assert rt == {"sched_fifo": "not permitted: [Errno 1] Operation not permitted",
                  "mlockall": f"not permitted: [Errno {errno.EPERM}] {os.strerror(errno.EPERM)}"}
    # nothing obtained, so nothing to undo: one refused attempt each, no restore, no munlockall
    assert fake_rt["sched"] == [(0, os.SCHED_FIFO, 40)]
    assert fake_rt["libc"].calls == [("mlockall", 3)]
    assert fake_rt["policy"] == (os.SCHED_OTHER, 0)


def test_realtime_false_attempts_nothing(fake_rt):
    stats = RealtimeLoop(200.0).run(lambda t: None, max_cycles=3, realtime=False)
    assert stats.report()["realtime"] == {}
    assert fake_rt["sched"] == [] and fake_rt["libc"] is None, "realtime=False touched the scheduler or libc"


def test_the_loop_never_runs_a_full_collection():
    """Old-generation garbage survives a loop (a full collection stalls every thread: the drivers'
    feed and servo streams included) and goes at the next full collection outside it."""
    import gc
    import weakref

    class Node:
        pass

    gc.collect()
    a, b = Node(), Node()
    a.other, b.other = b, a  # a cycle: only the collector frees it
    gc.collect()  # ... now in the oldest generation
    alive = weakref.ref(a)
    del a, b
    was = gc.isenabled()
    RealtimeLoop(200.0).run(lambda t: None, max_cycles=5)
    assert alive() is not None, "the loop ran a full collection"
    assert gc.isenabled() == was and not gc.get_freeze_count()
    gc.collect()
    assert alive() is None
