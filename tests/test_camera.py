"""Virtual RGB-D camera: geometry of the rendered depth and mask, files on disk."""

from __future__ import annotations

import json

import cv2
import numpy as np

from controller.camera_model import Intrinsics, backproject, look_at, project
from sim.camera import CameraConfig, render, write_frame


def test_look_at_axes():
    t = look_at(np.zeros(3), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(t[:3, 2], [1, 0, 0])  # optical axis forward
    np.testing.assert_allclose(t[:3, 0], [0, -1, 0])  # image x to the robot's right
    np.testing.assert_allclose(t[:3, 1], [0, 0, -1])  # image y down


def test_rendered_depth_lies_on_the_tomato(sampler):
    scene = sampler.sample(5)
    cfg = CameraConfig()
    frame = render(sampler.world, cfg)
    uv, z = project(np.array([scene.tomato_center]), cfg.intrinsics, cfg.cam_to_robot())
    u, v = np.round(uv[0]).astype(int)
    assert frame.mask[v, u] == 1
    pts = backproject(frame.depth, cfg.intrinsics, frame.mask == 1)
    t = cfg.cam_to_robot()
    pr = pts @ t[:3, :3].T + t[:3, 3]
    err = np.abs(np.linalg.norm(pr - np.array(scene.tomato_center), axis=1) - scene.tomato_radius)
    assert np.median(err) < 0.003  # tessellated sphere
    assert (frame.mask == 2).sum() > 100


def test_frame_files(tmp_path, sampler):
    sampler.sample(6)
    frame = render(sampler.world, CameraConfig(intrinsics=Intrinsics(320, 240, 307.5, 307.5, 160, 120)))
    meta = write_frame(frame, tmp_path, extra={"seed": 6})
    depth = cv2.imread(str(tmp_path / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (240, 320)
    valid = frame.depth > 0
    assert np.abs(depth[valid] / 1000.0 - frame.depth[valid]).max() <= 0.0006
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 1, 2}
    side = json.loads((tmp_path / "scene.json").read_text())
    assert side["intrinsics"]["fx"] == 307.5 and len(side["cam_to_robot"]) == 4
    assert meta["pixels"]["tomato"] == int((mask == 1).sum())
