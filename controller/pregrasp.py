"""Where an arm waits before its straight way in: the pre-grasp configuration and the goal hint.

The scripted straight approach has two legs per arm: a joint-space line from wherever the arm is
to a *pre-grasp configuration* `back` m behind the target on its approach line, with the tool
already pointing at the target; then the IK hint (`ObservationBuilder.ik_hint`) along that line.
The controller computes the pre-grasp from the target alone (no scene knowledge): the approach
runs from the arm's base to the target, level in plan view and tilted down by `pitch`; the
IK solution closest to home is kept, so an arm never swaps elbow or wrist on the way.

`GoalHint` is that two-legged controller in action units. It solves its IK (~0.2 s an arm) once
per approach (`prepare`, before a real-time loop starts) and keeps the solution while the target
moves by less than `refresh` (perception noise), solving again past that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from controller.kinematics import DualArmKinematics
from controller.reach import approach_vector, ik_seeds

#: rad, the approach tilts tried in turn (the first that the arm can reach is used)
PITCHES = (math.radians(7.5), 0.0, math.radians(15.0))


@dataclass(frozen=True)
class Pregrasp:
    """One arm's pre-grasp: its joints (rad), the target it is for and the approach (m, unit)."""

    q: np.ndarray
    target: np.ndarray
    approach: np.ndarray


def solve_pregrasp(kin: DualArmKinematics, arm: str, target: np.ndarray, back: float = 0.10,
                   pitches: tuple[float, ...] = PITCHES, iters: int = 100,
                   tick: Callable[[], None] | None = None) -> Pregrasp | None:
    """The configuration with the TCP `back` m before `target` on its approach, pointing at it, the
    solution closest to home; the first pitch of `pitches` that has one; None if none does.
    `tick()` is called after each pitch tried (~0.1 s of IK: a watchdog's keep-alive)."""
    k = 0 if arm == "left" else 1
    q_home = kin.model.home_dual()[6 * k: 6 * k + 6]
    target = np.asarray(target, float)
    for pitch in pitches:
        a = approach_vector(kin.model, arm, target, pitch)
        sol = kin.ik(arm, target - back * a, ik_seeds(q_home, arm), target_axis=a, iters=iters)
        if tick is not None:
            tick()
        if sol.ok.any():
            cand = sol.q[sol.ok]
            best = cand[int(np.argmin(np.abs(cand - q_home).max(axis=1)))]
            return Pregrasp(q=best, target=target.copy(), approach=a)
    return None


class GoalHint:
    """The two-legged scripted approach (module docstring) for one arm at a time, in action units:
    the joint step towards the pre-grasp, scaled into [-1, 1] as a whole, until the TCP is on the
    approach line (within `back` + `slack` m of the target and pointing at it within `on_line`
    rad) or within `near` m of the target; the IK hint from there. Without a reachable pre-grasp
    it is the IK hint throughout."""

    def __init__(self, kin: DualArmKinematics, dq_max: float, back: float = 0.10, slack: float = 0.015,
                 on_line: float = math.radians(5.0), near: float = 0.03, refresh: float = 0.03) -> None:
        self.kin, self.dq_max, self.back, self.slack, self.on_line = kin, dq_max, back, slack, on_line
        self.near = near
        self.refresh = refresh  # m a target may move before its pre-grasp is solved again
        self._cache: dict[str, Pregrasp | None] = {}
        self._for: dict[str, np.ndarray] = {}

    def pregrasp(self, arm: str, target: np.ndarray, tick: Callable[[], None] | None = None) -> Pregrasp | None:
        """`arm`'s pre-grasp for `target`, solved again only when the target has moved by `refresh`."""
        target = np.asarray(target, float)
        last = self._for.get(arm)
        if last is None or float(np.linalg.norm(target - last)) > self.refresh:
            self._cache[arm] = solve_pregrasp(self.kin, arm, target, self.back, tick=tick)
            self._for[arm] = target.copy()
        return self._cache[arm]

    @property
    def solved(self) -> dict[str, list[float]]:
        """The targets (m) whose pre-grasps are held now, by arm."""
        return {arm: t.tolist() for arm, t in self._for.items()}

    def prepare(self, targets: dict[str, np.ndarray], tick: Callable[[], None] | None = None) -> None:
        """Solve the arms' pre-grasps now ("left"/"right" → target, m), for a new approach: whatever
        was held for earlier targets is dropped, however close they were. `tick`: see `solve_pregrasp`."""
        for arm, t in targets.items():
            self._for.pop(arm, None)
            self.pregrasp(arm, t, tick)

    def step(self, arm: str, q6: np.ndarray, tcp: np.ndarray, approach: np.ndarray, target: np.ndarray,
             ik_hint: np.ndarray) -> tuple[np.ndarray, float]:
        """This arm's action (6,) in [-1, 1] and its remaining joint gap to the pre-grasp (rad, the
        largest joint's; 0 once on the line). `tcp` (m) and `approach` (unit tool z): robot frame."""
        pre = self.pregrasp(arm, target)
        if pre is None:
            return ik_hint, 0.0
        diff = np.asarray(target, float) - tcp
        dist = float(np.linalg.norm(diff))
        cos = float(np.dot(approach, diff) / max(dist, 1e-9))
        if dist <= self.near or (dist <= self.back + self.slack and cos >= math.cos(self.on_line)):
            return ik_hint, 0.0
        gap = pre.q - np.asarray(q6, float)
        step = gap / self.dq_max
        return step / max(1.0, float(np.abs(step).max())), float(np.abs(gap).max())
