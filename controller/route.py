"""A way to the pre-grasp around the plant: the goal hint's first leg checked against the look's cloud.

The goal hint (`controller.pregrasp`) drives an arm along the joint line from wherever it is to
its pre-grasp, then straight in. Neither leg knows the plant: in a greenhouse row the line often
swings the tool through a neighbouring plant's fruit or leaves. `plan_route` checks both legs
against the obstacle cloud of the look the targets come from (`controller.obstacles`, the depth
frame of PERCEIVE) with the arm's own collision capsules (`controller.geometry`, the ones the
simulator uses) and, when the direct way is blocked, tries in turn:

Each arm keeps clear of the other too: the arm planned first (the tomato arm) moves as its route
says, step by step, and the second keeps `arm_clearance` from it at every step (an arm already
at its target, e.g. holding the truss, stands still there).

1. other pre-grasps for the same target: the approach turned about the vertical (`yaws`) and
   tilted (`pitches`); each has its own straight way in;
2. one via configuration between the arm and the pre-grasp: fixed pseudo-random perturbations of
   the joint line's midpoint (the same in every process), the one with the shortest clear path.

It returns the first clear route, or None when there is none (the goal hint then keeps its
direct line). A point of the cloud is only what one camera saw: what it hides is not checked.
Light: numpy only; SI units (rad, m) in the robot frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.geometry import link_capsules
from controller.kinematics import DualArmKinematics
from controller.reach import approach_vector, ik_seeds


@dataclass(frozen=True)
class RouteSpec:
    """How routes are checked and searched (m, rad)."""

    clearance: float = 0.015  # m, kept between any capsule of the arm and any obstacle point on the first leg
    straight_clearance: float = 0.005  # m, the same on the straight way in (the targets' points are already out)
    arm_clearance: float = 0.02  # m, kept between the two arms, step by step as the goal hint moves them
    resolution: float = math.radians(3.0)  # rad, the largest joint change between two checked configurations
    yaws: tuple[float, ...] = tuple(math.radians(v) for v in (20.0, -20.0, 40.0, -40.0))
    pitches: tuple[float, ...] = tuple(math.radians(v) for v in (7.5, 0.0, 15.0, 25.0))
    vias: int = 32  # via configurations tried for a blocked first leg
    via_sigma: float = 0.5  # rad, their spread about the joint line's midpoint
    seed: int = 7

    def __post_init__(self) -> None:
        for name in ("clearance", "straight_clearance", "arm_clearance"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")
        if not self.resolution > 0:
            raise ValueError(f"resolution must be positive, got {self.resolution}")
        if self.vias < 0 or self.via_sigma < 0:
            raise ValueError("vias and via_sigma must not be negative")


DEFAULT_ROUTE = RouteSpec()


@dataclass
class Route:
    """One arm's way to its pre-grasp: the configurations to pass through in turn (rad, the last
    one the pre-grasp), the approach it ends on (unit) and the clearance it keeps (m)."""

    waypoints: list[np.ndarray]
    approach: np.ndarray
    clearance: float
    candidates: int = 0  # routes checked before this one was found
    kind: str = "direct"  # direct | turned | via
    details: dict = field(default_factory=dict)


class ArmSweep:
    """One arm's collision capsules (`controller.geometry.link_capsules`) at batches of joints."""

    def __init__(self, kin: DualArmKinematics, arm: str) -> None:
        self.kin, self.arm = kin, arm
        owner, a, b, r = [], [], [], []
        for link, caps in enumerate(link_capsules(kin.model)):
            for c in caps:
                owner.append(link)
                a.append(c.a)
                b.append(c.b)
                r.append(c.radius)
        self.owner = np.array(owner)
        self.a_local = np.c_[np.array(a, float), np.ones(len(a))]
        self.b_local = np.c_[np.array(b, float), np.ones(len(b))]
        self.radius = np.array(r, float)
        self.moving = self.owner >= 2  # the base column and shoulder housing hardly move: not swept

    def place(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Capsule ends (n, C, 3) each, robot frame, for joints `qs` (n, 6); only the moving capsules."""
        qs = np.asarray(qs, float).reshape(-1, 6)
        frames = self.kin.link_frames(self.arm, qs)  # (n, 6, 4, 4), links 1..6
        owners = self.owner[self.moving]
        fr = frames[:, np.minimum(owners, 6) - 1]  # the tool's capsule rides on the flange (link 6)
        a = np.einsum("ncij,cj->nci", fr, self.a_local[self.moving])[..., :3]
        b = np.einsum("ncij,cj->nci", fr, self.b_local[self.moving])[..., :3]
        return a, b

    def fixed_gap(self, qs: np.ndarray) -> float:
        """The smallest gap (m) between the moving capsules at any of `qs` (n, 6) and what the robot
        stands on, which no camera look shows: the base plate (`plate_half_extents`, its top at
        z = 0) and the floor (`ground_z`)."""
        return self._fixed_gap(*self.place(qs))

    def clearance(self, qs: np.ndarray, points: np.ndarray) -> float:
        """The smallest gap (m) between the moving capsules at any of `qs` (n, 6) and `points` (N, 3),
        or the plate and floor (`fixed_gap`) where they are nearer."""
        a, b = self.place(qs)
        return min(self._fixed_gap(a, b), self._cloud_gap(a, b, points))

    def _fixed_gap(self, a: np.ndarray, b: np.ndarray) -> float:
        """`fixed_gap` of the capsules with ends `a`, `b` (n, C, 3)."""
        pts, radii = self._along(a, b, 0.02)
        m = self.kin.model
        he = np.asarray(m.plate_half_extents, float)
        out = np.maximum(np.abs(pts - np.array([0.0, 0.0, -he[2]])) - he, 0.0)
        plate = np.linalg.norm(out, axis=-1) - radii
        ground = pts[..., 2] - m.ground_z - radii
        return float(min(plate.min(), ground.min()))

    def _cloud_gap(self, a: np.ndarray, b: np.ndarray, points: np.ndarray) -> float:
        """`clearance` of the capsules with ends `a`, `b` (n, C, 3) to the points alone; +inf with
        no points near."""
        if len(points) == 0:
            return math.inf
        a, b = a.reshape(-1, 3), b.reshape(-1, 3)
        r = np.tile(self.radius[self.moving], len(a) // self.moving.sum())
        lo = np.minimum(a, b).min(axis=0) - r.max() - 0.05
        hi = np.maximum(a, b).max(axis=0) + r.max() + 0.05
        near = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if len(near) == 0:
            return math.inf
        ab = b - a  # (S, 3)
        t = np.einsum("nsk,sk->ns", near[:, None, :] - a[None], ab) / np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-12)
        closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
        d = np.linalg.norm(near[:, None, :] - closest, axis=2) - r[None]
        return float(d.min())

    def axis_points(self, qs: np.ndarray, spacing: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
        """Points along the moving capsules' axes, at most `spacing` m apart, for joints `qs` (n, 6):
        (n, P, 3) robot frame, and each point's capsule radius (P,)."""
        return self._along(*self.place(qs), spacing)

    def _along(self, a: np.ndarray, b: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """`axis_points` of the capsules with ends `a`, `b` (n, C, 3)."""
        length = np.linalg.norm(self.b_local[self.moving, :3] - self.a_local[self.moving, :3], axis=1)
        pts, radii = [], []
        for c, r in enumerate(self.radius[self.moving]):
            k = max(2, int(math.ceil(length[c] / spacing)) + 1)
            s = np.linspace(0.0, 1.0, k)
            pts.append(a[:, c, None, :] + s[None, :, None] * (b[:, c] - a[:, c])[:, None, :])
            radii.append(np.full(k, r))
        return np.concatenate(pts, axis=1), np.concatenate(radii)

    def arm_gap(self, qs: np.ndarray, other: tuple[np.ndarray, np.ndarray]) -> float:
        """The smallest gap (m) between this arm at `qs` (n, 6), step by step, and the other arm's
        `axis_points` at the same steps (m, P, 3) with their radii; the arm that arrives first
        waits at its last step."""
        pts, radii = other
        n = max(len(qs), len(pts))
        qs = np.concatenate([qs, np.repeat(qs[-1:], n - len(qs), axis=0)])
        pts = np.concatenate([pts, np.repeat(pts[-1:], n - len(pts), axis=0)])
        a, b = self.place(qs)  # (n, C, 3)
        ab = b - a
        rel = pts[:, :, None, :] - a[:, None, :, :]  # (n, P, C, 3)
        t = np.clip(np.einsum("npck,nck->npc", rel, ab) / np.maximum(np.einsum("nck,nck->nc", ab, ab), 1e-12)[:, None],
                    0.0, 1.0)
        d = np.linalg.norm(rel - t[..., None] * ab[:, None], axis=3)
        return float((d - radii[None, :, None] - self.radius[self.moving][None, None, :]).min())


def timeline(q0: np.ndarray, waypoints: list[np.ndarray], q_goal: np.ndarray | None, dq_max: float) -> np.ndarray:
    """The joints (n, 6) the goal hint passes through, one control step apart: each leg of the route
    with its largest joint at `dq_max` (rad) a step, then the way in to `q_goal` (None: none)."""
    legs = [np.asarray(q0, float)[None]]
    last = legs[0][0]
    for q in list(waypoints) + ([] if q_goal is None else [q_goal]):
        legs.append(joint_line(last, q, dq_max)[1:])
        last = np.asarray(q, float)
    return np.concatenate(legs)


def joint_line(q_from: np.ndarray, q_to: np.ndarray, resolution: float) -> np.ndarray:
    """Configurations (n, 6) from `q_from` to `q_to` (both included), no joint changing by more than
    `resolution` (rad) between two."""
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    n = max(1, int(math.ceil(float(np.abs(q_to - q_from).max()) / resolution)))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    return q_from + s * (q_to - q_from)


def straight_in(kin: DualArmKinematics, arm: str, q_pre: np.ndarray, target: np.ndarray,
                approach: np.ndarray, resolution: float) -> np.ndarray | None:
    """Configurations along the straight way in from the pre-grasp `q_pre` to `target` on `approach`
    (the joint line to the IK solution at the target, seeded from the pre-grasp; close to the
    Cartesian line over 10 cm); None when the target has no solution there."""
    sol = kin.ik(arm, np.asarray(target, float), np.asarray(q_pre, float)[None], target_axis=approach, iters=60)
    if not bool(sol.ok[0]):
        return None
    return joint_line(q_pre, sol.q[0], resolution)


def _pregrasps(kin: DualArmKinematics, arm: str, target: np.ndarray, back: float, spec: RouteSpec,
               tick: Callable[[], None] | None):
    """The other pre-grasps for `target`, in the order they are tried: (q, approach, yaw, pitch)."""
    k = 0 if arm == "left" else 1
    q_home = kin.model.home_dual()[6 * k: 6 * k + 6]
    seeds = ik_seeds(q_home, arm)
    for yaw in (0.0,) + spec.yaws:
        for pitch in spec.pitches:
            if yaw == 0.0 and pitch == spec.pitches[0]:
                continue  # the goal hint's own
            a = approach_vector(kin.model, arm, target, pitch)
            c, s = math.cos(yaw), math.sin(yaw)
            a = np.array([c * a[0] - s * a[1], s * a[0] + c * a[1], a[2]])
            sol = kin.ik(arm, target - back * a, seeds, target_axis=a, iters=100)
            if tick is not None:
                tick()
            if sol.ok.any():
                cand = sol.q[sol.ok]
                yield cand[int(np.argmin(np.abs(cand - q_home).max(axis=1)))], a, yaw, pitch


def plan_route(kin: DualArmKinematics, arm: str, q0: np.ndarray, target: np.ndarray, q_pre: np.ndarray,
               approach: np.ndarray, obstacles: np.ndarray, back: float = 0.10,
               spec: RouteSpec = DEFAULT_ROUTE, tick: Callable[[], None] | None = None,
               other: tuple[np.ndarray, np.ndarray] | None = None, dq_max: float = math.radians(1.0)) -> Route | None:
    """A clear way for `arm` from `q0` to a pre-grasp of `target` and straight in (module docstring),
    the goal hint's own pre-grasp `q_pre` / `approach` tried first; None when none is clear.
    `obstacles`: the cloud's points (N, 3), robot frame, the targets' surroundings already out.
    `other`: the other arm's `ArmSweep.axis_points` along its own `timeline` (steps of `dq_max`
    rad), kept `spec.arm_clearance` away step by step; the route's `details["timeline"]` is this
    arm's, for the next arm's plan."""
    sweep = ArmSweep(kin, arm)
    points = np.asarray(obstacles, float).reshape(-1, 3)
    q0 = np.asarray(q0, float)
    target = np.asarray(target, float)
    tried = 0
    blocked = []  # (q_pre, approach) whose way in is clear but whose direct first leg is not
    goals: dict[int, np.ndarray] = {}  # id of a candidate's pre-grasp → the IK solution at the target

    def way_in_clear(q: np.ndarray, a: np.ndarray) -> bool:
        line = straight_in(kin, arm, q, target, a, spec.resolution)
        if line is None or sweep.clearance(line, points) < spec.straight_clearance:
            return False
        goals[id(q)] = line[-1]
        return True

    def arms_clear(waypoints: list[np.ndarray]) -> tuple[bool, np.ndarray]:
        steps = timeline(q0, waypoints, goals[id(waypoints[-1])], dq_max)
        return other is None or sweep.arm_gap(steps, other) >= spec.arm_clearance, steps

    def found(waypoints: list[np.ndarray], a: np.ndarray, gap: float, kind: str, yaw, pitch) -> Route | None:
        ok, steps = arms_clear(waypoints)
        if not ok:
            return None
        return Route(waypoints, a, gap, tried, kind, {"yaw_rad": yaw, "pitch_rad": pitch, "timeline": steps})

    candidates = [(np.asarray(q_pre, float), np.asarray(approach, float), 0.0, None)]
    pool = _pregrasps(kin, arm, target, back, spec, tick)
    i = 0
    while True:
        if i < len(candidates):
            q, a, yaw, pitch = candidates[i]
        else:
            nxt = next(pool, None)
            if nxt is None:
                break
            candidates.append(nxt)
            q, a, yaw, pitch = nxt
        i += 1
        tried += 1
        if not way_in_clear(q, a):
            continue
        gap = sweep.clearance(joint_line(q0, q, spec.resolution), points)
        if gap >= spec.clearance:
            route = found([q], a, gap, "direct" if i == 1 else "turned", yaw, pitch)
            if route is not None:
                return route
        blocked.append((q, a, yaw, pitch))
        if i == 1:
            via = _via(sweep, q0, q, points, spec)
            route = None if via is None else found([via[0], q], a, via[1], "via", yaw, pitch)
            if route is not None:
                return route
    for q, a, yaw, pitch in blocked[1:]:
        via = _via(sweep, q0, q, points, spec)
        route = None if via is None else found([via[0], q], a, via[1], "via", yaw, pitch)
        if route is not None:
            return route
    return None


def _via(sweep: ArmSweep, q0: np.ndarray, q_pre: np.ndarray, points: np.ndarray,
         spec: RouteSpec) -> tuple[np.ndarray, float] | None:
    """The via configuration (and the clearance it keeps) with the shortest clear two-part path from
    `q0` to `q_pre`, among `spec.vias` fixed perturbations of points on the joint line between them
    (its middle, a third and two thirds of the way); None if none is clear."""
    rng = np.random.default_rng(spec.seed)
    lo, hi = sweep.kin.model.arm.lower, sweep.kin.model.arm.upper
    scale = np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5])  # the wrist moves the tool less: less spread there
    best = None
    for i in range(spec.vias):
        frac = (0.5, 1.0 / 3.0, 2.0 / 3.0)[i % 3]
        via = np.clip(q0 + frac * (q_pre - q0) + rng.normal(0.0, spec.via_sigma, 6) * scale, lo, hi)
        cost = float(np.abs(via - q0).max() + np.abs(q_pre - via).max())
        if best is not None and cost >= best[2]:
            continue
        first = sweep.clearance(joint_line(q0, via, spec.resolution), points)
        if first < spec.clearance:
            continue
        gap = min(first, sweep.clearance(joint_line(via, q_pre, spec.resolution), points))
        if gap >= spec.clearance:
            best = (via, gap, cost)
    return None if best is None else (best[0], best[1])
