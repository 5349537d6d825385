"""The paper's MDP as a gymnasium environment: dual-arm approach to a tomato and a branch.

Kinematic stepping: the clipped joint deltas are applied (optionally through a first-order arm
lag), joint limits enforced, and the PyBullet world checked for collisions. The observation is
built by `controller.observation`, the same code the robot runs. Actions are role-ordered
(tomato arm j1-6, branch arm j1-6) in [-1, 1], scaled to at most Δmax per joint and step.

Success (method.md): both TCPs within ε of their true targets at once; on every step an arm
spends between ε and 10 cm from its target (the last 10 cm of its approach), tomato-arm
θ ≤ 10° and branch-arm d ≤ 10 mm; no collision; within 300 steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from controller.kinematics import DualArmKinematics
from controller.observation import ObservationBuilder
from controller.robot_model import DEFAULT_MODEL, DualArmModel
from controller.route import DEFAULT_ROUTE
from controller.seeds import HELD_OUT, TEST_SEED_START, TRAIN_SEEDS, VALIDATION_SEEDS  # noqa: F401
from controller.task import DEFAULT_TASK, TaskSpec, branch_line_distance, other_arm, tomato_angle
from sim.scene import Scene
from sim.tiers import DEFAULT_TIER, check_tier, sampler_for


@dataclass
class RobustConfig:
    """Randomisation of what the robot sees and does (SI units). Zero = the ideal simulator."""

    target_noise: float = 0.0  # m, std of a per-episode offset of the observed targets
    target_jitter: float = 0.0  # m, std of per-step noise on the observed targets
    joint_noise: float = 0.0  # rad, std of per-step joint reading noise
    latency_prob: float = 0.0  # probability per episode that readings are one step late
    lag_alpha: tuple[float, float] = (1.0, 1.0)  # executed = a*cmd + (1-a)*previous executed

    @classmethod
    def training(cls) -> "RobustConfig":
        return cls(target_noise=0.004, target_jitter=0.0005, joint_noise=math.radians(0.02),
                   latency_prob=0.5, lag_alpha=(0.6, 1.0))


@dataclass
class EnvConfig:
    layout: str = "relative"
    tier: str = DEFAULT_TIER  # scene tier (sim.tiers): simple | greenhouse | cluttered
    seed_range: tuple[int, int] = TRAIN_SEEDS
    robust: RobustConfig = field(default_factory=RobustConfig)
    w_dist: float = 1.0  # per m of summed distance, per step
    w_progress: float = 10.0  # per m of summed distance gained this step (potential-based shaping)
    w_theta: float = 0.5  # per unit of theta/pi, per step
    w_line: float = 0.5  # per unit of min(d / 5 cm, 1), per step
    w_violation: float = 1.0  # per arm and step spent violating its constraint in the zone
    success_bonus: float = 10.0
    #: > 0: a residual policy's environment: the action is a correction on the observation's goal
    #: hint, executed as clip(goal hint + residual × action, -1, 1) (`sim.networks.compose_residual`)
    residual: float = 0.0
    #: the goal hint goes around the plant the look's cloud shows (`controller.route`)
    route: bool = False


class DualArmHarvestEnv(gym.Env):
    """One dual-arm approach per episode; `reset(options={"scene_seed": s})` picks the scene."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, model: DualArmModel = DEFAULT_MODEL,
                 task: TaskSpec = DEFAULT_TASK, scenes: list[Scene] | None = None) -> None:
        super().__init__()
        self.cfg = config or EnvConfig()
        self.task = task
        self.kin = DualArmKinematics(model)
        self.obs_builder = ObservationBuilder(self.cfg.layout, self.kin, task,
                                              route=DEFAULT_ROUTE if self.cfg.route else None)
        self.sampler = sampler_for(check_tier(self.cfg.tier), model=model, task=task)
        self.world = self.sampler.world
        self._scenes = {s.seed: s for s in (scenes or [])}
        n = self.obs_builder.layout.size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (12,), np.float32)
        self.lower = np.concatenate([model.arm.lower, model.arm.lower]) + task.limit_margin
        self.upper = np.concatenate([model.arm.upper, model.arm.upper]) - task.limit_margin
        self.scene: Scene | None = None
        if self.cfg.residual:
            if self.cfg.residual < 0:
                raise ValueError(f"residual scale must not be negative, got {self.cfg.residual}")
            self._base_idx = self.obs_builder.layout.expert_indices("goal")
        self._seen_obs = np.zeros(n, np.float32)
        self._looks: dict[int, object] = {}  # scene seed → its ObstacleCloud seen from home (obstacle layout)
        self.cloud = None  # this episode's obstacle cloud (obstacle layout)
        self.look_s = 0.0  # s, making the scene's cloud from its depth image (the robot's cost of it)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        rng = self.np_random
        if "scene_seed" in options:
            scene_seed = int(options["scene_seed"])
        else:
            lo, hi = self.cfg.seed_range
            scene_seed = int(rng.integers(lo, hi))
        self.scene = self._get_scene(scene_seed)
        rc = self.cfg.robust
        tn = float(options.get("target_noise", rc.target_noise))
        self._target_offset = {k: rng.normal(0.0, tn, 3) if tn > 0 else np.zeros(3) for k in ("tomato", "branch")}
        self._late = bool(rng.uniform() < rc.latency_prob)
        self._alpha = float(rng.uniform(*rc.lag_alpha))
        self.q = self.kin.model.home_dual().copy()
        self._q_prev = self.q.copy()
        self._exec_prev = np.zeros(12)
        self.steps = 0
        self.joint_path = 0.0  # rad, summed |dq| over both arms
        self.tomato_arm = self.scene.tomato_arm
        self.true_targets = {"tomato": np.array(self.scene.tomato_center), "branch": np.array(self.scene.branch_point)}
        self._violating = {"tomato": False, "branch": False}
        self._metrics = self.measure(self.q)
        self.trace: list[dict] = [self._metrics]
        seen = self.observed_targets()
        look = self.look() if self.obs_builder.uses_obstacles else None
        t0 = time.perf_counter()
        if look is not None:  # what the camera saw at PERCEIVE, less the seen targets
            self.cloud = look.without_targets(seen["tomato"], seen["branch"])
        self.obs_builder.prepare(seen["tomato"], seen["branch"], self.tomato_arm, obstacles=self.cloud,
                                 q12=self.q)  # a new approach
        # s, the observation's set-up: the goal layout's IK, the obstacle layout's cloud from its depth image
        self.setup_s = time.perf_counter() - t0 + (self.look_s if look is not None else 0.0)
        return self._observe(), self._info(False, [])

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (12,):
            raise ValueError(f"action must have 12 values, got shape {a.shape}")
        if self.cfg.residual:  # the correction is on the goal hint of the observation the policy saw
            a = np.clip(self._seen_obs[self._base_idx] + self.cfg.residual * np.nan_to_num(a, nan=0.0), -1.0, 1.0)
        cmd = self.obs_builder.action_to_delta(np.nan_to_num(a, nan=0.0), self.tomato_arm)
        executed = self._alpha * cmd + (1.0 - self._alpha) * self._exec_prev
        self._exec_prev = executed
        self._q_prev = self.q
        self.q = np.clip(self.q + executed, self.lower, self.upper)
        self.joint_path += float(np.abs(self.q - self._q_prev).sum())
        self.steps += 1
        contacts = self.world.collisions(self.q)
        m = self.measure(self.q)
        self._metrics = m
        self.trace.append(m)
        cfg, task = self.cfg, self.task
        prev = self.trace[-2]
        progress = (prev["dist_tomato"] + prev["dist_branch"]) - (m["dist_tomato"] + m["dist_branch"])
        reward = cfg.w_progress * progress - cfg.w_dist * (m["dist_tomato"] + m["dist_branch"])
        if m["dist_tomato"] > task.success_radius:
            reward -= cfg.w_theta * m["theta"] / math.pi
        if m["dist_branch"] > task.success_radius:
            reward -= cfg.w_line * min(m["d_line"] / 0.05, 1.0)
        for role in ("tomato", "branch"):
            if m[f"zone_{role}"]:
                self._violating[role] = not m[f"ok_{role}"] or self._violating[role]
                if not m[f"ok_{role}"]:
                    reward -= cfg.w_violation
            elif m[f"dist_{role}"] > task.approach_zone:
                self._violating[role] = False  # left the zone: a new approach starts
        terminated = False
        success = False
        if contacts:
            reward = task.collision_reward
            terminated = True
        elif m["dist_tomato"] <= task.success_radius and m["dist_branch"] <= task.success_radius:
            terminated = True
            success = not (self._violating["tomato"] or self._violating["branch"])
            if success:
                reward += cfg.success_bonus
        truncated = (not terminated) and self.steps >= task.max_steps
        return self._observe(), float(reward), terminated, truncated, self._info(success, contacts)

    # ------------------------------------------------------------------ helpers
    def _get_scene(self, seed: int) -> Scene:
        if seed not in self._scenes:
            if len(self._scenes) > 5000:
                self._scenes.clear()
            self._scenes[seed] = self.sampler.sample(seed)
        scene = self._scenes[seed]
        if self.world.scene is not scene:
            self.world.load_scene(scene)
        return scene

    def look(self):
        """The scene's obstacle cloud as the camera sees it with the arms at home (`sim.camera.ray_depth`
        read by `controller.obstacles`, the robot's own code), targets still in it; kept per scene."""
        from controller.obstacles import ObstacleCloud, cloud_from_depth
        from sim.camera import CameraConfig, ray_depth

        seed = self.scene.seed
        if seed not in self._looks:
            if len(self._looks) > 5000:
                self._looks.clear()
            cam, spec = CameraConfig(), self.obs_builder.obstacle_spec
            self.world.set_joints(self.kin.model.home_dual())
            depth = ray_depth(self.world, cam, spec.stride)
            t0 = time.perf_counter()  # what the robot's PERCEIVE spends on it (its camera gives the depth)
            raw = cloud_from_depth(depth, cam.intrinsics, cam.cam_to_robot(), spec)
            cloud = ObstacleCloud.from_look(raw, self.kin, self.kin.model.home_dual(), spec)
            self._looks[seed] = (cloud, time.perf_counter() - t0)
        cloud, self.look_s = self._looks[seed]
        return cloud

    def observed_targets(self) -> dict[str, np.ndarray]:
        """The targets as this episode's perception reports them (m): truth plus the episode's offset."""
        return {k: self.true_targets[k] + self._target_offset[k] for k in ("tomato", "branch")}

    def _observe(self) -> np.ndarray:
        rc = self.cfg.robust
        q = self._q_prev if self._late else self.q
        if rc.joint_noise > 0:
            q = q + self.np_random.normal(0.0, rc.joint_noise, 12)
        seen = {}
        for k in ("tomato", "branch"):
            t = self.true_targets[k] + self._target_offset[k]
            if rc.target_jitter > 0:
                t = t + self.np_random.normal(0.0, rc.target_jitter, 3)
            seen[k] = t
        self._seen_obs = self.obs_builder.build(q, seen["tomato"], seen["branch"], self.tomato_arm)
        return self._seen_obs

    def measure(self, q12: np.ndarray) -> dict:
        """Task metrics at joints q12 against the true targets (m, rad)."""
        task = self.task
        ta, ba = self.tomato_arm, other_arm(self.tomato_arm)
        qa = {"left": q12[:6], "right": q12[6:]}
        t_tcp = self.kin.tcp(ta, qa[ta])
        b_tcp = self.kin.tcp(ba, qa[ba])
        tom, br = self.true_targets["tomato"], self.true_targets["branch"]
        dt = float(np.linalg.norm(tom - t_tcp[:3, 3]))
        db = float(np.linalg.norm(br - b_tcp[:3, 3]))
        theta = float(tomato_angle(t_tcp[:3, 3], t_tcp[:3, 2], tom))
        d_line = float(branch_line_distance(b_tcp[:3, 3], b_tcp[:3, 2], br))
        zone_t = task.success_radius < dt <= task.approach_zone
        zone_b = task.success_radius < db <= task.approach_zone
        return {
            "dist_tomato": dt, "dist_branch": db, "theta": theta, "d_line": d_line,
            "zone_tomato": zone_t, "zone_branch": zone_b,
            "ok_tomato": theta <= task.theta_max, "ok_branch": d_line <= task.d_max,
            "tcp_tomato": t_tcp[:3, 3].copy(), "tcp_branch": b_tcp[:3, 3].copy(),
        }

    def _info(self, success: bool, contacts) -> dict:
        m = self._metrics
        return {
            "is_success": bool(success),
            "collision": bool(contacts),
            "contacts": [f"{c.a}|{c.b}|{c.kind}" for c in contacts],
            "dist_tomato": m["dist_tomato"], "dist_branch": m["dist_branch"],
            "theta": m["theta"], "d_line": m["d_line"],
            "violating": dict(self._violating),
            "scene_seed": self.scene.seed if self.scene else None,
            "tomato_arm": self.tomato_arm,
        }

    # ------------------------------------------------------------------ demonstrations
    def demo_actions(self) -> np.ndarray:
        """Role-ordered actions in [-1, 1] that follow the scene's IK demonstration path."""
        path = self.sampler.plan(self.scene)  # leaves this scene loaded in the world
        if path is None:
            raise RuntimeError(f"scene {self.scene.seed} has no IK demonstration")
        return self.obs_builder.path_to_actions(path, self.tomato_arm).clip(-1, 1)

    def close(self) -> None:
        self.world.close()


def register() -> None:
    """Register the environment ids with gymnasium (idempotent)."""
    for env_id, layout in (("TomatoDualArm-v0", "relative"), ("TomatoDualArmPaper-v0", "paper")):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="sim.env:DualArmHarvestEnv", max_episode_steps=None,
                         kwargs={"config": EnvConfig(layout=layout)})


register()
