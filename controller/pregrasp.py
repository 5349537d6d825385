"""Where an arm waits before its straight way in: the pre-grasp configuration and the goal hint.

The scripted straight approach has two legs per arm: a joint-space line from wherever the arm is
to a *pre-grasp configuration* `back` m behind the target on its approach line, with the tool
already pointing at the target; then the IK hint (`ObservationBuilder.ik_hint`) along that line.
The controller computes the pre-grasp from the target alone (no scene knowledge): the approach
runs from the arm's base to the target, level in plan view and tilted down by `pitch`; the
IK solution closest to home is kept, so an arm never swaps elbow or wrist on the way.

`GoalHint` is that two-legged controller in action units. It solves its IK (~0.2 s an arm) once
per approach (`prepare`, before a real-time loop starts) and keeps the solution while the target
moves by less than `refresh` (perception noise), solving again past that. Given the look's
obstacle cloud and a `RouteSpec`, it checks the first leg and the way in against the plant and
takes another pre-grasp or a via configuration where they are blocked (`controller.route`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from controller.kinematics import DualArmKinematics
from controller.reach import approach_vector, ik_seeds
from controller.route import ArmSweep, Route, RouteSpec, plan_route, timeline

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
    it is the IK hint throughout. With `route` set and a cloud given to `prepare`, the first leg
    runs through the route's waypoints (`controller.route`) in turn; the gap is then the rest of
    the way (the largest joint's, summed over the legs left). A target that moves by more than
    `refresh` mid-approach gets a new pre-grasp and the direct line to it: routes are planned in
    `prepare` only, never inside a control cycle."""

    def __init__(self, kin: DualArmKinematics, dq_max: float, back: float = 0.10, slack: float = 0.015,
                 on_line: float = math.radians(5.0), near: float = 0.03, refresh: float = 0.03,
                 route: RouteSpec | None = None) -> None:
        self.kin, self.dq_max, self.back, self.slack, self.on_line = kin, dq_max, back, slack, on_line
        self.near = near
        self.refresh = refresh  # m a target may move before its pre-grasp is solved again
        self.route_spec = route
        self._cache: dict[str, Pregrasp | None] = {}
        self._for: dict[str, np.ndarray] = {}
        self.routes: dict[str, Route | None] = {}  # by arm, the route of this approach (None: the direct line)
        self._leg: dict[str, int] = {}  # by arm, the index of the waypoint being driven to
        self._obstacles: np.ndarray | None = None
        self.route_s = 0.0  # s, spent planning the routes of the last `prepare`

    def pregrasp(self, arm: str, target: np.ndarray, tick: Callable[[], None] | None = None) -> Pregrasp | None:
        """`arm`'s pre-grasp for `target`, solved again only when the target has moved by `refresh`."""
        target = np.asarray(target, float)
        last = self._for.get(arm)
        if last is None or float(np.linalg.norm(target - last)) > self.refresh:
            self._cache[arm] = solve_pregrasp(self.kin, arm, target, self.back, tick=tick)
            self._for[arm] = target.copy()
            self.routes.pop(arm, None)  # a route was for the old pre-grasp: the direct line from here on
            self._leg.pop(arm, None)
        return self._cache[arm]

    @property
    def solved(self) -> dict[str, list[float]]:
        """The targets (m) whose pre-grasps are held now, by arm."""
        return {arm: t.tolist() for arm, t in self._for.items()}

    def prepare(self, targets: dict[str, np.ndarray], tick: Callable[[], None] | None = None,
                q12: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> None:
        """Solve the arms' pre-grasps now ("left"/"right" → target, m), for a new approach: whatever
        was held for earlier targets is dropped, however close they were. `tick`: see `solve_pregrasp`.
        With `route` set, `obstacles` (N, 3 points, m, the targets' surroundings out) and the joints
        `q12` (rad, model order) the approach starts from, each arm's route is planned too: an arm
        that stands still (at its target already) first, else the first of `targets`; the second
        keeps clear of the first's way (`controller.route`)."""
        self.routes, self._leg, self.route_s = {}, {}, 0.0
        self._obstacles = None if obstacles is None or self.route_spec is None else np.asarray(obstacles, float)
        pres = {}
        for arm, t in targets.items():
            self._for.pop(arm, None)
            pres[arm] = self.pregrasp(arm, t, tick)
        if self._obstacles is None or q12 is None:
            return
        t0 = time.perf_counter()
        q12 = np.asarray(q12, float)
        first = None  # the first arm's way, step by step, for the second to keep clear of
        joints = {arm: q12[(0 if arm == "left" else 6):][:6] for arm in pres}
        still = {arm: pre is None or float(np.linalg.norm(self.kin.tcp(arm, joints[arm])[:3, 3] - pre.target))
                 <= self.near for arm, pre in pres.items()}  # there already (it holds the truss), or no pre-grasp
        for arm in sorted(pres, key=lambda a: not still[a]):  # an arm that stands still first: the other avoids it
            pre, q6 = pres[arm], joints[arm]
            sweep = ArmSweep(self.kin, arm)
            if still[arm]:
                steps = q6[None]
            else:
                route = plan_route(self.kin, arm, q6, pre.target, pre.q, pre.approach, self._obstacles, self.back,
                                   self.route_spec, tick, other=first, dq_max=self.dq_max)
                self.routes[arm], self._leg[arm] = route, 0
                steps = route.details["timeline"] if route is not None else timeline(q6, [pre.q], None, self.dq_max)
            if first is None:
                first = sweep.axis_points(steps)
        self.route_s = time.perf_counter() - t0

    def step(self, arm: str, q6: np.ndarray, tcp: np.ndarray, approach: np.ndarray, target: np.ndarray,
             ik_hint: np.ndarray) -> tuple[np.ndarray, float]:
        """This arm's action (6,) in [-1, 1] and its remaining joint gap to the pre-grasp (rad, the
        largest joint's; 0 once on the line). `tcp` (m) and `approach` (unit tool z): robot frame."""
        pre = self.pregrasp(arm, target)
        if pre is None:
            return ik_hint, 0.0
        q6 = np.asarray(q6, float)
        route = self.routes.get(arm)
        waypoints = route.waypoints if route is not None else [pre.q]
        diff = np.asarray(target, float) - tcp
        dist = float(np.linalg.norm(diff))
        cos = float(np.dot(approach, diff) / max(dist, 1e-9))
        leg = self._leg.get(arm, 0) if route is not None else 0
        on_line = dist <= self.back + self.slack and cos >= math.cos(self.on_line)
        if dist <= self.near or (on_line and leg == len(waypoints) - 1):
            return ik_hint, 0.0
        while leg < len(waypoints) - 1 and float(np.abs(waypoints[leg] - q6).max()) <= 2.0 * self.dq_max:
            leg += 1  # this waypoint is reached: on to the next
        self._leg[arm] = leg
        gap = waypoints[leg] - q6
        rest = sum(float(np.abs(b - a).max()) for a, b in zip(waypoints[leg:], waypoints[leg + 1:]))
        step = gap / self.dq_max
        return step / max(1.0, float(np.abs(step).max())), float(np.abs(gap).max()) + rest
