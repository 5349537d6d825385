"""3-D localisation from a class mask and depth (ground-truth masks here; the segmenter is separate)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.camera_model import Intrinsics, backproject
from controller.perception import Localizer, NoTarget, Target
from sim.camera import CameraConfig, depth_to_mm16, render


@pytest.fixture(scope="module")
def frames(sampler):
    cfg = CameraConfig()
    out = []
    for seed in (1_000_020, 1_000_021, 1_000_022, 1_000_023):
        scene = sampler.sample(seed)
        out.append((scene, render(sampler.world, cfg)))
    return cfg, out


def test_locates_tomato_and_branch_point(frames):
    cfg, items = frames
    loc = Localizer(cfg.intrinsics, cfg.cam_to_robot())
    for scene, f in items:
        r = loc.locate(depth_to_mm16(f.depth), f.mask)  # through the 16-bit mm path, as on the wire
        assert isinstance(r, Target), getattr(r, "reason", "")
        assert np.linalg.norm(r.tomato_center - scene.tomato_center) < 0.005
        assert abs(r.tomato_radius - scene.tomato_radius) < 0.005
        assert np.linalg.norm(r.branch_point - scene.branch_point) < 0.008
        assert np.degrees(np.arccos(abs(r.branch_axis @ scene.branch_axis))) < 5.0
        assert 0.0 < r.confidence <= 1.0


def test_sphere_fit_beats_the_centroid(frames):
    cfg, items = frames
    scene, f = items[0]
    pts = backproject(f.depth, cfg.intrinsics, f.mask == 1)
    t = cfg.cam_to_robot()
    centroid = (pts @ t[:3, :3].T + t[:3, 3]).mean(axis=0)
    r = Localizer(cfg.intrinsics, t).locate(f.depth, f.mask)
    assert np.linalg.norm(centroid - scene.tomato_center) > 0.02  # the front half pulls it ~2r/3 forward
    assert np.linalg.norm(r.tomato_center - scene.tomato_center) < 0.005


@pytest.mark.parametrize("case", ["empty_mask", "zero_depth", "nan_depth", "wrong_size", "wrong_dtype",
                                  "no_branch", "noise_blob"])
def test_bad_input_is_no_target_with_a_reason(frames, case):
    cfg, items = frames
    _, f = items[0]
    depth, mask = f.depth.copy(), f.mask.copy()
    if case == "empty_mask":
        mask[:] = 0
    elif case == "zero_depth":
        depth[:] = 0
    elif case == "nan_depth":
        depth[:] = np.nan
    elif case == "wrong_size":
        depth, mask = depth[:100], mask[:100]
    elif case == "wrong_dtype":
        depth = depth.astype(np.int8)
    elif case == "no_branch":
        mask[mask == 2] = 0
    elif case == "noise_blob":
        rng = np.random.default_rng(0)
        depth[mask == 1] = rng.uniform(0.3, 1.5, int((mask == 1).sum()))
    r = Localizer(cfg.intrinsics, cfg.cam_to_robot()).locate(depth, mask)
    assert isinstance(r, NoTarget) and r.reason


def test_bad_extrinsic_is_refused():
    with pytest.raises(ValueError):
        Localizer(Intrinsics(), np.eye(3))


def test_the_truss_in_front_of_the_robot_is_chosen_over_a_higher_one_beside_it():
    """Two trusses in view, each fruit hanging from its peduncle: the neighbour's 30 cm to the side
    hangs higher; the fruit chosen is the highest of the truss in front (smallest |y|)."""
    loc = Localizer(Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0), np.eye(4))

    def fruit(x: float, y: float, z: float) -> dict:
        return {"center": np.array([x, y, z]), "radius": 0.03, "inliers": 200, "rms": 0.001}

    front = [fruit(0.55, 0.02, 0.30), fruit(0.56, -0.03, 0.22)]
    side = [fruit(0.52, 0.32, 0.42), fruit(0.53, 0.30, 0.35)]
    peduncles = np.array([f["center"] + (0.0, 0.0, 0.05) for f in front + side])
    chosen = loc._choose(front + side, peduncles, np.zeros(3))
    assert chosen is front[0]
    alone = loc._choose(side, peduncles, np.zeros(3))  # only the side truss in view: its highest fruit
    assert alone is side[0]
