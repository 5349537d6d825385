"""The policy's observation and action mapping, shared by training (sim) and the robot (controller).

Arms are ordered by *role* inside the policy: the tomato arm first, the branch arm second; the
role flag says which physical arm holds which role. `to_model_order` maps a 12-D role-ordered
joint delta back to the robot model's joint order (left 0-5, right 6-11).

Three layouts exist:
- ``paper``: the paper's 30 values, per arm (6 joints, TCP position, TCP Euler angles) plus the
  tomato and branch positions, role-ordered.
- ``relative`` (shipped until v11): scaled joints, TCP position and approach vector, target-minus-TCP,
  distance, the orientation-error vector of each arm, elbow and wrist points for the collision
  part, and the role flag. Every value is O(1) in SI units.
- ``goal`` (shipped): ``relative`` plus, per arm, the goal hint (`controller.pregrasp.GoalHint`: the joint
  step towards the arm's pre-grasp configuration, then the IK hint along the approach line) and
  the joint gap still to cover to that pre-grasp (rad / π). Building the first observation of a
  new target solves an IK problem (~0.2 s); `ObservationBuilder.prepare` does it ahead of time.
- ``obstacle``: ``goal`` plus, per arm, the proximity of the plant at 8 points along the arm
  (`controller.obstacles`: the direction to the nearest point of the look's obstacle cloud times
  its proximity, and the proximity; 32 values an arm) in the collision part. `prepare` takes the
  cloud of the look the targets come from.

Each layout names its three parts (tomato, branch, collision) as index lists for the
task-decoupled network.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from controller.kinematics import DualArmKinematics, matrix_to_rpy
from controller.obstacles import ARM_POINTS, DEFAULT_OBSTACLES, FEATURES_PER_POINT, ObstacleCloud, arm_points
from controller.pregrasp import GoalHint
from controller.route import RouteSpec
from controller.task import DEFAULT_TASK, TaskSpec, other_arm

LAYOUTS = ("relative", "paper", "goal", "obstacle")


@dataclass(frozen=True)
class ObservationLayout:
    """Names and part indices of an observation vector."""

    name: str
    names: tuple[str, ...]
    tomato_part: tuple[int, ...]
    branch_part: tuple[int, ...]
    collision_part: tuple[int, ...]

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def hint_indices(self) -> list[int]:
        """Where the IK hint (both arms, role order, action units) sits in the observation."""
        return [i for i, n in enumerate(self.names) if ".ik_hint[" in n]

    @property
    def goal_hint_indices(self) -> list[int]:
        """Where the goal hint (both arms, role order, action units) sits; empty if the layout has none."""
        return [i for i, n in enumerate(self.names) if ".goal_hint[" in n]

    def expert_indices(self, source: str) -> list[int]:
        """The observation's scripted action for a demonstration `source`: "hint" or "goal"."""
        idx = {"hint": self.hint_indices, "goal": self.goal_hint_indices}.get(source)
        if idx is None:
            raise ValueError(f"no scripted action named {source!r} in an observation (expected hint or goal)")
        if not idx:
            raise ValueError(f"observation layout {self.name!r} carries no {source} hint")
        return idx

    def fingerprint(self) -> str:
        blob = json.dumps([self.name, self.names, self.tomato_part, self.branch_part, self.collision_part]).encode()
        return hashlib.sha256(blob).hexdigest()


def _vec(prefix: str, n: int) -> list[str]:
    return [f"{prefix}[{i}]" for i in range(n)]


def _relative_layout(goal: bool = False, obstacles: bool = False) -> ObservationLayout:
    names: list[str] = []
    parts: dict[str, list[int]] = {"t": [], "b": [], "c": []}

    def add(part: str, items: list[str]) -> None:
        idx = list(range(len(names), len(names) + len(items)))
        names.extend(items)
        for p in part:
            parts[p].extend(idx)

    for role, tgt in (("t", "tomato"), ("b", "branch")):
        add(role + "c", _vec(f"{role}.q_over_pi", 6))
        add(role + "c", _vec(f"{role}.tcp", 3))
        add(role + "c", _vec(f"{role}.approach", 3))
        add(role, _vec(f"{role}.{tgt}_minus_tcp", 3))
        add(role, [f"{role}.dist"])
        add(role, _vec(f"{role}.orient_err", 3))
        add(role + "c", _vec(f"{role}.elbow", 3))
        add(role + "c", _vec(f"{role}.wrist", 3))
        add(role + "c", _vec(f"{role}.ik_hint", 6))
        if goal:
            add(role + "c", _vec(f"{role}.goal_hint", 6))
            add(role + "c", [f"{role}.pregrasp_gap_over_pi"])
        if obstacles:
            add("c", [f"{role}.near_{p}[{i}]" for p in ARM_POINTS for i in range(FEATURES_PER_POINT)])
    add("tbc", ["role_left_is_tomato"])
    add("c", _vec("tomato", 3))
    add("c", _vec("branch", 3))
    name = "obstacle" if obstacles else "goal" if goal else "relative"
    return ObservationLayout(name, tuple(names), tuple(parts["t"]), tuple(parts["b"]),
                             tuple(parts["c"]))


def _paper_layout() -> ObservationLayout:
    names: list[str] = []
    for role in ("t", "b"):
        names += _vec(f"{role}.q", 6) + _vec(f"{role}.tcp", 3) + _vec(f"{role}.euler", 3)
    names += _vec("tomato", 3) + _vec("branch", 3)
    t = tuple(range(0, 12)) + tuple(range(24, 27))
    b = tuple(range(12, 24)) + tuple(range(27, 30))
    c = tuple(range(0, 24))
    return ObservationLayout("paper", tuple(names), t, b, c)


def get_layout(name: str) -> ObservationLayout:
    if name == "relative":
        return _relative_layout()
    if name == "paper":
        return _paper_layout()
    if name == "goal":
        return _relative_layout(goal=True)
    if name == "obstacle":
        return _relative_layout(goal=True, obstacles=True)
    raise ValueError(f"unknown observation layout {name!r}; expected one of {LAYOUTS}")


class ObservationBuilder:
    """Builds observations from joint readings and target positions (rad, m, robot frame)."""

    def __init__(self, layout: str = "relative", kin: DualArmKinematics | None = None,
                 task: TaskSpec = DEFAULT_TASK, route: RouteSpec | None = None) -> None:
        """`route`: check the goal hint's way against the look's cloud and go around the plant
        (`controller.route`; layouts with a goal hint only)."""
        self.layout = get_layout(layout)
        self.kin = kin or DualArmKinematics()
        self.task = task
        self.goal = GoalHint(self.kin, task.dq_max, route=route) if self.layout.goal_hint_indices else None
        self.obstacles: ObstacleCloud | None = None
        self.obstacle_spec = DEFAULT_OBSTACLES

    @property
    def needs_obstacles(self) -> bool:
        """Whether `prepare` must be given the look's obstacle cloud (the ``obstacle`` layout)."""
        return self.layout.name == "obstacle"

    @property
    def uses_obstacles(self) -> bool:
        """Whether `prepare` reads the look's obstacle cloud (the ``obstacle`` layout, or a goal hint
        that routes around the plant)."""
        return self.needs_obstacles or (self.goal is not None and self.goal.route_spec is not None)

    def prepare(self, tomato: np.ndarray, branch: np.ndarray, tomato_arm: str,
                tick: Callable[[], None] | None = None, obstacles: ObstacleCloud | None = None,
                q12: np.ndarray | None = None) -> None:
        """Do now the slow part of the first observation of these targets (the goal layout's IK);
        `tick()` is called every ~0.1 s of it (a watchdog's keep-alive). `obstacles`: the cloud of
        the look these targets come from (its targets' surroundings out); the ``obstacle`` layout
        refuses to go on without one. `q12` (rad, model order): the joints the approach starts
        from, for the goal hint's route (without them, or without a cloud, it keeps its direct line)."""
        if self.needs_obstacles:
            if obstacles is None:
                raise ValueError("the obstacle layout needs the look's obstacle cloud; none was given")
            self.obstacles = obstacles
        if self.goal is not None:
            self.goal.prepare({tomato_arm: np.asarray(tomato, float), other_arm(tomato_arm): np.asarray(branch, float)},
                              tick, q12=q12, obstacles=None if obstacles is None else obstacles.points)

    def build(self, q12: np.ndarray, tomato: np.ndarray, branch: np.ndarray, tomato_arm: str) -> np.ndarray:
        """Observation (float32) for joints `q12` (model order) and targets, with `tomato_arm` role."""
        q12 = np.asarray(q12, dtype=float)
        if q12.shape != (12,) or not np.all(np.isfinite(q12)):
            raise ValueError("joint reading must be 12 finite values")
        tomato, branch = np.asarray(tomato, float), np.asarray(branch, float)
        if tomato.shape != (3,) or branch.shape != (3,) or not (np.all(np.isfinite(tomato)) and np.all(np.isfinite(branch))):
            raise ValueError("targets must be finite 3-vectors")
        if tomato_arm not in ("left", "right"):
            raise ValueError(f"tomato_arm must be 'left' or 'right', got {tomato_arm!r}")
        roles = (tomato_arm, other_arm(tomato_arm))
        q = {"left": q12[:6], "right": q12[6:]}
        if self.layout.name == "paper":
            out = []
            for arm in roles:
                tcp = self.kin.tcp(arm, q[arm])
                out += [q[arm], tcp[:3, 3], matrix_to_rpy(tcp[:3, :3])]
            out += [tomato, branch]
            return np.concatenate(out).astype(np.float32)
        out = []
        for arm, target, kind in ((roles[0], tomato, "tomato"), (roles[1], branch, "branch")):
            frames = self.kin.link_frames(arm, q[arm])
            flange = frames[5]
            approach = flange[:3, 2]
            tcp = flange[:3, 3] + self.kin.model.tool.length * approach
            diff = target - tcp
            dist = float(np.linalg.norm(diff))
            if kind == "tomato":
                err = np.cross(approach, diff / max(dist, 1e-6))  # |err| = sin(theta)
            else:
                err = diff - np.dot(diff, approach) * approach  # offset of the point from the line
                err = err / 0.05
            hint = self.ik_hint(arm, q[arm], target, frames=frames)
            out += [q[arm] / math.pi, tcp, approach, diff, [dist], err, frames[2, :3, 3], frames[4, :3, 3], hint]
            if self.goal is not None:
                step, gap = self.goal.step(arm, q[arm], tcp, approach, target, hint)
                out += [step, [gap / math.pi]]
            if self.needs_obstacles:
                if self.obstacles is None:
                    raise ValueError("the obstacle layout needs prepare(..., obstacles=cloud) before build")
                out.append(self.obstacles.features(arm_points(self.kin, arm, frames)))
        out += [[1.0 if tomato_arm == "left" else -1.0], tomato, branch]
        return np.concatenate([np.ravel(v) for v in out]).astype(np.float32)

    def ik_hint(self, arm: str, q6: np.ndarray, target: np.ndarray, w: float = 0.3, lam: float = 0.05,
                reach: float = 0.05, frames: np.ndarray | None = None) -> np.ndarray:
        """A damped least-squares joint step towards `target` while pointing the tool at it, in action units.

        Task error: the position error (clipped to `reach` m) and `w`·(approach × unit vector to the
        target); the DLS step is divided by Δmax and scaled into [-1, 1] with one common factor.
        Near the target (< 1 cm) only the position term remains. Everything is in the robot frame;
        `frames` are the arm's link frames there when the caller has them already.
        """
        if frames is None:
            frames = self.kin.link_frames(arm, q6)
        jac, tcp = self.kin.arm.jacobian_from_frames(frames)
        e = target - tcp[:3, 3]
        d = float(np.linalg.norm(e))
        ep = e * min(1.0, reach / max(d, 1e-9))
        er = np.cross(tcp[:3, 2], e / d) if d > 0.01 else np.zeros(3)
        jj = jac.copy()
        jj[3:] *= w
        dq = jj.T @ np.linalg.solve(jj @ jj.T + lam**2 * np.eye(6), np.concatenate([ep, w * er]))
        a = dq / self.task.dq_max
        return a / max(1.0, float(np.abs(a).max()))

    def to_model_order(self, action_role: np.ndarray, tomato_arm: str) -> np.ndarray:
        """Role-ordered 12-D vector (tomato arm, branch arm) → model order (left, right)."""
        a = np.asarray(action_role)
        if tomato_arm == "left":
            return a.copy()
        return np.concatenate([a[6:], a[:6]])

    def to_role_order(self, model_vec: np.ndarray, tomato_arm: str) -> np.ndarray:
        """Inverse of `to_model_order` (the mapping is its own inverse)."""
        return self.to_model_order(model_vec, tomato_arm)

    def action_to_delta(self, action_role: np.ndarray, tomato_arm: str) -> np.ndarray:
        """Policy output in [-1, 1] (role order) → joint deltas (rad, model order), bounded by Δmax.
        A non-finite output stays non-finite (the safety guard halts on it)."""
        a = np.clip(np.asarray(action_role, float), -1.0, 1.0)
        return self.to_model_order(a, tomato_arm) * self.task.dq_max

    def path_to_actions(self, path: np.ndarray, tomato_arm: str) -> np.ndarray:
        """A joint path (n, 12) rad, model order → the (n-1, 12) role-ordered actions that step
        along it (the inverse of `action_to_delta`, unclipped)."""
        deltas = np.diff(np.asarray(path, float), axis=0) / self.task.dq_max
        return np.array([self.to_role_order(d, tomato_arm) for d in deltas]).reshape(-1, 12)

    def fingerprint(self) -> dict:
        """What a policy trained with this builder depends on."""
        return {
            "robot_model": self.kin.model.fingerprint(),
            "observation_layout": self.layout.name,
            "observation_layout_sha256": self.layout.fingerprint(),
            "observation_size": self.layout.size,
            "dq_max_rad": self.task.dq_max,
            "rate_hz": self.task.rate_hz,
            "joint_order": self.kin.model.joint_names(),
            "action_order": "role: tomato arm j1-j6, branch arm j1-j6",
            **({"obstacles": asdict(self.obstacle_spec)} if self.needs_obstacles else {}),
        }
