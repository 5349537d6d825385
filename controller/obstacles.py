"""The plant as the policy sees it: an obstacle cloud from one depth image, and per-arm proximity features.

The same code runs on the robot (the depth frame of PERCEIVE) and in simulation (a depth image
ray-cast from the same camera pose, `sim.camera.ray_depth`):

1. `cloud_from_depth`: the depth pixels on a stride, back-projected into the robot frame (m);
2. `ObstacleCloud.from_look`: one point per voxel, without the robot's own links at the pose the
   image was taken in (`self_filter`: capsules of the link chain, padded); then `without_targets`
   takes out the points near the two targets (the tomato arm's tool must reach the fruit, the
   branch arm's the peduncle);
3. `ObstacleCloud.features`: for a fixed set of points along each arm (`arm_points`), the
   direction to the nearest obstacle point times its *proximity* s = 1 − min(d, reach) / reach, and
   s itself: 4 values a point, all zero where nothing lies within `reach`.

Everything is in SI units (m) in the robot frame. Light: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.camera_model import Intrinsics, backproject
from controller.kinematics import DualArmKinematics

#: points per arm where the features are taken (see `arm_points`)
ARM_POINTS = ("upper_arm", "elbow", "forearm", "wrist1", "wrist2", "flange", "tool", "tcp")
FEATURES_PER_POINT = 4


@dataclass(frozen=True)
class ObstacleSpec:
    """How the cloud is made and read (m, px)."""

    stride: int = 4  # px, every stride-th pixel of the depth image in both directions
    max_depth: float = 2.5  # m, farther returns are dropped
    workspace: float = 1.3  # m, points farther than this from the robot frame's origin are dropped
    voxel: float = 0.015  # m, edge of the voxel grid that keeps one point per cell
    self_margin: float = 0.03  # m, added to each link's capsule radius before its points are dropped
    tomato_clear: float = 0.06  # m, points this close to the tomato target are not obstacles
    branch_clear: float = 0.035  # m, points this close to the branch grasp point are not obstacles
    reach: float = 0.20  # m, distance at which a point's proximity falls to zero

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"stride must be at least 1 px, got {self.stride}")
        for name in ("max_depth", "workspace", "voxel", "reach"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("self_margin", "tomato_clear", "branch_clear"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")


DEFAULT_OBSTACLES = ObstacleSpec()


def cloud_from_depth(depth_m: np.ndarray, intr: Intrinsics, cam_to_robot: np.ndarray,
                     spec: ObstacleSpec = DEFAULT_OBSTACLES) -> np.ndarray:
    """Robot-frame points (N, 3) of every `spec.stride`-th valid depth pixel nearer than `max_depth`,
    within `workspace` of the robot frame's origin."""
    depth_m = np.asarray(depth_m, dtype=float)
    if depth_m.shape != (intr.height, intr.width):
        raise ValueError(f"depth image is {depth_m.shape}, the intrinsics say {(intr.height, intr.width)}")
    cam_to_robot = np.asarray(cam_to_robot, dtype=float)
    if cam_to_robot.shape != (4, 4) or not np.all(np.isfinite(cam_to_robot)):
        raise ValueError("cam_to_robot must be a finite 4x4 transform")
    mask = np.zeros(depth_m.shape, bool)
    mask[::spec.stride, ::spec.stride] = True
    d = np.where(np.isfinite(depth_m) & (depth_m <= spec.max_depth), depth_m, 0.0)
    pts = backproject(d, intr, mask) @ cam_to_robot[:3, :3].T + cam_to_robot[:3, 3]
    return pts[np.linalg.norm(pts, axis=1) <= spec.workspace]


def voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel` (m): the first one met."""
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (N, 3) from the segment a-b."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def link_capsules(kin: DualArmKinematics, q12: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The robot's link chain at `q12` as capsules (start, end, radius), robot frame (m)."""
    q12 = np.asarray(q12, float)
    arm = kin.model.arm
    out = []
    for k, side in enumerate(("left", "right")):
        frames = kin.link_frames(side, q12[6 * k: 6 * k + 6])
        base = kin.model.base_transform(side)[:3, 3]
        chain = [base] + [frames[i, :3, 3] for i in range(6)]
        flange = frames[5]
        chain.append(flange[:3, 3] + kin.model.tool.length * flange[:3, 2])
        radii = list(arm.link_radius) + [kin.model.tool.radius]
        for i in range(len(chain) - 1):
            out.append((chain[i], chain[i + 1], radii[min(i, len(radii) - 1)]))
    return out


def self_filter(points: np.ndarray, kin: DualArmKinematics, q12: np.ndarray, margin: float) -> np.ndarray:
    """`points` without those on the robot's own links at `q12` (inside a capsule padded by `margin`)."""
    keep = np.ones(len(points), bool)
    for a, b, r in link_capsules(kin, q12):
        keep &= _segment_distance(points, a, b) > r + margin
    return points[keep]


def arm_points(kin: DualArmKinematics, arm: str, frames: np.ndarray) -> np.ndarray:
    """The `ARM_POINTS` of one arm (8, 3), robot frame, from its link frames (6, 4, 4)."""
    f = frames[:, :3, 3]
    flange = frames[5]
    tool = kin.model.tool.length
    z = flange[:3, 2]
    return np.stack([0.5 * (f[1] + f[2]), f[2], 0.5 * (f[2] + f[3]), f[3], f[4], f[5],
                     f[5] + 0.5 * tool * z, f[5] + tool * z])


class ObstacleCloud:
    """The obstacles of one look (N, 3 points, robot frame, m) and the proximity features they give."""

    def __init__(self, points: np.ndarray, spec: ObstacleSpec = DEFAULT_OBSTACLES) -> None:
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(points)):
            raise ValueError("obstacle points must be finite")
        self.points = points
        self.spec = spec

    @classmethod
    def from_look(cls, points: np.ndarray, kin: DualArmKinematics, q12: np.ndarray,
                  spec: ObstacleSpec = DEFAULT_OBSTACLES) -> "ObstacleCloud":
        """From a raw cloud (`cloud_from_depth`) taken with the arms at `q12`: one point per voxel,
        the robot's own links out. The targets are still in it (`without_targets`)."""
        pts = voxel_down(np.asarray(points, float).reshape(-1, 3), spec.voxel)
        return cls(self_filter(pts, kin, q12, spec.self_margin), spec)

    def without_targets(self, tomato: np.ndarray, branch: np.ndarray) -> "ObstacleCloud":
        """The cloud less the points within `tomato_clear` of the tomato and `branch_clear` of the branch point."""
        tomato, branch = np.asarray(tomato, float), np.asarray(branch, float)
        p = self.points
        keep = (np.linalg.norm(p - tomato, axis=1) > self.spec.tomato_clear) & \
               (np.linalg.norm(p - branch, axis=1) > self.spec.branch_clear)
        return ObstacleCloud(p[keep], self.spec)

    def __len__(self) -> int:
        return len(self.points)

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each query point (M, 3): the vector to its nearest obstacle point (M, 3) and its length (M,), m.
        An empty cloud gives zero vectors at infinite distance."""
        query = np.asarray(query, float).reshape(-1, 3)
        if len(self.points) == 0:
            return np.zeros_like(query), np.full(len(query), np.inf)
        diff = self.points[None, :, :] - query[:, None, :]
        d2 = np.einsum("mnk,mnk->mn", diff, diff)
        j = np.argmin(d2, axis=1)
        vec = diff[np.arange(len(query)), j]
        return vec, np.sqrt(d2[np.arange(len(query)), j])

    def features(self, query: np.ndarray) -> np.ndarray:
        """Per query point: unit vector to the nearest obstacle × proximity, and the proximity (M·4,)."""
        vec, dist = self.nearest(query)
        s = 1.0 - np.minimum(dist, self.spec.reach) / self.spec.reach
        unit = vec / np.maximum(dist, 1e-9)[:, None]
        return np.concatenate([unit * s[:, None], s[:, None]], axis=1).ravel()
