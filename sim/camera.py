"""Virtual RGB-D camera over the PyBullet world, and writing one labelled frame to disk."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from controller.camera_model import Intrinsics, look_at
from controller.classes import CLASS_BRANCH, CLASS_TOMATO
from sim.world import HarvestWorld

DEFAULT_EYE = (0.15, 0.0, 0.95)  # m, robot frame: on the robot's mast between the arms
DEFAULT_TARGET = (0.60, 0.0, 0.26)


@dataclass
class CameraConfig:
    """Intrinsics, pose (eye and look-at target in the robot frame, m) and clip planes (m)."""

    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    eye: tuple[float, float, float] = DEFAULT_EYE
    target: tuple[float, float, float] = DEFAULT_TARGET
    near: float = 0.05
    far: float = 3.0

    def cam_to_robot(self) -> np.ndarray:
        return look_at(np.array(self.eye), np.array(self.target))


@dataclass
class Frame:
    """One rendered frame: colour (h, w, 3) RGB uint8, depth (h, w) metres (0 = no return), mask."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    intrinsics: Intrinsics
    cam_to_robot: np.ndarray
    instances: np.ndarray | None = None  # (h, w) uint8: 0 background, one id per fruit and the peduncle
    instance_names: dict[int, str] = field(default_factory=dict)  # id → the world's part name


def gl_matrices(cfg: CameraConfig) -> tuple[list[float], list[float]]:
    """PyBullet (OpenGL, column-major) view and projection matrices of the camera."""
    i, n, f = cfg.intrinsics, cfg.near, cfg.far
    world_to_cv = np.linalg.inv(cfg.cam_to_robot())
    view = np.diag([1.0, -1.0, -1.0, 1.0]) @ world_to_cv
    w, h = i.width, i.height
    proj = np.array([
        [2 * i.fx / w, 0.0, 1 - 2 * i.cx / w, 0.0],
        [0.0, 2 * i.fy / h, 2 * i.cy / h - 1, 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0],
    ])
    return view.T.flatten().tolist(), proj.T.flatten().tolist()


def render(world: HarvestWorld, cfg: CameraConfig, **kw) -> Frame:
    """Render the world through the camera; depth is linearised to metres along the optical axis."""
    view, proj = gl_matrices(cfg)
    i = cfg.intrinsics
    rgb, zbuf, mask = world.render(view, proj, i.width, i.height, **kw)
    n, f = cfg.near, cfg.far
    depth = f * n / (f - (f - n) * zbuf)
    depth[zbuf >= 1.0 - 1e-7] = 0.0  # nothing hit: no return
    ids, names = world.instances()
    return Frame(rgb=rgb, depth=depth, mask=mask, intrinsics=i, cam_to_robot=cfg.cam_to_robot(),
                 instances=ids, instance_names=names)


def ray_depth(world: HarvestWorld, cfg: CameraConfig, stride: int) -> np.ndarray:
    """A depth image (m along the optical axis, 0 = no return) of the world's collision shapes,
    ray-cast at every `stride`-th pixel (the others are 0): what `controller.obstacles` reads."""
    i = cfg.intrinsics
    vs, us = np.mgrid[0:i.height:stride, 0:i.width:stride]
    rays = np.stack([(us.ravel() - i.cx) / i.fx, (vs.ravel() - i.cy) / i.fy, np.ones(us.size)], axis=1)
    t = cfg.cam_to_robot()
    starts = rays * cfg.near @ t[:3, :3].T + t[:3, 3]
    ends = rays * cfg.far @ t[:3, :3].T + t[:3, 3]
    frac = world.ray_cast(starts, ends)
    z = cfg.near + frac * (cfg.far - cfg.near)
    depth = np.zeros((i.height, i.width))
    depth[vs.ravel(), us.ravel()] = np.where(frac < 1.0, z, 0.0)
    return depth


def depth_to_mm16(depth_m: np.ndarray) -> np.ndarray:
    """Metres → 16-bit millimetres (0 = no return; beyond 65.535 m saturates)."""
    d = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)


def write_frame(frame: Frame, out: Path, stem: str = "", extra: dict | None = None) -> dict:
    """Write color/depth/mask PNGs and a JSON sidecar into `out`; return the sidecar dict."""
    out.mkdir(parents=True, exist_ok=True)
    prefix = f"{stem}_" if stem else ""
    names = {"color": f"{prefix}color.png", "depth": f"{prefix}depth.png", "mask": f"{prefix}mask.png"}
    cv2.imwrite(str(out / names["color"]), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / names["depth"]), depth_to_mm16(frame.depth))
    cv2.imwrite(str(out / names["mask"]), frame.mask)
    if frame.instances is not None and len(frame.instance_names) > 2:  # a truss: its fruits one by one
        names["instances"] = f"{prefix}instances.png"
        cv2.imwrite(str(out / names["instances"]), frame.instances)
    meta = {
        "files": names,
        "depth_unit": "mm",
        "classes": {"0": "background", str(CLASS_TOMATO): "tomato", str(CLASS_BRANCH): "branch"},
        "intrinsics": frame.intrinsics.as_dict(),
        "cam_to_robot": frame.cam_to_robot.tolist(),
        "pixels": {"tomato": int((frame.mask == CLASS_TOMATO).sum()), "branch": int((frame.mask == CLASS_BRANCH).sum())},
    }
    if "instances" in names:
        meta["instances"] = {str(k): {"part": v, "pixels": int((frame.instances == k).sum())}
                             for k, v in frame.instance_names.items()}
    if extra:
        meta.update(extra)
    (out / f"{prefix}scene.json").write_text(json.dumps(meta, indent=2))
    return meta
