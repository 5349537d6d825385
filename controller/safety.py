"""The safety layer between the policy and the driver (rad, s).

Each cycle `SafetyGuard.check` turns the policy's joint deltas into a safe joint target and one
status code. Rules, in order: e-stop / protective stop / lost link (latched), stale robot state,
stale perception, stale policy output, non-finite values, tracking error (all halts), then the
per-joint step bound with one common scale factor (keeps the direction) and joint limits with a
margin (both shape the command without halting). A halt is latched with its first cause until
`reset()`; while halted the target is held, so the smoother decelerates.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from controller.config import default
from controller.robot_model import DEFAULT_MODEL, DualArmModel


class Status(enum.Enum):
    OK = "OK"
    JOINT_BOUND = "JOINT_BOUND"  # deltas scaled down to the step bound (not a halt)
    JOINT_LIMIT = "JOINT_LIMIT"  # a joint held at its limit margin (not a halt)
    HALT_INVALID = "HALT_INVALID"  # NaN / Inf from the policy
    HALT_STALE_STATE = "HALT_STALE_STATE"
    HALT_STALE_PERCEPTION = "HALT_STALE_PERCEPTION"
    HALT_STALE_POLICY = "HALT_STALE_POLICY"
    HALT_TRACKING = "HALT_TRACKING"
    HALT_ESTOP = "HALT_ESTOP"
    HALT_PROTECTIVE_STOP = "HALT_PROTECTIVE_STOP"
    HALT_LINK_LOST = "HALT_LINK_LOST"
    HALT_OVERRUN = "HALT_OVERRUN"
    HALT_OPERATOR = "HALT_OPERATOR"

    @property
    def is_halt(self) -> bool:
        return self.name.startswith("HALT_")


@dataclass
class SafetyLimits:
    """The guard's bounds (rad, s). Defaults and the service's values both come from the config
    schema's `[safety]` section (controller/config.py)."""

    step_bound: float = math.radians(default("safety.max_joint_step_deg"))  # rad per cycle per joint (Δmax)
    limit_margin: float = math.radians(default("safety.limit_margin_deg"))  # rad inside each joint's range
    max_state_age: float = default("safety.max_state_age_s")  # s: robot state older than ~2 cycles
    max_perception_age: float = default("safety.max_perception_age_s")  # s, frame age when the approach starts
    max_policy_age: float = default("safety.max_policy_age_s")  # s (3 cycles)
    max_tracking_error: float = default("safety.max_tracking_error_rad")  # rad between commanded and measured
    max_overruns: int = default("safety.max_consecutive_overruns")  # missed cycles in a row → HALT_OVERRUN

    @classmethod
    def from_config(cls, safety: dict) -> "SafetyLimits":
        """From a validated config's `[safety]` table (wire units there: deg, s, rad)."""
        return cls(step_bound=math.radians(safety["max_joint_step_deg"]),
                   limit_margin=math.radians(safety["limit_margin_deg"]),
                   max_state_age=safety["max_state_age_s"], max_perception_age=safety["max_perception_age_s"],
                   max_policy_age=safety["max_policy_age_s"], max_tracking_error=safety["max_tracking_error_rad"],
                   max_overruns=safety["max_consecutive_overruns"])


@dataclass
class Inputs:
    """What the guard needs to know this cycle."""

    q_meas: np.ndarray  # (12,) rad
    dq: np.ndarray | None  # (12,) rad policy deltas (model order), None if there is no fresh output
    state_age: float  # s
    perception_age: float  # s
    policy_age: float  # s
    estop: bool = False
    protective_stop: bool = False
    link_ok: bool = True
    need_perception: bool = True
    #: (12,) rad, the joints last sent to the arms (the smoother's output); the tracking error is
    #: measured from them when given (the smoother's planned lag behind the deltas' integrator is
    #: not the arm failing to follow), else from the integrator
    q_sent: np.ndarray | None = None


class SafetyGuard:
    def __init__(self, limits: SafetyLimits | None = None, model: DualArmModel = DEFAULT_MODEL) -> None:
        self.limits = limits or SafetyLimits()
        arm = model.arm
        m = self.limits.limit_margin
        self.lower = np.concatenate([arm.lower, arm.lower]) + m
        self.upper = np.concatenate([arm.upper, arm.upper]) - m
        self.halt: Status | None = None
        self.q_cmd: np.ndarray | None = None

    def seed(self, q_meas: np.ndarray) -> None:
        """(Re)start from the measured joints: the first command equals the measurement."""
        self.q_cmd = np.asarray(q_meas, dtype=float).copy()

    def reset(self) -> None:
        """Operator reset of a latched halt (re-seed from measured joints before moving again)."""
        self.halt = None

    def _halt(self, cause: Status) -> tuple[np.ndarray, Status]:
        if self.halt is None:
            self.halt = cause
        return self.q_cmd.copy(), self.halt

    def check(self, x: Inputs) -> tuple[np.ndarray, Status]:
        """The joint target (12,) to hand to the smoother, and this cycle's one status."""
        if self.q_cmd is None:
            self.seed(x.q_meas)
        lim = self.limits
        if self.halt is not None:
            return self.q_cmd.copy(), self.halt
        if x.estop:
            return self._halt(Status.HALT_ESTOP)
        if x.protective_stop:
            return self._halt(Status.HALT_PROTECTIVE_STOP)
        if not x.link_ok:
            return self._halt(Status.HALT_LINK_LOST)
        q = np.asarray(x.q_meas, dtype=float)
        if not np.all(np.isfinite(q)) or not (x.state_age <= lim.max_state_age):
            return self._halt(Status.HALT_STALE_STATE)
        if x.need_perception and not (x.perception_age <= lim.max_perception_age):
            return self._halt(Status.HALT_STALE_PERCEPTION)
        if x.dq is None or not (x.policy_age <= lim.max_policy_age):
            return self._halt(Status.HALT_STALE_POLICY)
        dq = np.asarray(x.dq, dtype=float)
        if dq.shape != (12,) or not np.all(np.isfinite(dq)):
            return self._halt(Status.HALT_INVALID)
        ref = self.q_cmd if x.q_sent is None else np.asarray(x.q_sent, dtype=float)
        if np.abs(ref - q).max() > lim.max_tracking_error:
            return self._halt(Status.HALT_TRACKING)
        status = Status.OK
        peak = np.abs(dq).max()
        if peak > lim.step_bound:
            dq = dq * (lim.step_bound / peak)  # one common factor keeps the direction
            status = Status.JOINT_BOUND
        target = self.q_cmd + dq
        clipped = np.clip(target, self.lower, self.upper)
        if np.any(clipped != target):
            status = Status.JOINT_LIMIT
        self.q_cmd = clipped
        return self.q_cmd.copy(), status
