"""Scenes of the `greenhouse` and `cluttered` tiers: a procedural plant (sim.plant) in front of the
robot, the truss's first ripe fruit to pick and its peduncle to hold.

A `greenhouse` candidate is kept when both arms have a collision-free IK goal that meets the
final orientation constraints and a seeded RRT-Connect (sim.connect) finds a collision-free path
from home to it; the straight IK approach (the scripted hint's path) is a path too, so a scene it
solves needs no search. A `cluttered` candidate (more leaves, hanging between the robot and the
truss) is kept only when the straight approach collides or breaks the orientation constraint and
the search still finds a way. `Scene.straight_ok` records which it was. Seeds give the same scene
in every process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from controller.reach import ik_seeds
from controller.robot_model import DEFAULT_MODEL, DualArmModel
from controller.task import DEFAULT_TASK, TaskSpec, assign_arms, other_arm
from sim import plant as grow
from sim.connect import SeededConnect
from sim.sampler import SamplerConfig, SceneSampler
from sim.scene import Obstacle, Scene
from sim.world import HarvestWorld

TOP = 1.4  # m above the arm bases: the top of the plant in view
BLOCK_CLEARANCE = 0.10  # m from a blocking leaf to every arm link at the goal
LEAVES_ABOVE = 0.6  # m above the grasp point: leaves higher up are out of reach and out of view


@dataclass
class GreenhouseConfig:
    """Where the truss hangs (m, robot frame) and how the plant grows (sim.plant.PlantConfig)."""

    grasp_x: tuple[float, float] = (0.50, 0.68)
    grasp_y: tuple[float, float] = (-0.12, 0.12)
    grasp_z: tuple[float, float] = (0.30, 0.55)
    plant: grow.PlantConfig = field(default_factory=grow.PlantConfig)
    neighbours: bool = True
    row_behind: bool = True
    search_iterations: int = 400  # RRT-Connect iterations before a candidate counts as closed


CLUTTERED = GreenhouseConfig(plant=grow.PlantConfig(deleafed=(0.0, 0.15), front_leaves=2, internode=(0.06, 0.09)))


class GreenhouseSampler(SceneSampler):
    """Draws greenhouse (or cluttered) scenes from integer seeds; same seed, same scene."""

    def __init__(self, tier: str = "greenhouse", world: HarvestWorld | None = None,
                 model: DualArmModel = DEFAULT_MODEL, task: TaskSpec = DEFAULT_TASK,
                 config: GreenhouseConfig | None = None, sampler_config: SamplerConfig | None = None) -> None:
        if tier not in ("greenhouse", "cluttered"):
            raise ValueError(f"GreenhouseSampler draws the greenhouse and cluttered tiers, not {tier!r}")
        super().__init__(world=world or HarvestWorld(model, visual=False), model=model, task=task,
                         config=sampler_config)
        self.tier = tier
        self.gcfg = config or (CLUTTERED if tier == "cluttered" else GreenhouseConfig())
        lo = np.concatenate([model.arm.lower, model.arm.lower]) + task.limit_margin
        hi = np.concatenate([model.arm.upper, model.arm.upper]) - task.limit_margin
        home = model.home_dual()
        self.search = SeededConnect(self.world, np.maximum(lo, home - math.pi), np.minimum(hi, home + math.pi),
                                    iterations=self.gcfg.search_iterations)

    # ------------------------------------------------------------------ public
    def sample(self, seed: int) -> Scene:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        rng = np.random.default_rng([int(seed), 1 if self.tier == "greenhouse" else 2])
        for attempt in range(self.max_attempts):
            scene = self._candidate(int(seed), rng)
            kept = self.certify(scene, np.random.default_rng([int(seed), attempt, 7]))
            if kept is not None:
                kept.rejected = attempt
                self.world.load_scene(kept)
                self.world.set_joints(self.model.home_dual())
                return kept
        raise RuntimeError(f"no feasible {self.tier} scene for seed {seed} in {self.max_attempts} attempts")

    @property
    def max_attempts(self) -> int:
        return 400 if self.tier == "cluttered" else 200

    def candidate(self, seed: int) -> Scene:
        """The first candidate of `seed`, unchecked (for rendered datasets)."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        return self._candidate(int(seed), np.random.default_rng([int(seed), 1 if self.tier == "greenhouse" else 2]))

    def certify(self, scene: Scene, rng: np.random.Generator) -> Scene | None:
        """`scene` with its goal and `straight_ok` filled in if this tier keeps it, else None.
        A cluttered scene whose straight way in is open gets leaves hung across it first: each
        where an arm's link passes on the straight path, at least `BLOCK_CLEARANCE` from every
        link at the goal, so that the goal stays free and only the straight way is closed."""
        home = self.model.home_dual()
        path = self.plan(scene)  # the straight approach (loads the scene)
        if path is not None and self.tier == "greenhouse":
            return replace(scene, goal_q=tuple(float(v) for v in path[-1]), straight_ok=True)
        goal = path[-1] if path is not None else self.goal(scene)
        if goal is None:
            return None
        if path is not None:  # cluttered: close the straight way
            scene = self._block(scene, path, goal, rng)
            if scene is None or self.plan(scene) is not None or not self.search.valid(goal):
                return None
        if self.search.path(home, goal, rng) is None:
            return None
        self.world.set_joints(home)
        return replace(scene, goal_q=tuple(float(v) for v in goal), straight_ok=False)

    def _block(self, scene: Scene, path: np.ndarray, goal: np.ndarray, rng: np.random.Generator) -> Scene | None:
        w = self.world
        w.set_joints(goal)
        at_goal = np.vstack([w.link_poses(arm)[:, :3, 3] for arm in ("left", "right")])
        leaves = []
        for k in range(self.gcfg.plant.front_leaves):
            for _ in range(20):
                q = path[int(rng.uniform(0.3, 0.75) * (len(path) - 1))]
                w.set_joints(q)
                arm = scene.tomato_arm if k % 2 == 0 else scene.branch_arm
                point = w.link_poses(arm)[int(rng.integers(2, 7)), :3, 3] + rng.normal(0.0, 0.01, 3)
                if np.linalg.norm(at_goal - point, axis=1).min() >= BLOCK_CLEARANCE:
                    break
            else:
                return None
            node = point + np.array([float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05)),
                                     float(rng.uniform(0.18, 0.30))])
            leaves += grow.hanging_leaf(rng, node, point, self.gcfg.plant, f"across{k}")
        w.set_joints(self.model.home_dual())
        blocked = replace(scene, obstacles=scene.obstacles + leaves)
        w.load_scene(blocked)
        return blocked if self.search.valid(self.model.home_dual()) else None

    def goal(self, scene: Scene) -> np.ndarray | None:
        """A collision-free IK goal (12,) with both TCPs on their targets and the final orientation
        constraints met, the pair of solutions closest to home first; None if there is none."""
        self.world.load_scene(scene)
        home = self.model.home_dual()
        targets = scene.targets()
        approach = {scene.tomato_arm: np.array(scene.tomato_approach),
                    scene.branch_arm: np.array(scene.branch_approach)}
        per_arm = []
        for k, arm in enumerate(("left", "right")):
            q_home = home[6 * k: 6 * k + 6]
            sol = self.kin.ik(arm, targets[arm], ik_seeds(q_home, arm),
                              target_axis=approach[arm], iters=150)
            if not sol.ok.any():
                return None
            cand = sol.q[sol.ok]
            per_arm.append(cand[np.argsort(np.abs(cand - q_home).max(axis=1))][:4])
        for ql in per_arm[0]:
            for qr in per_arm[1]:
                q = np.concatenate([ql, qr])
                if self.search.valid(q):
                    return q
        return None

    # ------------------------------------------------------------------ the plant
    def _candidate(self, seed: int, rng: np.random.Generator) -> Scene:
        g, pc = self.gcfg, self.gcfg.plant
        ground = self.model.ground_z
        grasp = np.array([rng.uniform(*g.grasp_x), rng.uniform(*g.grasp_y), rng.uniform(*g.grasp_z)])
        tilt = float(rng.uniform(*pc.peduncle_tilt))
        azim = float(rng.uniform(-math.pi / 4, math.pi / 4))  # leaning back towards the stem (+x)
        up = np.array([math.sin(tilt) * math.cos(azim), math.sin(tilt) * math.sin(azim), math.cos(tilt)])
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        t = grow.grow_truss(rng, grasp, up, side, pc)
        stem_at = t.junction + np.array([float(rng.uniform(0.004, 0.008)), 0.0, 0.0])
        obstacles, stem = grow.grow_stem(rng, stem_at, ground, TOP, pc)
        obstacles += grow.grow_leaves(rng, stem, grasp[2] - float(rng.uniform(*pc.deleafed)), grasp[2] + LEAVES_ABOVE,
                                      pc, "leaves")
        obstacles += t.parts
        if g.neighbours:
            for k, s in enumerate((-1.0, 1.0)):
                at = stem_at + np.array([float(rng.uniform(-0.05, 0.05)), s * float(rng.uniform(*pc.plant_spacing)),
                                         float(rng.uniform(-0.15, 0.15))])
                obstacles += grow.neighbour(rng, at, ground, TOP, pc, f"n{k}", collide=True)
        if g.row_behind:
            back = float(rng.uniform(*pc.double_row))
            for k, y in enumerate((-0.35, 0.0, 0.35)):
                at = stem_at + np.array([back, y + float(rng.uniform(-0.08, 0.08)), float(rng.uniform(-0.1, 0.1))])
                obstacles += grow.neighbour(rng, at, ground, TOP, pc, f"b{k}", collide=False)
        obstacles += grow.fixtures(rng, float(stem_at[0]), ground, TOP)
        truss = t.truss
        target = truss.fruits[truss.target]
        tomato = np.array(target.center)
        tomato_arm = assign_arms(tomato, grasp)
        axis = (t.branch_end - t.branch_start) / np.linalg.norm(t.branch_end - t.branch_start)
        t_app = self._approach(tomato_arm, tomato, None, float(rng.uniform(*self.cfg.approach_pitch)))
        b_app = self._approach(other_arm(tomato_arm), grasp, axis, float(rng.uniform(*self.cfg.approach_pitch)))
        return Scene(
            seed=seed, tomato_center=tuple(float(v) for v in tomato), tomato_radius=target.radius,
            branch_start=tuple(float(v) for v in t.branch_start), branch_end=tuple(float(v) for v in t.branch_end),
            branch_radius=truss.peduncle_radius, branch_point=tuple(float(v) for v in grasp), tomato_arm=tomato_arm,
            tomato_approach=tuple(float(v) for v in t_app), branch_approach=tuple(float(v) for v in b_app),
            obstacles=_drop_far(obstacles), tier=self.tier, truss=truss,
        )


def _drop_far(obstacles: list[Obstacle], reach: float = 3.2) -> list[Obstacle]:
    """Parts further than `reach` (m) from the robot are of no use to anyone (nor the camera)."""
    return [o for o in obstacles if float(np.linalg.norm(o.position[:2])) < reach]
