"""The harvest state machine and its 30 Hz approach loop (read → observe → infer → guard → smooth → write).

perceive → assign arms (paper rule) → approach with the policy → close the branch gripper
(stabilise) → close the tomato gripper and detach (pick) → retreat → release → home.
Every state has a time-out; every failure halts the arms, opens the grippers and, after a short
pause, retreats along the path the arms came (recovery; a protective stop is cleared first), and
the attempt records exactly one failure cause. An attempt only starts with the arms at home.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.approach import ApproachController, ApproachLimits, Phase, Reading, approach_smoothing
from controller.controls import HOME_CAUSE
from controller.drivers import DriverError, DualArmDriver
from controller.endeffectors.client import EndEffectorClient, GripperError
from controller.kinematics import DualArmKinematics
from controller.lookahead import LookAhead
from controller.loop import RealtimeLoop
from controller.observation import ObservationBuilder
from controller.obstacles import ObstacleCloud, cloud_from_depth
from controller.perception import NoTarget, Target
from controller.robot_model import DEFAULT_MODEL
from controller.route import DEFAULT_ROUTE
from controller.safety import SafetyLimits, Status
from controller.smoothing import Smoother
from controller.task import DEFAULT_TASK, assign_arms
from controller.tracking import TargetTracker, TrackingLimits
from controller.twist import twist_way

log = logging.getLogger("controller.harvester")

STATES = ("PERCEIVE", "ASSIGN", "APPROACH", "STABILIZE", "PICK", "RETREAT", "RELEASE", "HOME")
#: frames asked for in one look before the camera counts as failed (a time-out or a dropped
#: connection is asked again, on a fresh connection)
FRAME_TRIES = 3
#: a look taken ahead (controller.lookahead) is used while its frame is younger than this share of
#: `safety.max_perception_age_s`: the rest is for the localisation before the approach starts
LOOK_AHEAD_AGE = 0.6


@dataclass
class HarvestConfig:
    timeouts: dict = field(default_factory=lambda: {"PERCEIVE": 5.0, "APPROACH": 14.0, "STABILIZE": 3.0,
                                                    "PICK": 5.0, "RETREAT": 6.0, "RELEASE": 3.0, "HOME": 20.0,
                                                    "BIN": 20.0})
    #: when each approach phase ends (controller/approach.py)
    approach: ApproachLimits = field(default_factory=ApproachLimits)
    #: re-perceiving the targets during the approach (controller/tracking.py; config `tracking.*`)
    tracking: TrackingLimits = field(default_factory=TrackingLimits)
    #: arms farther than this from home (rad, any joint) are not where an attempt may start
    home_tol: float = math.radians(2.0)
    #: after a failure the arms stand still this long (s) before backing out: the plant stops
    #: swinging, and the halt is never confused with the recovery motion
    recover_pause_s: float = 0.5
    #: a new contact on the way back (the arms lag their recorded path and may brush what they
    #: passed on the way in) stops them again: cleared and retried this many times
    recover_retries: int = 3
    retreat_steps: int = 20  # recorded points walked back after the pick
    #: close the branch gripper on the peduncle before the pick (False: the branch arm goes to the
    #: branch but does not hold it; config `harvest.stabilize`, `harvest bench hil --no-stabilize`)
    stabilize: bool = True
    #: ripeness stages picked (controller.classes.RIPENESS; config `harvest.pick`); fruits at
    #: other stages are left and counted in the attempt's phases["fruits_seen"]
    pick: tuple[str, ...] = ("ripe",)
    #: a fruit counts as ripe only when the segmenter's mean probability of ripe over its pixels is
    #: at least this (config `harvest.ripe_min_probability`; below it the fruit is turning)
    ripe_min_probability: float = 0.7
    min_confidence: float = 0.2
    #: a whole truss (controller/truss_harvest.py; config `harvest.truss_*`): the order the fruits
    #: are picked in ("top-down" | "nearest"), the most fruits one truss may give, how many later
    #: fruits may fail before the truss ends, the tries at its first fruit (each from home with a
    #: fresh look) and at each later one (then it is left), and the joint speed (rad/s, at most the
    #: arms' rating) of the ways back to the bin and home
    truss_order: str = "top-down"
    truss_max_fruits: int = 8
    truss_max_failures: int = 3
    truss_first_tries: int = 3
    truss_fruit_tries: int = 2
    return_speed: float = math.radians(90)
    #: truss mode: the joint speed (rad/s, at most the arms' rating) of the branch arm's way home
    #: once it has let the truss go, its jaws empty (config `harvest.home_speed_deg_s`)
    home_speed: float = math.radians(150)
    #: truss mode: take the next fruit's look on the way to the bin (controller/lookahead.py)
    look_ahead: bool = True
    #: truss mode: the tomato arm stops short of the first fruit until the branch is held, then
    #: goes on to it (config `harvest.hold_first`; `TrussHarvester._reach`)
    hold_first: bool = False
    #: the goal hint goes around the plant the look's depth cloud shows (controller/route.py;
    #: config `harvest.route`; policies whose observation has the goal hint)
    route: bool = True
    #: each approach takes the tomato jaws to a width round the fruit (`preshape_width`) and the
    #: first one the branch jaws round the peduncle (`BRANCH_PRESHAPE_M`; config
    #: `harvest.preshape_jaws`), not wide open: the closes are shorter
    preshape_jaws: bool = True
    rate_hz: float = DEFAULT_TASK.rate_hz
    realtime: bool = False
    #: the robot PC's limits (the config schema's defaults); the simulated rig passes its own
    safety: SafetyLimits = field(default_factory=SafetyLimits)


class AttemptFailed(Exception):
    def __init__(self, state: str, cause: str) -> None:
        super().__init__(f"{state}: {cause}")
        self.state, self.cause = state, cause


@dataclass
class Attempt:
    scene_id: str
    outcome: str = "running"  # "success" | "failed"
    failure_state: str | None = None
    failure_cause: str | None = None
    tomato_arm: str | None = None
    target: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)  # s per state
    approach_cycles: int = 0
    statuses: dict = field(default_factory=dict)  # status code → cycles
    loop: dict = field(default_factory=dict)
    phases: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)
    trace: list = field(default_factory=list)  # measured joints during the approach (rad)


#: m: how far the pre-shaped jaws stand off what they are to close on, each side (the TCP's
#: close-in radius, 1 cm, and the perception's error on the fruit's radius)
PRESHAPE_MARGIN_M = 0.015
#: m: the thickest peduncle the branch jaws are pre-shaped for (ApproachLimits: 8-15 mm)
PEDUNCLE_MAX_M = 0.015


def preshape_width(tomato_radius: float) -> float:
    """The jaw width (m) an approach pre-shapes the tomato gripper to: the fruit's diameter (from
    `tomato_radius`, m) and `PRESHAPE_MARGIN_M` each side."""
    return 2.0 * float(tomato_radius) + 2.0 * PRESHAPE_MARGIN_M


#: m: the jaw width the first approach pre-shapes the branch gripper to: the thickest peduncle's
#: and `PRESHAPE_MARGIN_M` each side
BRANCH_PRESHAPE_M = PEDUNCLE_MAX_M + 2.0 * PRESHAPE_MARGIN_M


def thinned(points: list[np.ndarray], speed: float, period: float) -> list[np.ndarray]:
    """Every k-th of the joint `points` (rad), the last kept, so that one a `period` (s) walks
    them at `speed` (rad/s) on the joint that moves most between two of them."""
    steps = [float(np.abs(b - a).max()) for a, b in zip(points, points[1:])]
    stride = max(1, int(speed * period / max(max(steps, default=0.0), 1e-6)))
    return points[::stride] + ([points[-1]] if (len(points) - 1) % stride else [])


def paced(points: list[np.ndarray], step: float) -> list[np.ndarray]:
    """The joint `points` (rad) walked at `step` (rad) on the joint that moves most from one to
    the next: points put in between, on the straight joint line, where they lie farther apart
    (the approach took several policy steps a cycle), and points nearer than a step to the one
    kept before them passed over (the arms at rest while they arrived, the close-in's creep: one
    a cycle, they would stand still), the last point kept. Walked one a cycle, the way back with
    a fruit in hand keeps the pace the policy was trained at (one step a cycle)."""
    if not points:
        return []
    out = [np.asarray(points[0], float)]
    for b in points[1:]:
        a, b = out[-1], np.asarray(b, float)
        d = float(np.abs(b - a).max())
        if step > 0 and d < step - 1e-9:
            continue
        n = int(np.ceil(d / step - 1e-9)) if step > 0 else 1
        out += [a + (b - a) * (k / n) for k in range(1, n)] + [b]
    last = np.asarray(points[-1], float)
    if len(points) > 1 and not np.array_equal(out[-1], last):
        out.append(last)
    return out


def backout_path(path: list[np.ndarray], q: np.ndarray) -> list[np.ndarray]:
    """The part of the commanded `path` (joints, rad) behind where the arms stopped at `q`.

    The arms lag their commands and halt short of the last ones, so the points past the one
    nearest `q` lie ahead: retracing them would first drive on into what stopped the arms
    (through a thin leaf and back onto it). The nearest point itself may be ahead too, so the
    way back starts one before it.
    """
    if len(path) < 2:
        return list(path)
    k = int(np.argmin([np.abs(p - q).max() for p in path]))
    return list(path[:max(k, 1)])


class Harvester:
    def __init__(self, arms: DualArmDriver, grippers: EndEffectorClient, camera, policy: Callable,
                 localizer_factory: Callable, segment: Callable | None = None, layout: str = "relative",
                 config: HarvestConfig | None = None, models: dict | None = None,
                 on_status: Callable[[str], None] | None = None, healthy: Callable[[], None] | None = None,
                 on_perceived: Callable | None = None) -> None:
        """`on_status(state)`: every state entered; `healthy()`: a healthy cycle (the watchdog);
        `on_perceived(frame, mask, ripeness, result)`: each PERCEIVE's frame, class mask, ripeness
        map (or None) and the localizer's Target or NoTarget. Each callback must return at once
        (the live status only keeps references; controller/status.py)."""
        self.arms, self.grippers, self.camera, self.policy = arms, grippers, camera, policy
        self.localizer_factory = localizer_factory
        self.segment = segment  # (rgb, depth) → class mask; None = use the mask the simulator sends
        self.cfg = config or HarvestConfig()
        self.kin = DualArmKinematics()
        self.home = DEFAULT_MODEL.home_dual()  # rad, where every attempt starts and ends
        self.builder = ObservationBuilder(layout, self.kin, route=DEFAULT_ROUTE if self.cfg.route else None)
        #: the plant as the last PERCEIVE saw it (the obstacle layout's, and the routing goal hint's)
        self.look_cloud: ObstacleCloud | None = None
        #: m: the width each gripper's jaws came in at on its last approach (None: wide open);
        #: at the plant they open no wider (`_open_at_plant`)
        self.came_in: dict[str, float | None] = {}
        self.models = models or {}
        self.on_status = on_status or (lambda s: None)
        self.healthy = healthy or (lambda: None)
        self.on_perceived = on_perceived
        if hasattr(grippers, "on_wait"):  # gripper waits are progress too (bounded by their time-outs)
            grippers.on_wait = lambda: self.healthy()
        self.state = "IDLE"
        self.stop_requested = False
        #: the operator's "home now" (controller/controls.py): the attempt fails with HOME_CAUSE at
        #: its next check before the pick and recovers home; the fruit already picked goes home anyway
        self.home_requested = False
        #: the approach's loop while it runs (its counters are read live by the status thread)
        self.current_loop: RealtimeLoop | None = None
        self.attempt: Attempt | None = None
        self.attempt_started: float | None = None
        self._camera_lock = threading.Lock()  # one frame request at a time (PERCEIVE, the tracker)
        self._segment_lock = threading.Lock()  # and one segmentation (the segmenter's buffers are its own)
        self.look_s = 0.0  # s, what the last look took (frame and segmentation)
        #: m, robot frame: where tries just failed; PERCEIVE chooses a fruit there only when the
        #: truss offers no other (the truss harvest's first fruit, `TrussHarvester`)
        self.avoid: list[np.ndarray] = []
        self.last_camera: tuple | None = None  # (intrinsics, camera→robot) of the last frame
        self._look_q: np.ndarray | None = None  # rad, the joints as a look taken ahead was asked for

    # ------------------------------------------------------------------ helpers
    def _enter(self, state: str, attempt: Attempt) -> float:
        self.state = state
        self.on_status(state)
        log.info("%s: %s", attempt.scene_id, state)
        return time.monotonic()

    def _leave(self, state: str, t0: float, attempt: Attempt) -> None:
        took = time.monotonic() - t0
        # a state entered twice in one attempt (a truss's first fruit: two looks, two approaches)
        # counts both times; each time has its own time-out
        attempt.timings[state] = round(attempt.timings.get(state, 0.0) + took, 4)
        if took > self.cfg.timeouts.get(state, math.inf):
            raise AttemptFailed(state, "timeout")

    def _joints(self) -> tuple[np.ndarray, float, dict]:
        states = self.arms.states()
        q = np.concatenate([states["left"].q, states["right"].q])
        age = max(s.age for s in states.values())
        return q, age, states

    def _tcp_errors(self, q12: np.ndarray, targets: dict[str, np.ndarray]) -> dict[str, float]:
        out = {}
        for k, arm in enumerate(("left", "right")):
            out[arm] = float(np.linalg.norm(self.kin.tcp(arm, q12[6 * k: 6 * k + 6])[:3, 3] - targets[arm]))
        return out

    def prepare(self) -> None:
        """Make both arms ready to stream: a fresh servo handshake where a stream is not running.

        Refuses (AttemptFailed) during an e-stop: that needs an operator. A protective stop is
        cleared first; a lost link is reconnected.
        """
        for name, d in self.arms.arms.items():
            self.healthy()
            s = d.state()
            if s.estop:
                raise AttemptFailed("PREPARE", f"{name} arm in e-stop: operator reset needed")
            if getattr(d, "streaming", s.in_servo) and not d.fault:
                continue
            try:
                if not s.link_ok or (d.fault and "link lost" in d.fault):
                    d.reconnect()
                if s.protective_stop or s.error_code not in ("0x0", "0", ""):
                    d.clear_error()
                d.fault = None
                if not d.state().enabled:
                    d.power_on()
                    d.enable()
                d.enter_servo()
            except DriverError as exc:
                raise AttemptFailed("PREPARE", f"{name} arm not ready: {exc}") from None

    # ------------------------------------------------------------------ the attempt
    def harvest(self, scene_id: str) -> Attempt:
        att = Attempt(scene_id=scene_id, models=self.models)
        self.attempt, self.attempt_started = att, time.time()  # read by the live status (unix s)
        path: list[np.ndarray] = []  # commanded joints from home, filled as the approach streams them
        try:
            target = self._reach(att, path)
            t0 = self._enter("PICK", att)
            self._gripper(lambda: self.grippers.close_on_object("tomato", timeout=2.0))
            self._detach(att, target)
            self._leave("PICK", t0, att)
            back = paced(list(reversed(path)), self.builder.task.dq_max)  # the fruit in hand: one step a cycle
            t0 = self._enter("RETREAT", att)
            self._follow(back[: self.cfg.retreat_steps], "RETREAT", gentle=True)
            self._check_fruit_in_hand("RETREAT")
            self._leave("RETREAT", t0, att)
            t0 = self._enter("RELEASE", att)
            self._gripper(lambda: self.grippers.open("branch"))
            self._leave("RELEASE", t0, att)
            t0 = self._enter("HOME", att)
            self._follow(back[self.cfg.retreat_steps:], "HOME", gentle=True)
            self._gripper(lambda: self.grippers.open("tomato"))  # the fruit goes into the bin at home
            self._leave("HOME", t0, att)
            att.outcome = "success"
        except AttemptFailed as exc:
            att.outcome, att.failure_state, att.failure_cause = "failed", exc.state, exc.cause
            log.warning("%s failed in %s: %s", scene_id, exc.state, exc.cause)
            att.phases["recovery"] = self._recover(path)
        self.state = "IDLE"
        self.on_status("IDLE")
        return att

    def _reach(self, att: Attempt, path: list[np.ndarray]) -> Target:
        """PREPARE, PERCEIVE, ASSIGN, APPROACH and STABILIZE: from home to both arms at their
        targets, the branch held (`cfg.stabilize`); `path` receives the approach. Returns the
        perceived target; AttemptFailed on the way."""
        target = self._look_from_home(att)
        self._assign(att, target)
        self._approach(att, target, path)
        self._stabilize(att)
        return target

    def _look_from_home(self, att: Attempt) -> Target:
        """PREPARE and PERCEIVE: the arms ready at home, the target of a fresh look."""
        self.prepare()
        self._check_home()
        target = self._perceive(att)
        self._check_interrupt("PERCEIVE")
        return target

    def _assign(self, att: Attempt, target: Target) -> None:
        """ASSIGN: the arm that takes the fruit (the paper's rule), its end effector bound to it."""
        t0 = self._enter("ASSIGN", att)
        att.tomato_arm = assign_arms(target.tomato_center, target.branch_point)
        self.grippers.bind(att.tomato_arm)  # that arm's end effector takes the fruit, the other's the branch
        self._leave("ASSIGN", t0, att)
        self._check_interrupt("ASSIGN")

    def _stabilize(self, att: Attempt) -> None:
        """STABILIZE: the branch gripper closes on the peduncle (`cfg.stabilize`)."""
        t0 = self._enter("STABILIZE", att)
        if self.cfg.stabilize:
            self._gripper(lambda: self.grippers.close_on_object("branch", timeout=self.cfg.timeouts["STABILIZE"]))
        self._leave("STABILIZE", t0, att)
        self._check_interrupt("STABILIZE")

    def _check_fruit_in_hand(self, state: str) -> None:
        """After the pick's retreat the tomato gripper still holds something (DETACHED or
        HOLDING with an object): jaws that closed on empty mean the fruit slipped out."""
        try:
            s = self.grippers.state("tomato")
        except GripperError as exc:
            raise AttemptFailed(state, f"gripper: {exc}") from None
        if s.state not in ("DETACHED", "HOLDING"):
            raise AttemptFailed(state, f"the fruit is not in the tomato gripper (gripper {s.state})")

    def _check_interrupt(self, state: str) -> None:
        """A stop (SIGTERM) or the operator's "home now" ends the attempt here."""
        if self.stop_requested:
            raise AttemptFailed(state, "stop requested")
        if self.home_requested:
            raise AttemptFailed(state, HOME_CAUSE)

    def _detach(self, att: Attempt, target: Target) -> None:
        """DETACH the fruit in the tomato jaws, the wrist turned the way whose swing keeps it
        farthest from the truss's other fruits as the look saw them (`controller.twist`; the
        attempt's phases["twist"] says which)."""
        q, _, _ = self._joints()
        k = 0 if att.tomato_arm == "left" else 1
        tcp = self.kin.tcp(att.tomato_arm, q[6 * k: 6 * k + 6])
        way = twist_way(tcp[:3, 2], tcp[:3, 3], target.tomato_radius, target.details.get("truss_fruits", []),
                        jaw=tcp[:3, 0], peduncle=target.details.get("peduncle_points"))
        att.phases["twist"] = way
        self._gripper(lambda: self.grippers.detach(timeout=self.cfg.timeouts["PICK"], twist=way))

    def _gripper(self, fn) -> None:
        try:
            fn()
        except GripperError as exc:
            raise AttemptFailed(self.state, f"gripper: {exc}") from None

    def _bounded(self, fn: Callable, deadline: float):
        """Run `fn()` (a blocking step of perception: the camera, the segmenter, the geometry) while
        a helper thread keeps showing progress, but only until `deadline` (monotonic s), the
        state's time-out: a step slower than a watchdog interval is not a hang, one that outlives
        its time-out is (the pets stop, systemd acts)."""
        done = threading.Event()

        def pet() -> None:
            while not done.wait(0.1) and time.monotonic() < deadline:
                self.healthy()

        helper = threading.Thread(target=pet, name="perceive-progress", daemon=True)
        helper.start()
        try:
            return fn()
        finally:
            done.set()
            helper.join(timeout=1.0)

    def _look(self, att: Attempt, deadline: float, ahead: LookAhead | None = None):
        """One frame and its class mask and ripeness map (None without a ripeness-telling
        segmenter), within `deadline` (monotonic s); the waits go into the attempt's phases. A
        frame the camera fails to send (a time-out, a dropped connection) is asked for again, at
        most `FRAME_TRIES` times in all, while the deadline allows. `ahead`: a look already under
        way (`controller.lookahead`), taken when it gives a frame young enough for the approach
        (`LOOK_AHEAD_AGE`), else a look is taken now."""
        self._look_q = None
        if ahead is not None:
            got = self._taken_ahead(att, ahead, deadline)
            if got is not None:
                return got
        tf = time.perf_counter()
        for k in range(FRAME_TRIES):
            try:
                frame = self._bounded(self._frame, deadline)
                break
            except Exception as exc:  # CameraError and socket errors
                if k + 1 == FRAME_TRIES or time.monotonic() >= deadline or self.stop_requested:
                    raise AttemptFailed("PERCEIVE", f"camera: {exc}") from None
                log.warning("camera: %s; asking again", exc)
                att.phases["frame_retries"] = k + 1
        att.phases["frame_ms"] = 1000 * (time.perf_counter() - tf)  # waiting for the camera's frame
        self.last_camera = (frame.intrinsics, frame.cam_to_robot)
        self.healthy()
        if self.segment is not None:
            ts = time.perf_counter()
            mask, ripeness = self._bounded(lambda: self._segment(frame), deadline)
            att.phases["segment_ms"] = 1000 * (time.perf_counter() - ts)
        elif frame.mask is not None:
            mask, ripeness = frame.mask, None
        else:
            raise AttemptFailed("PERCEIVE", "no segmenter configured and the camera sends no mask")
        self.look_s = time.perf_counter() - tf
        self.healthy()
        return frame, mask, ripeness

    def _taken_ahead(self, att: Attempt, ahead: LookAhead, deadline: float):
        """The look `ahead` took, as `_look` returns it, or None (failed, still out at the
        deadline, or older than `LOOK_AHEAD_AGE` of the approach's frame-age limit by now);
        what it took and what this waited for it go into the attempt's phases."""
        tw = time.perf_counter()
        look = ahead.wait(deadline - time.monotonic(), tick=self.healthy)
        waited = 1000 * (time.perf_counter() - tw)
        if look is None:
            att.phases["look_ahead"] = ahead.error or "still out"
            return None
        age = time.monotonic() - look.frame.stamp
        if not age <= LOOK_AHEAD_AGE * self.cfg.safety.max_perception_age:
            att.phases["look_ahead"] = f"{age:.2f} s old"
            return None
        att.phases.update(look_ahead="taken", frame_ms=waited, look_ahead_frame_ms=1000 * look.frame_s,
                          segment_ms=1000 * look.segment_s, look_ahead_lead_ms=1000 * (tw - ahead.asked))
        self._look_q = look.q
        self.look_s = look.frame_s + look.segment_s
        self.last_camera = (look.frame.intrinsics, look.frame.cam_to_robot)
        return look.frame, look.mask, look.ripeness

    def _start_look(self, q: np.ndarray) -> LookAhead:
        """A look under way in the background from now (the joints `q`, rad, as it is asked for)."""
        segment = self._segment if self.segment is not None else (lambda fr: (fr.mask, None))
        return LookAhead(self._frame, segment, q)

    def _perceive(self, att: Attempt) -> Target:
        t0 = self._enter("PERCEIVE", att)
        deadline = time.monotonic() + self.cfg.timeouts["PERCEIVE"]
        frame, mask, ripeness = self._look(att, deadline)
        tg = time.perf_counter()
        localizer = self.localizer_factory(frame.intrinsics, frame.cam_to_robot)
        result = self._bounded(lambda: self._locate(localizer, frame, mask, ripeness), deadline)
        att.phases["geometry_ms"] = 1000 * (time.perf_counter() - tg)
        if self.on_perceived is not None:
            try:
                self.on_perceived(frame, mask, ripeness, result)
            except Exception as exc:  # the live view must never fail an attempt
                log.warning("live status: %s", exc)
        seen = result.seen if isinstance(result, NoTarget) else result.details.get("seen", {})
        if seen:
            att.phases["fruits_seen"] = dict(seen)
        if isinstance(result, NoTarget):
            raise AttemptFailed("PERCEIVE", f"no target: {result.reason}")
        if result.confidence < self.cfg.min_confidence:
            raise AttemptFailed("PERCEIVE", f"no target: confidence {result.confidence:.2f} too low")
        att.target = {"tomato_center": result.tomato_center.tolist(), "tomato_radius": result.tomato_radius,
                      "branch_point": result.branch_point.tolist(), "confidence": result.confidence}
        if result.details.get("ripeness"):
            att.target["ripeness"] = result.details["ripeness"]
        self._perceived_at = frame.stamp
        self._remember_look(frame)
        self._leave("PERCEIVE", t0, att)
        return result

    def _remember_look(self, frame) -> None:
        """Keep the plant as this frame shows it (`controller.obstacles`) for the next approach's
        observation, when the policy's layout reads one or its goal hint routes around the plant; the
        arms are where they were for the frame (where they were as a look-ahead asked for it, or are now)."""
        if not self.builder.uses_obstacles:
            return
        q = self._look_q if self._look_q is not None else self._joints()[0]
        self.look_cloud = None  # a frame that gives no cloud leaves none behind from an earlier look
        try:
            raw = cloud_from_depth(np.asarray(frame.depth_mm, float) / 1000.0, frame.intrinsics, frame.cam_to_robot,
                                   self.builder.obstacle_spec)
            self.look_cloud = ObstacleCloud.from_look(raw, self.kin, q, self.builder.obstacle_spec)
        except (ValueError, TypeError, AttributeError) as exc:  # a frame whose depth does not fit its camera
            raise AttemptFailed("PERCEIVE", f"obstacle cloud: {exc}") from None

    def _stop_tracker(self, tracker: TargetTracker, att: Attempt) -> None:
        """Wait (showing progress) for the tracker's frame in flight, up to two camera time-outs;
        a frame still out then is recorded, and the camera lock keeps the next request behind it."""
        deadline = time.monotonic() + 2.0 * getattr(self.camera, "timeout", 2.0) + 2.0
        while not tracker.stop(timeout=0.1):
            self.healthy()
            if time.monotonic() > deadline:
                log.warning("%s: the tracker's last frame is still being perceived", att.scene_id)
                att.phases["tracking_thread_alive"] = True
                return

    def _segment(self, frame) -> tuple[np.ndarray, np.ndarray | None]:
        """(class mask, per-pixel ripeness ids or None) of a frame: a segmenter that finds fruit
        instances and their ripeness (`segment`) gives both, a plain one only the mask."""
        with self._segment_lock:  # one at a time: a look taken ahead may still be at it
            if hasattr(self.segment, "segment"):
                seg = self.segment.segment(frame.rgb, frame.depth_mm)
                return seg.mask, seg.ripeness_map(self.cfg.ripe_min_probability)
            return self.segment(frame.rgb, frame.depth_mm), None

    def _locate(self, localizer, frame, mask: np.ndarray, ripeness: np.ndarray | None):
        """The localizer's result; only fruits at a stage in `cfg.pick`, when the frame says ripeness;
        a fruit near a point of `self.avoid` only when there is no other."""
        args = () if ripeness is None else (ripeness, tuple(self.cfg.pick))
        return localizer.locate(frame.depth_mm, mask, *args, **({"avoid": self.avoid} if self.avoid else {}))

    def _frame(self):
        with self._camera_lock:
            return self.camera.get_frame()

    def _locate_once(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """One frame's targets for the tracker (tomato centre m, branch point m, frame stamp s), or
        None when it shows none good enough; camera and perception errors raise."""
        frame = self._frame()
        mask, ripeness = self._segment(frame) if self.segment is not None else (frame.mask, None)
        if mask is None:
            return None
        result = self._locate(self.localizer_factory(frame.intrinsics, frame.cam_to_robot), frame, mask, ripeness)
        if isinstance(result, NoTarget) or result.confidence < self.cfg.min_confidence:
            return None
        return result.tomato_center, result.branch_point, frame.stamp

    def _check_home(self) -> None:
        """An attempt starts from home (the camera's view is clear, the recorded paths begin there)."""
        q, _, _ = self._joints()
        dev = float(np.abs(q - self.home).max())
        if dev > self.cfg.home_tol:
            raise AttemptFailed("PREPARE", f"arms {math.degrees(dev):.1f} deg from home: move them home first")

    def _approach(self, att: Attempt, target: Target, path: list[np.ndarray], held: str | None = None,
                  wait_short: float | None = None, began: float | None = None) -> None:
        """Stream the approach controller until the arms rest at the targets or it halts.
        `path` receives every commanded point (the way back), also when this fails. `held`: the
        arm that keeps still where it holds the truss; `wait_short` (m): how close to the tomato
        centre the tomato arm stops (`ApproachController`). `began` (monotonic s): this goes on
        with an approach that began then on the same look (its frame's age is checked as of then)."""
        t0 = self._enter("APPROACH", att)
        age = (t0 if began is None else began) - self._perceived_at
        if not age <= self.cfg.safety.max_perception_age:
            raise AttemptFailed("APPROACH", f"{Status.HALT_STALE_PERCEPTION.value}: the target is from a frame "
                                            f"{age:.2f} s old")
        for g in ("tomato",) if held is not None else ("tomato", "branch"):
            self._ready_jaws(g, target)
        q0, _, _ = self._joints()
        ctl = ApproachController(self.policy, self.builder, target.tomato_center, target.branch_point,
                                 att.tomato_arm, q0, self.cfg.approach, self.cfg.safety,
                                 period=1.0 / self.cfg.rate_hz, held=held, tick=self.healthy,
                                 obstacles=self.look_cloud, wait_short=wait_short)
        goal = self.builder.goal
        if goal is not None and goal.route_spec is not None and self.look_cloud is not None:
            # how each arm goes round the plant (controller/route.py), and what finding it took
            att.phases["route_ms"] = 1000 * goal.route_s
            att.phases["routes"] = {arm: (r.kind if r is not None else "none") for arm, r in goal.routes.items()}
        loop = RealtimeLoop(self.cfg.rate_hz)
        self.current_loop = loop
        path.append(q0.copy())
        tracker = None
        if self.cfg.tracking.enabled:
            tracker = TargetTracker(self._locate_once, target.tomato_center, target.branch_point,
                                    self._perceived_at, self.cfg.tracking).start()
            ctl.perception_age = age

        def cycle(timer) -> bool:
            with timer.phase("read"):
                states = self.arms.states()
                reading = Reading.of(states)
            if tracker is not None and not tracker.frozen:
                with timer.phase("track"):
                    if ctl.phase not in (Phase.POLICY, Phase.CLOSE_IN) or \
                            min(ctl.tcp_distances()) <= self.cfg.tracking.freeze_radius_m:
                        tracker.freeze()  # the arms hide the targets from here on
                        ctl.perception_age = None
                    else:
                        est = tracker.latest()
                        ctl.retarget(est.tomato_center, est.branch_point)
                        ctl.perception_age = time.monotonic() - est.stamp
            q_s = ctl.update(reading, timer)
            with timer.phase("write"):
                try:
                    self.arms.command(q_s)
                except DriverError as exc:
                    # the feed may not show the stop yet: the driver's refusal names it too
                    now, why = self.arms.states().values(), str(exc)
                    ctl.halt(Status.HALT_ESTOP if any(s.estop for s in now) or "e-stop" in why else
                             Status.HALT_PROTECTIVE_STOP if any(s.protective_stop for s in now)
                             or "protective stop" in why else Status.HALT_LINK_LOST)
                    att.statuses["driver_error"] = str(exc)
                    return False
            path.append(q_s.copy())
            att.trace.append(reading.q.tolist())
            if ctl.phase is not Phase.HALTED:
                self.healthy()
            if ctl.finished:
                return False
            return ctl.phase is Phase.HALTED or not (self.stop_requested or self.home_requested)

        def overrun(consecutive: int) -> None:
            if consecutive >= self.cfg.safety.max_overruns and ctl.guard.halt is None:
                ctl.guard.halt = Status.HALT_OVERRUN

        loop.on_overrun = overrun
        try:
            stats = loop.run(cycle, max_cycles=int(self.cfg.timeouts["APPROACH"] * self.cfg.rate_hz),
                             realtime=self.cfg.realtime)
        finally:
            if tracker is not None:
                self._stop_tracker(tracker, att)
        if tracker is not None:
            att.phases["tracking_frozen"] = tracker.frozen
            est = tracker.latest()
            att.phases.update({f"tracking_{k}": v for k, v in tracker.counts.items()})
            att.phases["tracking_used"] = est.used
            att.phases["target_shift_mm"] = round(1000 * max(
                float(np.linalg.norm(est.tomato_center - target.tomato_center)),
                float(np.linalg.norm(est.branch_point - target.branch_point))), 2)
            att.target.update({"tracked_tomato_center": est.tomato_center.tolist(),
                               "tracked_branch_point": est.branch_point.tolist()})
        att.statuses.update(ctl.statuses)
        att.approach_cycles = stats.cycles
        att.phases["close_in_cycles"] = ctl.close_in_cycles
        att.loop = stats.report()
        att.phases.update({f"{k}_ms": v for k, v in loop.timer.stats().items()})
        att.timings["APPROACH"] = round(att.timings.get("APPROACH", 0.0) + time.monotonic() - t0, 4)
        if ctl.status is not None:
            faults = self.arms.faults()
            if faults:
                att.phases["arm_faults"] = faults  # e.g. which parts met, in the arm's own words
            raise AttemptFailed("APPROACH", ctl.status.value)
        self._check_interrupt("APPROACH")
        if ctl.phase is not Phase.DONE:
            raise AttemptFailed("APPROACH", "timeout")

    def _ready_jaws(self, gripper: str, target: Target) -> None:
        """`gripper`'s jaws ready for the approach: jaws that are not open (holding, closed,
        faulted) are opened before the arms move; open ones are sent round what they are to close
        on (`cfg.preshape_jaws`: the tomato's to `preshape_width`, the branch's to
        `BRANCH_PRESHAPE_M`) and move while the arms do; without it they are waited for until wide
        open (still opening from the last drop or release)."""
        st = self.grippers.state(gripper).state
        width = None if not self.cfg.preshape_jaws else \
            preshape_width(target.tomato_radius) if gripper == "tomato" else BRANCH_PRESHAPE_M
        self.came_in[gripper] = width
        if width is not None and st in ("OPEN", "OPENING"):
            self._gripper(lambda: self.grippers.preshape(gripper, width))
        elif st != "OPEN":
            self._gripper(lambda: self.grippers.open(gripper, width=width))

    def _follow(self, points: list[np.ndarray], state_name: str, speed: float | None = None,
                watch: Callable[[np.ndarray, int], None] | None = None, gentle: bool = False,
                smoother: Smoother | None = None, settle: bool = True) -> Smoother | None:
        """Stream recorded joint points back through the smoother at the loop rate; `speed`
        (rad/s, at most the arms' rating): the smoother's joint speed, and every k-th point so that
        the path is walked that fast (default: one point a cycle, smoothed as the approach was;
        `gentle`: as one policy step a cycle was, for `paced` points with a fruit in hand).
        `watch(q, left)`: called each cycle with the measured joints (rad) and the points still to
        send (one a cycle). `smoother`: the one a walk before this left moving (`settle=False`),
        carried on at this walk's limits; `settle`: end once the arms rest at the last point
        (False: once it is sent, the arms still moving: the next walk carries on). Returns the
        smoother."""
        if not points:
            return smoother
        period = 1.0 / self.cfg.rate_hz
        if speed is None:  # the approach's own smoothing: its recorded points, one a cycle
            limits = approach_smoothing(1 if gentle else self.cfg.approach.policy_steps)
        else:
            speed = min(speed, DEFAULT_MODEL.arm.max_joint_speed)
            limits = {"v_max": speed}
            points = thinned(points, speed, period)
        if smoother is None:
            q0, _, _ = self._joints()
            sm = Smoother(q0, period=period, **limits)
        else:
            sm = smoother
            sm.set_limits(**limits)
        loop = RealtimeLoop(self.cfg.rate_hz)
        it = iter(points)
        last = {"q": points[-1], "tail": 0, "sent": 0}

        def cycle(timer) -> bool:
            q, age, states = self._joints()
            if self.stop_requested:
                raise AttemptFailed(state_name, "stop requested")
            if any(s.estop or s.protective_stop or not s.link_ok for s in states.values()):
                why = [f"{arm}: " + ("e-stop" if s.estop else "protective stop" if s.protective_stop else "link lost")
                       for arm, s in states.items() if s.estop or s.protective_stop or not s.link_ok]
                faults = self.arms.faults()
                raise AttemptFailed(state_name, "arm fault during motion (" + "; ".join(why) + ")"
                                    + (f" {faults}" if faults else ""))
            if age > self.cfg.safety.max_state_age:
                raise AttemptFailed(state_name, f"state {age * 1e3:.0f} ms old during motion")
            nxt = next(it, None)
            if nxt is None:
                last["tail"] += 1
                q_s = sm.step(last["q"])
            else:
                q_s = sm.step(nxt)
                last["sent"] += 1
            try:
                self.arms.command(q_s)
            except DriverError as exc:
                raise AttemptFailed(state_name, f"driver: {exc}") from None
            self.healthy()
            if watch is not None:
                watch(q, len(points) - last["sent"])
            if not settle:
                return last["sent"] < len(points)
            return not (nxt is None and sm.stopped and np.abs(q - last["q"]).max() < math.radians(0.5)) and last["tail"] < 60

        loop.run(cycle, max_cycles=int(self.cfg.timeouts[state_name] * self.cfg.rate_hz))
        return sm

    def _halt(self) -> None:
        """The first step of every recovery: RECOVER, and both arms stopped where they are."""
        self.state = "RECOVER"
        self.on_status("RECOVER")
        try:
            self.arms.stop()
        except DriverError:
            pass

    def _open_at_plant(self, gripper: str, timeout: float = 1.5) -> None:
        """Open `gripper` where it stands among the plant: as wide as its jaws came in on the last
        approach (the space they passed through), not wider, where their pads would sweep into
        the fruits beside; wide open when they came in so. GripperError as `open`."""
        self.grippers.open(gripper, timeout=timeout, width=self.came_in.get(gripper))

    def _recover(self, path: list[np.ndarray]) -> str:
        """After a failure: halt, open both grippers, and back out along the approach if the arms
        allow. Returns what came of it: "home", "not moved" (nothing to undo), "stopped" (the
        service is stopping) or "stuck: <why>" (the arms stay where they are)."""
        self._halt()
        if self.stop_requested:
            return "stopped"  # the service is stopping: everything halts where it is (no more motion)
        for g in ("tomato", "branch"):
            try:
                self._open_at_plant(g)
            except GripperError:
                pass
        if path:
            t_end = time.monotonic() + self.cfg.recover_pause_s
            while time.monotonic() < t_end:
                self.healthy()
                time.sleep(0.05)
        if not path:
            return "not moved"
        why = "arms not ready"
        for _ in range(1 + self.cfg.recover_retries):
            try:
                states = self.arms.states()
                if any(s.protective_stop for s in states.values()) and not any(s.estop for s in states.values()):
                    self.prepare()  # a protective stop (e.g. a contact): clear it, fresh handshake, back out
                    states = self.arms.states()
                if not all(s.in_servo and s.link_ok and not (s.estop or s.protective_stop) for s in states.values()):
                    break
                self._follow(list(reversed(backout_path(path, self._joints()[0]))), "HOME")
                return "home"
            except (AttemptFailed, DriverError) as exc:
                why = str(exc)
                t_end = time.monotonic() + 0.2  # the state feed shows a stop a cycle or two late
                while time.monotonic() < t_end and "protective stop" not in why:
                    if any(s.protective_stop for s in self.arms.states().values()):
                        break
                    self.healthy()
                    time.sleep(0.02)
                states = self.arms.states().values()
                stopped = ("protective stop" in why or any(s.protective_stop for s in states)) \
                    and not any(s.estop for s in states)
                if self.stop_requested or not stopped:
                    break  # only a new contact on the way back is cleared and tried again
        log.warning("recovery could not return home: %s", why)
        return f"stuck: {why}"
