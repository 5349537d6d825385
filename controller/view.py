"""Whether an arm stands between the camera and part of the plant.

The truss harvest takes its next look while the tomato arm is still on its way to the bin
(`controller.lookahead`), but only once that arm no longer hides the truss: no link of the arm,
padded, covers a point of the truss (a fruit, the hold, its peduncle), padded by a fruit's
radius, in the image while lying nearer the camera than the truss's far side. Robot frame, m;
pixels of the camera's image.
"""

from __future__ import annotations

import numpy as np

from controller.camera_model import Intrinsics, project
from controller.kinematics import DualArmKinematics
from controller.obstacles import link_capsules

SAMPLE_STEP = 0.02  # m between the points sampled along each link's axis
ARM_MARGIN = 0.01  # m added to each link's radius (the tool's, 4 cm, covers a fruit held in the jaws)
REGION_MARGIN = 0.04  # m around the region's points (a fruit's radius)


def _samples(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(2, int(np.ceil(float(np.linalg.norm(b - a)) / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + t * (b - a)


def arm_hides(kin: DualArmKinematics, q12: np.ndarray, arm: str, region: np.ndarray, intr: Intrinsics,
              cam_to_robot: np.ndarray, arm_margin: float = ARM_MARGIN,
              region_margin: float = REGION_MARGIN) -> bool:
    """True when `arm`'s links at `q12` (rad; capsules padded by `arm_margin`, m) cover, nearer the
    camera than the region's far side, part of the image disc of any of the `region` points (N, 3,
    robot frame, m; each padded by `region_margin`, as its square in the image). The arm may pass
    between the truss's fruits in the picture without hiding one. A region wholly behind the
    camera is hidden."""
    region = np.asarray(region, float).reshape(-1, 3)
    if not len(region):
        raise ValueError("an empty region")
    uv, z = project(region, intr, cam_to_robot)
    ahead = z > 1e-3
    if not ahead.any():
        return True
    uv, z = uv[ahead], z[ahead]
    pad = region_margin * intr.fx / z
    lo, hi = uv - pad[:, None], uv + pad[:, None]  # each point's square (N, 2)
    far = float(z.max()) + region_margin
    k = 0 if arm == "left" else 1
    capsules = link_capsules(kin, q12)
    per_arm = len(capsules) // 2
    for a, b, r in capsules[k * per_arm:(k + 1) * per_arm]:
        pts = _samples(a, b, SAMPLE_STEP)
        puv, pz = project(pts, intr, cam_to_robot)
        near = (pz > 1e-3) & (pz < far)
        if not near.any():
            continue
        puv, pz = puv[near], pz[near]
        rad = ((r + arm_margin) * intr.fx / pz)[:, None]
        # every sample against every point's square: (samples, points)
        hit = (puv[:, None, 0] + rad >= lo[None, :, 0]) & (puv[:, None, 0] - rad <= hi[None, :, 0]) & \
              (puv[:, None, 1] + rad >= lo[None, :, 1]) & (puv[:, None, 1] - rad <= hi[None, :, 1])
        if hit.any():
            return True
    return False
