"""Collision geometry of the arm links, derived from the robot model (m).

Each link is approximated by capsules between consecutive joint origins, expressed in the
link's own frame. The PyBullet world and the analytic checks both read them from here.
Radii come from `ArmModel.link_radius`; they are a little larger than the real castings
(the Zu 5's tubes are about 0.1 m across), so the collision model is conservative by a few cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.robot_model import DualArmModel


@dataclass(frozen=True)
class Capsule:
    """A capsule from `a` to `b` (m, in the owning link's frame) with `radius` (m)."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float


def link_capsules(model: DualArmModel) -> list[list[Capsule]]:
    """Capsules per link: index 0 = base column, 1..6 = links after joints 1..6, 7 = tool.

    Link i's frame is the frame after joint i's rotation; the next joint's origin in it is
    `joints[i].xyz`, so the link body runs from (0,0,0) to there.
    """
    arm, tool = model.arm, model.tool
    r = arm.link_radius
    j = [jf.xyz for jf in arm.joints]
    caps: list[list[Capsule]] = []
    # base column: from the plate up to the shoulder joint, around the base z axis
    caps.append([Capsule((0.0, 0.0, 0.03), (0.0, 0.0, j[0][2] - 0.02), r[0])])
    # link 1 (shoulder): a short housing around the joint-2 axis (link-1 frame z is joint-1 axis)
    caps.append([Capsule((0.0, 0.0, -0.02), (0.0, 0.0, 0.04), r[1])])
    # link 2 (upper arm): along its x axis to joint 3
    caps.append([Capsule((0.0, 0.0, 0.0), j[2], r[2])])
    # link 3 (forearm): along x, then the elbow offset down z to joint 4
    elbow = (j[3][0], j[3][1], 0.0)
    caps.append([Capsule((0.0, 0.0, 0.0), elbow, r[3]), Capsule(elbow, j[3], r[3])])
    # link 4 and 5 (wrist): towards the next joint
    caps.append([Capsule((0.0, 0.0, 0.0), j[4], r[4])])
    caps.append([Capsule((0.0, 0.0, 0.0), j[5], r[5])])
    # link 6 (flange): a short disc on +z
    caps.append([Capsule((0.0, 0.0, -0.01), (0.0, 0.0, 0.02), r[6])])
    # tool: along the flange z axis; its tip is the TCP
    caps.append([Capsule((0.0, 0.0, 0.02), (0.0, 0.0, tool.length - tool.radius), tool.radius)])
    return caps


def segment_axis_rpy(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    """Midpoint, length and fixed-axis RPY that turn a local +z capsule onto segment a→b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    mid = 0.5 * (a + b)
    if length < 1e-9:
        return mid, 0.0, (0.0, 0.0, 0.0)
    z = d / length
    pitch = float(np.arctan2(np.hypot(z[0], z[1]), z[2]))
    yaw = float(np.arctan2(z[1], z[0]))
    # Rz(yaw) Ry(pitch) maps +z onto z; as fixed-axis RPY that is (0, pitch, yaw).
    return mid, length, (0.0, pitch, yaw)
