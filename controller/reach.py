"""How an arm is pointed at a target: the approach vector and the fixed IK seeds.

Shared by the scene samplers (the scene's approach lines and IK goals) and the controller's
pre-grasp (`controller.pregrasp`); the scene cache's key covers this file, so a change here never
serves scenes drawn with the old one.
"""

from __future__ import annotations

import math

import numpy as np

from controller.robot_model import DualArmModel


def approach_vector(model: DualArmModel, arm: str, target: np.ndarray, pitch: float,
                    branch_axis: np.ndarray | None = None) -> np.ndarray:
    """Unit approach (tool z) for `arm` to `target` (m, robot frame): horizontal from the arm's base
    towards the target, tilted down by `pitch` (rad); made perpendicular to `branch_axis` if given."""
    d = np.asarray(target, float) - np.array(model.mount(arm).xyz)
    d[2] = 0.0
    d /= np.linalg.norm(d)
    a = d * math.cos(pitch) + np.array([0.0, 0.0, -math.sin(pitch)])
    if branch_axis is not None:
        a = a - np.dot(a, branch_axis) * branch_axis
    return a / np.linalg.norm(a)


def ik_seeds(q_home: np.ndarray, arm: str, n: int = 15) -> np.ndarray:
    """Home and `n` fixed perturbations of it (rad): the same seeds in every process."""
    r = np.random.default_rng(0 if arm == "left" else 1)
    return np.vstack([q_home, q_home + r.normal(0.0, 0.6, (n, 6))])
