"""The approach controller: one 30 Hz cycle at a time, read → update → write.

Phases, in order (`Phase`):
- POLICY: the learned policy's joint deltas, until the *commanded* pose puts both TCPs within
  `stop_radius` of their targets (the training environment's own termination). Up to
  `policy_steps` policy steps a cycle, each one the trained step from the joints the last one
  commanded (the path is the one the policy takes at one a cycle, walked faster); a further step
  is taken only while the deltas' integrator stays within `max_lead` of the smoother's output;
- CLOSE_IN: the IK-hint expert brings the tomato TCP within `close_in_radius` and the branch TCP
  within `branch_close_in_radius` (at most `close_in_cycles` cycles): the policy stops at 2 cm,
  which leaves no margin for perception error;
- HOLD: the command stays put while the arms come to rest; the measured joints must reach it
  within `arrive_tol`;
- DONE (arrived) or HALTED (the safety guard's first halt, streamed as a deceleration).

Every command goes through the safety guard and the jerk-limited smoother. Angles rad, lengths
m, times s. The controller does no I/O: `Harvester` reads the arms, calls `update`, writes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from controller.config import default
from controller.drivers import ArmState
from controller.expert import close_in_action
from controller.loop import PhaseTimer
from controller.observation import ObservationBuilder
from controller.obstacles import ObstacleCloud
from controller.robot_model import DEFAULT_MODEL
from controller.safety import Inputs, SafetyGuard, SafetyLimits, Status
from controller.smoothing import Smoother
from controller.task import DEFAULT_TASK, other_arm


class Phase(enum.Enum):
    POLICY = "policy"
    CLOSE_IN = "close-in"
    HOLD = "hold"
    DONE = "done"
    HALTED = "halted"


@dataclass
class ApproachLimits:
    """When each phase ends (m, rad, cycles): `stop_radius` is the training environment's success
    radius; `close_in_radius` leaves margin for the perception error (docs/operations.md), and
    `branch_close_in_radius` is the branch arm's: the peduncle is 8-15 mm thick, so jaws centred
    1 cm off its axis close beside it."""

    stop_radius: float = DEFAULT_TASK.success_radius
    close_in_radius: float = 0.010
    branch_close_in_radius: float = 0.005
    close_in_cycles: int = 30
    arrive_tol: float = math.radians(0.3)
    #: the most policy steps a cycle (config `harvest.policy_steps_per_cycle`): the guard's
    #: per-cycle bound and the smoother's speed grow with it, at most the arms' rated speed
    policy_steps: int = default("harvest.policy_steps_per_cycle")
    #: rad: a further policy step in a cycle only while the integrator leads the smoother's output
    #: by no more than this less one step (so the commanded and sent joints stay close)
    max_lead: float = math.radians(5)

    def __post_init__(self) -> None:
        if not isinstance(self.policy_steps, int) or self.policy_steps < 1:
            raise ValueError(f"policy_steps must be a whole number ≥ 1, got {self.policy_steps!r}")


@dataclass
class Reading:
    """One cycle's inputs: both arms' states (model order) and when they were read."""

    q: np.ndarray  # (12,) rad, measured
    age: float  # s, the older arm's state age
    estop: bool
    protective_stop: bool
    link_ok: bool

    @classmethod
    def of(cls, states: dict[str, ArmState]) -> "Reading":
        left, right = states["left"], states["right"]
        return cls(q=np.concatenate([left.q, right.q]), age=max(left.age, right.age),
                   estop=left.estop or right.estop, protective_stop=left.protective_stop or right.protective_stop,
                   link_ok=left.link_ok and right.link_ok)


def approach_smoothing(policy_steps: int) -> dict[str, float]:
    """The approach smoother's limits for `policy_steps` policy steps a cycle: the default
    smoother's velocity (45 deg/s) and acceleration (300 deg/s²) times the steps, at most the arms'
    ratings (180 deg/s, 720 deg/s²), and its jerk (6000 deg/s³) times their square, so that it
    follows the deltas' integrator as closely at n times the pace (rad/s, rad/s², rad/s³)."""
    n = max(1, int(policy_steps))
    return {"v_max": min(math.radians(45) * n, DEFAULT_MODEL.arm.max_joint_speed),
            "a_max": min(math.radians(300) * n, DEFAULT_MODEL.arm.max_joint_accel), "j_max": math.radians(6000) * n * n}


class ApproachController:
    """Streams one approach from `q0` to the targets (`tomato_center` for the tomato arm, the
    branch grasp point for the other); `update` returns each cycle's smoothed joint command."""

    def __init__(self, policy: Callable[[np.ndarray], np.ndarray], builder: ObservationBuilder,
                 tomato_center: np.ndarray, branch_point: np.ndarray, tomato_arm: str, q0: np.ndarray,
                 limits: ApproachLimits, safety: SafetyLimits, period: float, held: str | None = None,
                 tick: Callable[[], None] | None = None, obstacles: ObstacleCloud | None = None,
                 wait_short: float | None = None) -> None:
        """`held`: an arm ("left" or "right") that keeps still (it holds the truss between picks);
        its target is wherever its TCP is at `q0`, and only the other arm moves. `wait_short` (m):
        the tomato arm stops once its TCP comes this close to the tomato centre and keeps still
        there while the branch arm goes on to its target (the approach is done when that one is;
        the policy sees the fruit as its target all the way, as on a full approach). `tick()`: called
        while the observation's slow set-up runs (`ObservationBuilder.prepare`), e.g. the watchdog.
        `obstacles`: the obstacle cloud of the look the targets come from, targets still in it (the
        ``obstacle`` layout's observation needs it, a routing goal hint goes around it; the targets'
        surroundings are taken out here)."""
        self.policy, self.builder, self.limits = policy, builder, limits
        self.held = held
        if wait_short is not None and held is not None:
            raise ValueError("an approach with a held arm has no arm to wait short")
        self.wait_short = wait_short
        #: the arm that stopped short (`wait_short`) and keeps still, once it has
        self.waiting: str | None = None
        if held is not None:
            k = 0 if held == "left" else 1
            tcp = builder.kin.tcp(held, np.asarray(q0, float)[6 * k: 6 * k + 6])[:3, 3]
            if held == tomato_arm:
                raise ValueError("the held arm cannot be the tomato arm")
            branch_point = tcp
        self.tomato_center, self.branch_point = np.asarray(tomato_center, float), np.asarray(branch_point, float)
        self.tomato_arm = tomato_arm
        self.targets = {tomato_arm: self.tomato_center, other_arm(tomato_arm): self.branch_point}
        if obstacles is not None:
            obstacles = obstacles.without_targets(self.tomato_center, self.branch_point)
        builder.prepare(self.tomato_center, self.branch_point, tomato_arm, tick,  # slow IK now, not in a cycle
                        obstacles=obstacles, q12=q0)
        n = limits.policy_steps
        # n policy steps a cycle: the guard bounds the cycle's sum, and allows the arms n times the
        # following lag of one step's pace (the smoothers' lag grows with the pace); the smoother
        # keeps up with it
        self.guard = SafetyGuard(dataclasses.replace(safety, step_bound=safety.step_bound * n,
                                                     max_tracking_error=safety.max_tracking_error * n))
        self.guard.seed(q0)
        self.smoother = Smoother(q0, period=period, **approach_smoothing(n))
        self.phase = Phase.POLICY
        self.status: Status | None = None  # the halt that ended the approach, if any
        self.close_in_cycles = 0
        self.goal: np.ndarray | None = None
        self.statuses: dict[str, int] = {}
        #: s, the age of the frame the targets come from while they are being re-perceived
        #: (`controller.tracking`); None: the targets are fixed and no perception is needed
        self.perception_age: float | None = None

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.HALTED) and (self.phase is Phase.DONE or self.smoother.stopped)

    def _deltas(self, q_obs: np.ndarray, obs: np.ndarray | None) -> np.ndarray:
        """This cycle's joint deltas (rad, model order) for the current phase."""
        if self.phase is Phase.POLICY:
            if obs is None:  # an observation that could not be built: non-finite joints
                return np.full(12, np.nan)
            return self._policy_deltas(q_obs, obs)
        if self.phase is Phase.CLOSE_IN:
            a, _ = close_in_action(self.builder, q_obs, self.targets, self._close_in_radii())
            return a * self.builder.task.dq_max
        return np.zeros(12)  # arrived: hold the commanded pose while the arms come to rest

    def _policy_deltas(self, q_obs: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """The cycle's policy steps summed (rad, model order): the first from `obs`, each further
        one (up to `policy_steps`) from the joints the steps so far command, while the integrator
        would stay within `max_lead` of the smoother's output and short of `stop_radius`."""
        lim, dq_max = self.limits, self.builder.task.dq_max

        def step(o: np.ndarray) -> np.ndarray:
            return self._still(self.builder.action_to_delta(self.policy(o), self.tomato_arm))

        total = step(obs)
        q = np.asarray(q_obs, float) + total
        for _ in range(lim.policy_steps - 1):
            if not np.all(np.isfinite(q)) or \
                    float(np.abs(q - self.smoother.position).max()) + dq_max > lim.max_lead or \
                    self._tcp_error(q) <= lim.stop_radius or \
                    (self.waiting is None and self._wait_if_short(q)):  # it stops here: no further
                break
            try:
                o = self.builder.build(q, self.tomato_center, self.branch_point, self.tomato_arm)
            except ValueError:
                break
            dq = step(o)
            total, q = total + dq, q + dq
        return total

    def _still(self, dq: np.ndarray) -> np.ndarray:
        """`dq` with the held arm's and the waiting arm's deltas zeroed (nothing moves them)."""
        still = [a for a in (self.held, self.waiting) if a is not None]
        if not still:
            return dq
        dq = np.array(dq, dtype=float)
        for arm in still:
            k = 0 if arm == "left" else 1
            dq[6 * k: 6 * k + 6] = 0.0
        return dq

    def _wait_if_short(self, q12: np.ndarray) -> bool:
        """Stop the tomato arm at joints `q12` once its TCP is within `wait_short` of the tomato
        centre; while it waits, its target is where its TCP stands at `q12`. Returns whether it waits."""
        if self.wait_short is None:
            return False
        k = 0 if self.tomato_arm == "left" else 1
        tcp = self.builder.kin.tcp(self.tomato_arm, np.asarray(q12, float)[6 * k: 6 * k + 6])[:3, 3]
        if self.waiting is None and float(np.linalg.norm(tcp - self.tomato_center)) <= self.wait_short:
            self.waiting = self.tomato_arm
        if self.waiting is not None:
            self.targets[self.tomato_arm] = tcp
        return self.waiting is not None

    def tcp_distances(self, q12: np.ndarray | None = None) -> list[float]:
        """Each TCP's distance to its target (m, left then right) at joints `q12` (default: the
        last commanded ones)."""
        q12 = self.guard.q_cmd if q12 is None else q12
        kin = self.builder.kin
        return [float(np.linalg.norm(kin.tcp(arm, q12[6 * k: 6 * k + 6])[:3, 3] - self.targets[arm]))
                for k, arm in enumerate(("left", "right"))]

    def _close_in_radii(self) -> dict[str, float]:
        """Each arm's close-in radius (m): the tomato arm's and the branch arm's."""
        lim = self.limits
        return {arm: lim.close_in_radius if arm == self.tomato_arm else lim.branch_close_in_radius
                for arm in ("left", "right")}

    def _closed_in(self, q12: np.ndarray) -> bool:
        """Both TCPs within their close-in radii at joints `q12`."""
        radii = self._close_in_radii()
        return all(d <= radii[arm] for d, arm in zip(self.tcp_distances(q12), ("left", "right")))

    def _tcp_error(self, q12: np.ndarray) -> float:
        """The larger TCP distance to its target at joints `q12` (m)."""
        return max(self.tcp_distances(q12))

    def retarget(self, tomato_center: np.ndarray, branch_point: np.ndarray) -> bool:
        """Steer to re-perceived targets (m); only before HOLD (the goal is fixed from there).
        Returns whether the targets were taken."""
        if self.phase not in (Phase.POLICY, Phase.CLOSE_IN):
            return False
        tc, bp = np.asarray(tomato_center, float), np.asarray(branch_point, float)
        if self.held is not None:
            bp = self.branch_point  # the held arm stays where it holds
        if not (np.isfinite(tc).all() and np.isfinite(bp).all()):
            return False
        self.tomato_center, self.branch_point = tc, bp
        self.targets = {self.tomato_arm: tc if self.waiting is None else self.targets[self.tomato_arm],
                        other_arm(self.tomato_arm): bp}
        return True

    def update(self, r: Reading, timer: PhaseTimer | None = None) -> np.ndarray:
        """One cycle: the smoothed joint command (12,) to write, and the phase for the next one."""
        timer = timer or PhaseTimer()
        if self.phase is Phase.HALTED:
            self.statuses[self.status.value] = self.statuses.get(self.status.value, 0) + 1
            return self.smoother.halt()
        with timer.phase("observe"):
            # the policy sees the commanded joints (the integrator the deltas act on, as in
            # training); the measured ones drive the guard's tracking check and the arrival test
            q_obs = self.guard.q_cmd if self.guard.q_cmd is not None else r.q
            obs = None
            if self.phase is Phase.POLICY:
                try:
                    obs = self.builder.build(q_obs, self.tomato_center, self.branch_point, self.tomato_arm)
                except ValueError:
                    obs = None
        with timer.phase("infer"):
            t_inf = time.monotonic()
            dq = self._still(self._deltas(q_obs, obs))
            policy_age = time.monotonic() - t_inf
        with timer.phase("guard"):
            tracking = self.perception_age is not None
            x = Inputs(q_meas=r.q, dq=dq, state_age=r.age, perception_age=self.perception_age if tracking else 0.0,
                       policy_age=policy_age, estop=r.estop, protective_stop=r.protective_stop, link_ok=r.link_ok,
                       need_perception=tracking, q_sent=self.smoother.position)
            q_target, status = self.guard.check(x)
        self.statuses[status.value] = self.statuses.get(status.value, 0) + 1
        with timer.phase("smooth"):
            if status.is_halt:
                self.phase, self.status = Phase.HALTED, status
                return self.smoother.halt()
            q_s = self.smoother.step(q_target)
        self._advance(q_target, r.q)
        return q_s

    def _advance(self, q_target: np.ndarray, q_meas: np.ndarray) -> None:
        lim = self.limits
        if self.phase in (Phase.POLICY, Phase.CLOSE_IN):
            self._wait_if_short(q_target)
            err = self._tcp_error(q_target)
            if self.phase is Phase.POLICY and err <= lim.stop_radius:
                self.phase = Phase.CLOSE_IN
            elif self.phase is Phase.CLOSE_IN:
                self.close_in_cycles += 1
            if self.phase is Phase.CLOSE_IN and (self._closed_in(q_target)
                                                 or self.close_in_cycles >= lim.close_in_cycles):
                self.phase, self.goal = Phase.HOLD, q_target.copy()
        elif self.phase is Phase.HOLD and self.smoother.stopped and np.abs(q_meas - self.goal).max() < lim.arrive_tol:
            self.phase = Phase.DONE

    def halt(self, status: Status) -> None:
        """End the approach with `status` (e.g. the driver refused a command): decelerate."""
        if self.phase is not Phase.HALTED:
            self.phase, self.status = Phase.HALTED, status
