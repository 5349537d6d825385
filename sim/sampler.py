"""Seeded scene sampler (method.md): branch, tomato, plant obstacles, and a feasibility check.

A candidate scene is kept only if both arms have a collision-free IK goal that meets the final
orientation constraints, reached by a collision-free joint path from home to a pre-grasp pose
10 cm back along the approach and a straight approach from there (checked at 1 cm spacing).
That path is also the IK demonstration used by training and the scripted baselines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.kinematics import DualArmKinematics
from controller.reach import approach_vector, ik_seeds
from controller.robot_model import DEFAULT_MODEL, DualArmModel
from controller.task import DEFAULT_TASK, GRASP_ABOVE_TOMATO, TaskSpec, assign_arms, other_arm
from sim.scene import Obstacle, Scene
from sim.world import HarvestWorld

MAX_ATTEMPTS = 200


@dataclass
class SamplerConfig:
    """Ranges of the sampled scene (m, rad)."""

    branch_x: tuple[float, float] = (0.52, 0.70)
    branch_y: tuple[float, float] = (-0.12, 0.12)
    branch_z: tuple[float, float] = (0.30, 0.55)  # grasp point height above the arm bases
    branch_tilt: float = math.radians(20.0)
    branch_length: tuple[float, float] = (0.30, 0.40)
    branch_radius: tuple[float, float] = (0.005, 0.0075)
    tomato_radius: tuple[float, float] = (0.045, 0.055)
    tomato_gap: tuple[float, float] = (0.015, 0.04)  # lateral gap between tomato and branch
    approach_pitch: tuple[float, float] = (0.0, math.radians(15.0))  # downward tilt of approaches
    leaves: tuple[int, int] = (2, 4)
    pregrasp: float = 0.10  # m back along the approach
    max_demo_steps: int = 240


class SceneSampler:
    """Draws feasible scenes from integer seeds; the same seed always gives the same scene."""

    def __init__(self, world: HarvestWorld | None = None, model: DualArmModel = DEFAULT_MODEL,
                 task: TaskSpec = DEFAULT_TASK, config: SamplerConfig | None = None) -> None:
        self.world = world or HarvestWorld(model)
        self.kin = DualArmKinematics(model)
        self.model = model
        self.task = task
        self.cfg = config or SamplerConfig()

    # ------------------------------------------------------------------ public
    def sample(self, seed: int) -> Scene:
        """The feasible scene of `seed`; `rejected` counts the candidates thrown away first."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        rng = np.random.default_rng(int(seed))
        for attempt in range(MAX_ATTEMPTS):
            scene = self._candidate(int(seed), rng)
            plan = self.plan(scene)
            if plan is not None:
                scene.goal_q = tuple(float(v) for v in plan[-1])
                scene.rejected = attempt
                self.world.load_scene(scene)
                self.world.set_joints(self.model.home_dual())
                return scene
        raise RuntimeError(f"no feasible scene for seed {seed} in {MAX_ATTEMPTS} attempts")

    def candidate(self, seed: int) -> Scene:
        """The first candidate scene of `seed`, without the reachability checks (rendered datasets do
        not need a feasible approach; it equals `sample(seed)` whenever that accepted it first)."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        return self._candidate(int(seed), np.random.default_rng(int(seed)))

    def plan(self, scene: Scene) -> np.ndarray | None:
        """The IK demonstration (steps+1, 12) from home to both targets, or None if infeasible."""
        lines = self.approach_lines(scene)
        if lines is None:
            return None
        q_pre, approach_cfgs = lines
        path = self._interpolate(self.model.home_dual(), q_pre)
        for q in approach_cfgs[1:]:
            path = np.vstack([path, self._interpolate(path[-1], q)[1:]])
        if len(path) - 1 > self.cfg.max_demo_steps:
            return None
        for q in path:
            if self.world.in_collision(q):
                return None
        return path

    def approach_lines(self, scene: Scene) -> tuple[np.ndarray, list[np.ndarray]] | None:
        """The pre-grasp configuration (12,) `pregrasp` m back along both approach vectors, and the
        configurations (1 cm apart) that move both TCPs along their straight approach lines to the
        IK goals meeting the orientation constraints; None if IK fails. Loads `scene`."""
        w, kin, cfg = self.world, self.kin, self.cfg
        w.load_scene(scene)
        home = self.model.home_dual()
        targets = scene.targets()
        approach = {scene.tomato_arm: np.array(scene.tomato_approach), scene.branch_arm: np.array(scene.branch_approach)}
        pre, lines = {}, {}
        for k, arm in enumerate(("left", "right")):
            a = approach[arm]
            q_home = home[6 * k: 6 * k + 6]
            seeds = ik_seeds(q_home, arm)
            sol = kin.ik(arm, targets[arm], seeds, target_axis=a, iters=150)
            if not sol.ok.any():
                return None
            # closest solution to home (shortest joint move)
            cand = sol.q[sol.ok]
            order = np.argsort(np.abs(cand - q_home).max(axis=1))
            found = False
            for q_goal in cand[order[:4]]:
                # Cartesian line from pre-grasp to goal, tracked by IK from the goal backwards
                line = [q_goal]
                ok = True
                for s in np.linspace(0.01, cfg.pregrasp, int(round(cfg.pregrasp / 0.01))):
                    r = kin.ik(arm, targets[arm] - s * a, line[-1], target_axis=a, iters=40)
                    if not r.ok or np.abs(r.q - line[-1]).max() > math.radians(20):
                        ok = False
                        break
                    line.append(r.q)
                if ok:
                    pre[arm], lines[arm] = line[-1], line[::-1]
                    found = True
                    break
            if not found:
                return None
        q_pre = np.concatenate([pre["left"], pre["right"]])
        # straight approach: both arms move along their lines together
        n = max(len(lines["left"]), len(lines["right"]))
        approach_cfgs = []
        for i in range(n):
            ql = lines["left"][min(i, len(lines["left"]) - 1)]
            qr = lines["right"][min(i, len(lines["right"]) - 1)]
            approach_cfgs.append(np.concatenate([ql, qr]))
        return q_pre, approach_cfgs

    # ------------------------------------------------------------------ internals

    def _interpolate(self, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
        """Joint-space segment from qa to qb in steps of at most dq_max per joint."""
        steps = max(1, int(math.ceil(np.abs(qb - qa).max() / (self.task.dq_max * 0.999))))
        t = np.linspace(0.0, 1.0, steps + 1)[:, None]
        return qa + t * (qb - qa)

    def _candidate(self, seed: int, rng: np.random.Generator) -> Scene:
        c = self.cfg
        u = lambda lo_hi: float(rng.uniform(*lo_hi))  # noqa: E731
        point = np.array([u(c.branch_x), u(c.branch_y), u(c.branch_z)])
        tilt, azim = float(rng.uniform(0.0, c.branch_tilt)), float(rng.uniform(-math.pi, math.pi))
        axis = np.array([math.sin(tilt) * math.cos(azim), math.sin(tilt) * math.sin(azim), math.cos(tilt)])
        length = u(c.branch_length)
        frac = float(rng.uniform(0.65, 0.85))  # grasp point position along the branch from its lower end
        start = point - frac * length * axis
        end = point + (1.0 - frac) * length * axis
        b_radius = u(c.branch_radius)
        t_radius = u(c.tomato_radius)
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        lateral = np.array([0.0, 1.0, 0.0]) - axis[1] * axis
        lateral /= np.linalg.norm(lateral)
        hang = point - (GRASP_ABOVE_TOMATO + t_radius) * axis
        tomato = hang + side * (t_radius + b_radius + u(c.tomato_gap)) * lateral
        tomato_arm = assign_arms(tomato, point)
        branch_arm = other_arm(tomato_arm)
        t_app = self._approach(tomato_arm, tomato, None, float(rng.uniform(*c.approach_pitch)))
        b_app = self._approach(branch_arm, point, axis, float(rng.uniform(*c.approach_pitch)))
        obstacles = self._plant(rng, point, tomato)
        return Scene(
            seed=seed, tomato_center=tuple(tomato), tomato_radius=t_radius,
            branch_start=tuple(start), branch_end=tuple(end), branch_radius=b_radius,
            branch_point=tuple(point), tomato_arm=tomato_arm,
            tomato_approach=tuple(t_app), branch_approach=tuple(b_app), obstacles=obstacles,
        )

    def _approach(self, arm: str, target: np.ndarray, branch_axis: np.ndarray | None, pitch: float) -> np.ndarray:
        """Approach vector (`controller.pregrasp.approach_vector`), perpendicular to the branch axis."""
        return approach_vector(self.model, arm, target, pitch, branch_axis)

    def _plant(self, rng: np.random.Generator, point: np.ndarray, tomato: np.ndarray) -> list[Obstacle]:
        ground = self.model.ground_z
        top = 1.4
        stem_xy = point[:2] + np.array([rng.uniform(0.12, 0.20), rng.uniform(-0.05, 0.05)])
        h = top - ground
        stem = Obstacle("stem", "stem", "cylinder", (stem_xy[0], stem_xy[1], ground + h / 2), (0, 0, 0, 1),
                        (float(rng.uniform(0.010, 0.015)), h), (0.25, 0.45, 0.15, 1.0))
        sy = stem_xy[1] + (0.03 if rng.uniform() < 0.5 else -0.03)
        string = Obstacle("string", "string", "cylinder", (stem_xy[0] + 0.01, sy, ground + h / 2), (0, 0, 0, 1),
                          (0.002, h), (0.9, 0.9, 0.85, 1.0))
        out = [stem, string]
        for i in range(int(rng.integers(self.cfg.leaves[0], self.cfg.leaves[1] + 1))):
            yaw = float(rng.uniform(-math.pi, math.pi))
            # leaves grow from the stem, away from the robot (their centre is not in front of the stem)
            yaw = math.copysign(max(abs(yaw), math.pi / 3), yaw)
            half = (float(rng.uniform(0.06, 0.10)), float(rng.uniform(0.03, 0.05)), 0.002)
            z = float(rng.uniform(0.05, 1.0))
            centre = np.array([stem_xy[0] + math.cos(yaw) * half[0], stem_xy[1] + math.sin(yaw) * half[0], z])
            quat = _leaf_quat(yaw, float(rng.uniform(0.1, 0.5)))
            out.append(Obstacle(f"leaf{i}", "leaf", "box", tuple(centre), quat, half, (0.2, 0.55, 0.15, 1.0)))
        return out


def _leaf_quat(yaw: float, droop: float) -> tuple[float, float, float, float]:
    """Quaternion of a leaf: long axis along `yaw`, pitched down by `droop` (rad)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(droop / 2), math.sin(droop / 2)
    # q = qz(yaw) * qy(droop)
    return (-sy * sp, cy * sp, sy * cp, cy * cp)
