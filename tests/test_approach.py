"""The approach controller and the harvest state machine against a fake dual-arm driver.

No sockets, no simulator: the fake arms follow each command exactly (or refuse it), the fake
grippers log what they were asked, the fake camera hands out a frame of a chosen age and the
localizer returns targets the arms can reach from home by a few degrees of base yaw.
"""

from __future__ import annotations

import math
import time
import types
from dataclasses import dataclass, field

import numpy as np
import pytest

from controller.approach import ApproachController, ApproachLimits, Phase, Reading
from controller.drivers import ArmDriver, ArmState, DriverError, DualArmDriver
from controller.expert import hint_policy
from controller.harvester import HarvestConfig, Harvester
from controller.kinematics import DualArmKinematics
from controller.observation import ObservationBuilder
from controller.perception import Target
from controller.robot_model import DEFAULT_MODEL
from controller.safety import SafetyLimits, Status
from controller.smoothing import Smoother

KIN = DualArmKinematics()
HOME = DEFAULT_MODEL.home_dual()


def reachable_targets(yaw_deg: float = 6.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tomato for the left arm, branch point for the right arm, the joints that reach both)."""
    goal = HOME.copy()
    goal[0] += math.radians(yaw_deg)
    goal[6] += math.radians(yaw_deg)
    return KIN.tcp("left", goal[:6])[:3, 3], KIN.tcp("right", goal[6:])[:3, 3], goal


class FakeArm(ArmDriver):
    """An arm that is exactly where it was last commanded, with the handshake's bookkeeping."""

    def __init__(self, name: str, q: np.ndarray) -> None:
        self.name, self.q = name, np.array(q, float)
        self.connected = self.powered = self.enabled = self.in_servo = False
        self.protective = False
        self.commands: list[np.ndarray] = []
        self.refuse_after: int | None = None  # refuse commands after this many (a protective stop)
        self.streaming = False

    def connect(self) -> None:
        self.connected = True

    def power_on(self) -> None:
        self.powered = True

    def enable(self) -> None:
        if not self.powered:
            raise DriverError("not powered")
        self.enabled = True

    def enter_servo(self) -> None:
        if not self.enabled or self.protective:
            raise DriverError("not enabled")
        self.in_servo = self.streaming = True

    def leave_servo(self) -> None:
        self.in_servo = self.streaming = False

    def clear_error(self) -> None:
        self.protective = False

    def state(self) -> ArmState:
        return ArmState(q=self.q.copy(), powered=self.powered, enabled=self.enabled, in_servo=self.in_servo,
                        protective_stop=self.protective, error_code="0x0F0034" if self.protective else "0x0",
                        stamp=time.monotonic(), link_ok=self.connected)

    def command(self, q_target: np.ndarray) -> None:
        if not self.in_servo:
            raise DriverError(f"{self.name}: not in servo mode")
        if self.refuse_after is not None and len(self.commands) >= self.refuse_after:
            self.protective, self.in_servo, self.streaming = True, False, False
            self.refuse_after = None  # one contact; cleared by clear_error
            raise DriverError(f"{self.name}: protective stop")
        self.commands.append(np.array(q_target, float))
        self.q = np.array(q_target, float)

    def stop(self) -> None:
        pass

    def close(self) -> None:
        self.connected = False


class FakeGrippers:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []
        self.twists: list[int] = []  # each DETACH's way
        self.opened_to: list[tuple[str, float | None]] = []  # each OPEN's width (None: wide open)
        self.states = {"tomato": "OPEN", "branch": "OPEN"}

    def bind(self, tomato_arm: str) -> None:
        self.calls.append(("bind", tomato_arm))

    def close_on_object(self, node: str, timeout: float = 2.0, **_) -> None:
        self.calls.append(("close", node))
        self.states[node] = "HOLDING"

    def detach(self, timeout: float = 3.0, twist: int = 1) -> None:
        self.calls.append(("detach", "tomato"))
        self.twists.append(twist)
        self.states["tomato"] = "DETACHED"

    def open(self, node: str, timeout: float = 2.0, clear: float | None = None, width: float | None = None) -> None:
        self.calls.append(("open", node))
        self.opened_to.append((node, width))
        self.states[node] = "OPEN"

    def preshape(self, node: str, width: float) -> None:
        self.calls.append(("preshape", node))

    def send(self, node: str, command: str, **_) -> int:
        self.calls.append((command.lower(), node))
        return 0

    def state(self, node: str):
        return types.SimpleNamespace(state=self.states[node], width=0.12 if self.states[node] == "OPEN" else 0.01)


@dataclass
class Frame:
    stamp: float
    rgb: np.ndarray = field(default_factory=lambda: np.zeros((2, 2, 3), np.uint8))
    depth_mm: np.ndarray = field(default_factory=lambda: np.zeros((2, 2), np.uint16))
    mask: np.ndarray = field(default_factory=lambda: np.zeros((2, 2), np.uint8))
    intrinsics: object = None
    cam_to_robot: np.ndarray = field(default_factory=lambda: np.eye(4))


class FakeCamera:
    def __init__(self, age_s: float = 0.0) -> None:
        self.age_s = age_s

    def get_frame(self) -> Frame:
        return Frame(stamp=time.monotonic() - self.age_s)


def localizer_for(tomato: np.ndarray, branch: np.ndarray):
    target = Target(tomato_center=tomato, tomato_radius=0.05, branch_point=branch, branch_axis=np.array([0, 0, 1.0]),
                    confidence=1.0)

    class Localizer:
        def __init__(self, *_):
            pass

        def locate(self, depth, mask):
            return target

    return Localizer


def make_harvester(camera_age: float = 0.0, start: np.ndarray | None = None, policy=None,
                   config: HarvestConfig | None = None):
    tomato, branch, _ = reachable_targets()
    tomato[1] = max(tomato[1], branch[1] + 0.01)  # the paper's rule then gives the tomato to the left arm
    arms = DualArmDriver(FakeArm("left", (HOME if start is None else start)[:6]),
                         FakeArm("right", (HOME if start is None else start)[6:]))
    arms.startup()
    grippers = FakeGrippers()
    h = Harvester(arms, grippers, FakeCamera(camera_age), policy or hint_policy(), localizer_for(tomato, branch),
                  config=config or HarvestConfig())
    return h, arms, grippers


# ---------------------------------------------------------------------------- approach controller
def run_controller(ctl: ApproachController, q: np.ndarray, cycles: int = 400, reading=None) -> list[Phase]:
    phases = [ctl.phase]
    for _ in range(cycles):
        r = reading(q) if reading else Reading(q=q, age=0.0, estop=False, protective_stop=False, link_ok=True)
        q = ctl.update(r)
        if ctl.phase is not phases[-1]:
            phases.append(ctl.phase)
        if ctl.finished:
            break
    return phases


def controller(policy, q0=HOME, limits: ApproachLimits | None = None) -> ApproachController:
    tomato, branch, _ = reachable_targets()
    return ApproachController(policy, ObservationBuilder("relative"), tomato, branch, "left", q0,
                              limits or ApproachLimits(), SafetyLimits(), period=1 / 30)


@pytest.mark.parametrize("radius_mm, branch_mm, cycles, ends_by",
                         [(15.0, 15.0, 30, "radius"), (15.0, 5.0, 30, "radius"), (5.0, 5.0, 8, "cycle cap")])
def test_the_phases_run_in_order_and_the_arms_arrive(radius_mm, branch_mm, cycles, ends_by):
    limits = ApproachLimits(close_in_radius=radius_mm / 1000, branch_close_in_radius=branch_mm / 1000,
                            close_in_cycles=cycles)
    ctl = controller(hint_policy(), limits=limits)
    phases = run_controller(ctl, HOME.copy())
    assert phases == [Phase.POLICY, Phase.CLOSE_IN, Phase.HOLD, Phase.DONE]
    assert ctl.status is None
    err = ctl._tcp_error(ctl.goal)
    assert err < limits.stop_radius  # the close-in moved the command closer than where the policy stopped
    tomato, branch = ctl.tcp_distances(ctl.goal)  # the tomato arm is the left
    if ends_by == "radius":
        assert tomato <= limits.close_in_radius + 1e-9 and branch <= limits.branch_close_in_radius + 1e-9
        assert 1 <= ctl.close_in_cycles < limits.close_in_cycles
    else:
        assert err > limits.close_in_radius and ctl.close_in_cycles == limits.close_in_cycles


def test_every_command_keeps_the_step_bound_and_the_joint_margin():
    ctl = controller(lambda obs: np.full(12, 3.0))  # a policy that pushes every joint past full speed
    q, lo, hi = HOME.copy(), ctl.guard.lower, ctl.guard.upper
    v_max = DEFAULT_MODEL.arm.max_joint_speed / 30
    for _ in range(200):
        before = ctl.guard.q_cmd.copy()
        q_next = ctl.update(Reading(q=q, age=0.0, estop=False, protective_stop=False, link_ok=True))
        assert np.abs(ctl.guard.q_cmd - before).max() <= ctl.guard.limits.step_bound + 1e-12
        assert np.all(ctl.guard.q_cmd >= lo - 1e-12) and np.all(ctl.guard.q_cmd <= hi + 1e-12)
        assert np.abs(q_next - q).max() <= v_max  # the smoothed command: never faster than the joints can go
        q = q_next
    assert "JOINT_LIMIT" in ctl.statuses  # the push ran into the margin and was held there


def policy_run(steps: int) -> tuple[list[np.ndarray], int, float]:
    """The hint policy's approach at `steps` policy steps a cycle: the integrator's joints each
    POLICY cycle, the cycles to CLOSE_IN, and the most the integrator led the sent joints (rad)."""
    ctl = controller(hint_policy(), limits=ApproachLimits(policy_steps=steps))
    q, points, lead = HOME.copy(), [], 0.0
    for k in range(400):
        q = ctl.update(Reading(q=q, age=0.0, estop=False, protective_stop=False, link_ok=True))
        if ctl.phase is not Phase.POLICY:
            return points, k + 1, lead
        points.append(ctl.guard.q_cmd.copy())
        lead = max(lead, float(np.abs(ctl.guard.q_cmd - ctl.smoother.position).max()))
    raise AssertionError("the policy phase did not end")


def test_two_policy_steps_a_cycle_walk_the_one_step_path_faster():
    one, n1, _ = policy_run(1)
    two, n2, lead = policy_run(2)
    assert n2 <= 0.7 * n1  # about twice as fast once the smoother has caught up
    j = 0  # every cycle's joints lie on the one-step path, in its order
    for q in two:
        d = [float(np.abs(q - p).max()) for p in one[j:]]
        k = int(np.argmin(d))
        assert d[k] < 1e-9
        j += k + 1
    lim = ApproachLimits()
    assert lead <= lim.max_lead + 1e-9  # the commanded joints never run far ahead of the sent ones
    assert lead > math.radians(1.0) + 1e-6  # and the second step was taken (one step alone leads by ≤ 1°)


@pytest.mark.parametrize("steps", [1, 2])
def test_arms_that_lag_as_the_jaka_stream_does_stay_within_the_default_following_error(steps):
    """The arms modelled as the JAKA driver's stream moves them (controller/jaka/driver.py: ruckig
    at 8 ms, its default limits) towards each cycle's command: a 40° approach at the robot PC's
    default limits ends without HALT_TRACKING, at one or two policy steps a cycle."""
    from controller.jaka.driver import JakaTcpDriver

    drv = JakaTcpDriver()
    tomato, branch, _ = reachable_targets(40.0)
    ctl = ApproachController(hint_policy(), ObservationBuilder("relative"), tomato, branch, "left", HOME,
                             ApproachLimits(policy_steps=steps), SafetyLimits(), period=1 / 30)
    arms = Smoother(HOME, period=DEFAULT_MODEL.arm.servo_period, v_max=drv.v_max, a_max=drv.accel, j_max=drv.jerk)
    q = HOME.copy()
    for _ in range(400):
        cmd = ctl.update(Reading(q=q, age=0.0, estop=False, protective_stop=False, link_ok=True))
        for _ in range(round((1 / 30) / DEFAULT_MODEL.arm.servo_period)):
            q = arms.step(cmd)
        if ctl.finished:
            break
    assert ctl.phase is Phase.DONE and ctl.status is None, ctl.statuses


def test_the_guard_bounds_a_cycle_by_its_policy_steps():
    ctl = controller(lambda obs: np.full(12, 3.0), limits=ApproachLimits(policy_steps=3))
    assert math.isclose(ctl.guard.limits.step_bound, 3 * SafetyLimits().step_bound)
    assert math.isclose(ctl.guard.limits.max_tracking_error, 3 * SafetyLimits().max_tracking_error)
    with pytest.raises(ValueError, match="policy_steps"):
        ApproachLimits(policy_steps=0)


def test_a_nan_from_the_policy_halts_where_the_arms_are():
    ctl = controller(lambda obs: np.full(12, np.nan))
    phases = run_controller(ctl, HOME.copy())
    assert phases == [Phase.POLICY, Phase.HALTED]
    assert ctl.status is Status.HALT_INVALID
    assert np.allclose(ctl.smoother.halt(), HOME, atol=1e-9)


@pytest.mark.parametrize("fault, status", [("protective_stop", Status.HALT_PROTECTIVE_STOP),
                                           ("estop", Status.HALT_ESTOP), ("link", Status.HALT_LINK_LOST),
                                           ("stale", Status.HALT_STALE_STATE)])
def test_a_fault_in_the_reading_halts_with_its_cause_and_stays_halted(fault, status):
    ctl = controller(hint_policy())
    n = {"k": 0}

    def reading(q):
        n["k"] += 1
        bad = n["k"] == 5  # one bad reading, then healthy ones again
        return Reading(q=q, age=1.0 if bad and fault == "stale" else 0.0, estop=bad and fault == "estop",
                       protective_stop=bad and fault == "protective_stop", link_ok=not (bad and fault == "link"))

    phases = run_controller(ctl, HOME.copy(), reading=reading)
    assert phases == [Phase.POLICY, Phase.HALTED]
    assert ctl.status is status
    assert ctl.statuses[status.value] >= 1 and "OK" in ctl.statuses


# ---------------------------------------------------------------------------- the harvest state machine
def test_a_harvest_runs_every_state_and_returns_home():
    h, arms, grippers = make_harvester()
    att = h.harvest("fake-1")
    assert att.outcome == "success", (att.failure_state, att.failure_cause)
    assert list(att.timings) == ["PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE", "PICK", "RETREAT", "RELEASE", "HOME"]
    assert att.tomato_arm == "left"
    # the assigned arm's end effector takes the fruit; the approach pre-shapes the jaws round what
    # each is to close on
    assert grippers.calls == [("bind", "left"), ("preshape", "tomato"), ("preshape", "branch"), ("close", "branch"),
                              ("close", "tomato"), ("detach", "tomato"), ("open", "branch"), ("open", "tomato")]
    assert grippers.twists == [1] and att.phases["twist"] == 1  # no other fruit seen: the positive way
    assert np.abs(arms.joints() - HOME).max() < math.radians(0.5)
    assert h.state == "IDLE"


def test_an_old_frame_is_not_approached():
    h, arms, _ = make_harvester(camera_age=5.0)
    att = h.harvest("fake-old-frame")
    assert (att.failure_state, att.failure_cause.split(":")[0]) == ("APPROACH", "HALT_STALE_PERCEPTION")
    assert all(not a.commands for a in arms.arms.values())  # the arms never moved


def test_arms_away_from_home_are_refused_before_perceiving():
    start = HOME.copy()
    start[2] += math.radians(10)
    h, arms, grippers = make_harvester(start=start)
    att = h.harvest("fake-away")
    assert att.failure_state == "PREPARE" and "from home" in att.failure_cause
    assert "PERCEIVE" not in att.timings and all(not a.commands for a in arms.arms.values())


def test_the_jaws_open_among_the_plant_only_as_wide_as_they_came_in():
    """A failed close: the recovery opens each gripper to the width its jaws came in at (their
    pads would sweep into the fruits beside if wider); without pre-shaped jaws, wide open."""
    from controller.endeffectors.client import GripperError
    from controller.harvester import BRANCH_PRESHAPE_M, preshape_width

    h, _, grippers = make_harvester()

    def close_on_nothing(node: str, timeout: float = 2.0, **_) -> None:
        grippers.calls.append(("close", node))
        if node == "tomato":
            raise GripperError("tomato gripper closed on nothing")
        grippers.states[node] = "HOLDING"
    grippers.close_on_object = close_on_nothing
    att = h.harvest("fake-miss")
    assert (att.failure_state, att.phases["recovery"]) == ("PICK", "home"), (att.failure_cause, att.phases)
    r = att.target["tomato_radius"]
    assert grippers.opened_to == [("tomato", pytest.approx(preshape_width(r))), ("branch", BRANCH_PRESHAPE_M)]
    wide, _, fake = make_harvester(config=HarvestConfig(preshape_jaws=False))
    tomato = types.SimpleNamespace(tomato_radius=r)
    wide._ready_jaws("tomato", tomato)  # an approach without pre-shaped jaws: they came in wide open
    wide._open_at_plant("tomato")
    assert fake.opened_to == [("tomato", None)]


def test_a_refused_command_mid_approach_halts_and_the_recovery_backs_out_home():
    h, arms, grippers = make_harvester()
    arms.arms["right"].refuse_after = 8
    att = h.harvest("fake-protective")
    assert (att.failure_state, att.failure_cause) == ("APPROACH", "HALT_PROTECTIVE_STOP")
    assert "driver_error" in att.statuses
    assert ("open", "tomato") in grippers.calls and ("open", "branch") in grippers.calls
    # the recovery cleared the stop, made a fresh handshake and walked the path back
    right = arms.arms["right"]
    assert not right.protective and right.in_servo
    assert np.abs(arms.joints() - HOME).max() < math.radians(0.5)


def test_a_slow_perception_step_shows_progress_only_until_its_time_out():
    h, _, _ = make_harvester()
    pets: list[float] = []
    h.healthy = lambda: pets.append(time.monotonic())
    t0 = time.monotonic()
    assert h._bounded(lambda: time.sleep(0.6) or "frame", t0 + 10.0) == "frame"
    during = [p for p in pets if p < t0 + 0.6]
    assert len(during) >= 4  # a pet every 0.1 s while the step ran
    pets.clear()
    t0 = time.monotonic()
    h._bounded(lambda: time.sleep(0.6), t0 + 0.2)  # a step past its time-out: the pets stop
    assert pets and max(pets) < t0 + 0.35
