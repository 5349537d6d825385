"""The JAKA Zu 5 dual-arm robot model: joint frames, limits, mounting and tool (SI units).

This module is the single source of every robot number in the project. The PyBullet world,
the emulator, the environment and the controller all read these values from here.

Sources: ../shared/reference/jaka.md §3.1 (URDF joint frames), §3.4 (limits), and
method.md (dual mounting, tool and TCP).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

JOINTS_PER_ARM = 6
ARM_NAMES: tuple[str, str] = ("left", "right")


@dataclass(frozen=True)
class JointFrame:
    """One revolute joint: its origin relative to the previous link frame (m, rad).

    The joint rotates about its own local +z axis, as in the official URDF.
    """

    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower: float  # rad
    upper: float  # rad


@dataclass(frozen=True)
class ArmModel:
    """Kinematic description of one JAKA Zu 5 arm (m, rad, s)."""

    name: str = "jaka_zu5"
    joints: tuple[JointFrame, ...] = (
        JointFrame((0.0, 0.0, 0.12015), (0.0, 0.0, 0.0), -2 * math.pi, 2 * math.pi),
        JointFrame((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), math.radians(-85), math.radians(265)),
        JointFrame((0.43, 0.0, 0.0), (0.0, 0.0, 0.0), math.radians(-175), math.radians(175)),
        JointFrame((0.3685, -1.185e-5, -0.114), (0.0, 0.0, 0.0), math.radians(-85), math.radians(265)),
        JointFrame((0.0, -0.1135, 0.0), (math.pi / 2, 0.0, 0.0), -2 * math.pi, 2 * math.pi),
        JointFrame((0.0, 0.107, 0.0), (-math.pi / 2, 0.0, 0.0), -2 * math.pi, 2 * math.pi),
    )
    max_joint_speed: float = math.pi  # rad/s (180 deg/s on every joint)
    max_joint_accel: float = 4 * math.pi  # rad/s^2 (720 deg/s^2)
    servo_period: float = 0.008  # s, the controller's servo cycle
    #: Collision capsule radius per link (m), link index 0 = base column .. 6 = flange.
    link_radius: tuple[float, ...] = (0.075, 0.065, 0.060, 0.050, 0.045, 0.045, 0.040)

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])


@dataclass(frozen=True)
class ToolModel:
    """The gripper tool on each flange: the TCP sits at its tip on the flange's +z axis."""

    length: float = 0.15  # m, flange to TCP
    radius: float = 0.03  # m, collision radius of the tool body
    #: Only the last `grasp_length` of the tool (at the tip) may touch the arm's own target.
    grasp_length: float = 0.06  # m


@dataclass(frozen=True)
class Mount:
    """Where one arm's base sits in the robot frame (x forward to the plant, z up)."""

    arm: str
    xyz: tuple[float, float, float]
    yaw: float  # rad about the robot z axis


@dataclass(frozen=True)
class DualArmModel:
    """Two JAKA Zu 5 arms on one base plate, bases 0.6 m apart on y, both facing +x."""

    arm: ArmModel = field(default_factory=ArmModel)
    tool: ToolModel = field(default_factory=ToolModel)
    mounts: tuple[Mount, Mount] = (
        Mount("left", (0.0, 0.30, 0.0), 0.0),
        Mount("right", (0.0, -0.30, 0.0), 0.0),
    )
    #: Base plate box (half extents, m) centred below the arm bases; its top is at z = 0.
    plate_half_extents: tuple[float, float, float] = (0.25, 0.55, 0.02)
    #: The ground lies this far below the arm bases (the robot stands on a cart), m.
    ground_z: float = -0.70
    #: The configuration each arm returns to (rad): elbow up, tool pointing +x with the TCP
    #: 0.38 m ahead of and 0.30 m above its base (found once by the IK, rounded to 0.1 deg).
    home: tuple[float, ...] = tuple(math.radians(v) for v in (-67.9, 138.5, -137.2, -1.3, -157.9, 1.6))

    def mount(self, arm: str) -> Mount:
        for m in self.mounts:
            if m.arm == arm:
                return m
        raise ValueError(f"unknown arm {arm!r}; expected one of {ARM_NAMES}")

    def base_transform(self, arm: str) -> np.ndarray:
        """4x4 transform from the arm's base frame to the robot frame."""
        m = self.mount(arm)
        c, s = math.cos(m.yaw), math.sin(m.yaw)
        t = np.eye(4)
        t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        t[:3, 3] = m.xyz
        return t

    def home_dual(self) -> np.ndarray:
        """Both arms' home configuration in the model's joint order (left 0-5, right 6-11), rad."""
        h = np.asarray(self.home)
        return np.concatenate([h, h])

    def joint_names(self) -> list[str]:
        """The model's joint order: left_j1..left_j6, right_j1..right_j6."""
        return [f"{a}_j{i + 1}" for a in ARM_NAMES for i in range(JOINTS_PER_ARM)]

    def fingerprint(self) -> str:
        """SHA-256 over every number of the model; a policy trained on another model differs."""
        blob = json.dumps(asdict(self), sort_keys=True, default=float).encode()
        return hashlib.sha256(blob).hexdigest()


DEFAULT_MODEL = DualArmModel()
