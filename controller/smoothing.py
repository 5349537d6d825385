"""Jerk-limited smoothing of the 30 Hz joint targets (ruckig, both arms, phase-synchronised).

`Smoother.step(target)` advances one loop period towards `target` within velocity, acceleration
and jerk limits and returns the point to hand to the drivers. `halt()` retargets to a standstill
at the current point: the arm decelerates without a step in commanded velocity.
"""

from __future__ import annotations

import math

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Synchronization


def scrub(inp: InputParameter, eps: float = 1e-9) -> None:
    """Zero the round-off left in a state that has come to rest (|v|, |a| < `eps`): ruckig rejects
    some of those inputs ("error in step 2") and would keep rejecting them every cycle."""
    inp.current_velocity = [0.0 if abs(v) < eps else v for v in inp.current_velocity]
    inp.current_acceleration = [0.0 if abs(a) < eps else a for a in inp.current_acceleration]


def rest_at(inp: InputParameter, q) -> None:
    """Restart a trajectory generator at rest at `q` (after an input ruckig refused)."""
    inp.current_position = list(map(float, q))
    inp.current_velocity = [0.0] * len(inp.current_velocity)
    inp.current_acceleration = [0.0] * len(inp.current_acceleration)


class Smoother:
    def __init__(self, q0: np.ndarray, period: float = 1 / 30, v_max: float = math.radians(45),
                 a_max: float = math.radians(300), j_max: float = math.radians(6000)) -> None:
        n = len(q0)
        self.period = period
        self.otg = Ruckig(n, period)
        self.inp, self.out = InputParameter(n), OutputParameter(n)
        self.inp.synchronization = Synchronization.Phase
        self.inp.max_velocity = [v_max] * n
        self.inp.max_acceleration = [a_max] * n
        self.inp.max_jerk = [j_max] * n
        self.reset(q0)
        self.errors = 0

    def reset(self, q: np.ndarray) -> None:
        """Re-seed at a measured position, at rest."""
        n = len(q)
        self.inp.current_position = list(map(float, q))
        self.inp.current_velocity = [0.0] * n
        self.inp.current_acceleration = [0.0] * n
        self.inp.target_position = list(map(float, q))
        self.inp.target_velocity = [0.0] * n
        self.inp.target_acceleration = [0.0] * n
        self.position = np.array(q, dtype=float)

    def set_limits(self, v_max: float, a_max: float = math.radians(300), j_max: float = math.radians(6000)) -> None:
        """New joint limits (rad/s, rad/s², rad/s³) from the next step on, the motion carried on
        from where it is (a speed above the new `v_max` is braked down to it)."""
        n = len(self.position)
        self.inp.max_velocity, self.inp.max_acceleration, self.inp.max_jerk = [v_max] * n, [a_max] * n, [j_max] * n

    def step(self, target: np.ndarray) -> np.ndarray:
        self.inp.control_interface = ControlInterface.Position
        self.inp.target_position = list(map(float, target))
        return self._update()

    def _update(self) -> np.ndarray:
        scrub(self.inp)
        try:
            res = self.otg.update(self.inp, self.out)
        except Exception:  # ruckig rejects invalid input: hold where we are, at rest
            res = None
        if res not in (Result.Working, Result.Finished):
            self.errors += 1
            rest_at(self.inp, self.position)
            return self.position.copy()
        self.out.pass_to_input(self.inp)
        self.position = np.array(self.out.new_position)
        return self.position.copy()

    def halt(self) -> np.ndarray:
        """One period of decelerating to standstill (velocity interface, target velocity 0)."""
        self.inp.control_interface = ControlInterface.Velocity
        self.inp.target_velocity = [0.0] * len(self.position)
        return self._update()

    @property
    def stopped(self) -> bool:
        return float(np.abs(self.velocity).max()) < 1e-6

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self.inp.current_velocity)
