"""3-D localisation from a class mask and depth (ground-truth masks here; the segmenter is separate)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.camera_model import Intrinsics, backproject
from controller.perception import Localizer, NoTarget, PerceptionConfig, Target, refit_grasp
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


def _rachis(y: float, z0: float, z1: float, x: float = 0.55) -> np.ndarray:
    """Peduncle points (m) down a vertical rachis at (x, y), 2 mm apart."""
    z = np.arange(z0, z1, 0.002)
    return np.stack([np.full_like(z, x), np.full_like(z, y), z], axis=1)


def _fit(y: float, z: float, stage: str | None = None, x: float = 0.55) -> dict:
    """A fitted fruit (radius 3 cm) centred at (x, y, z), m."""
    f = {"center": np.array([x, y, z]), "radius": 0.03, "inliers": 200, "rms": 0.001}
    if stage:
        f["ripeness"] = stage
    return f


def test_the_truss_in_front_of_the_robot_is_chosen_over_a_higher_one_beside_it():
    """Two trusses in view, each fruit hanging from its peduncle: the neighbour's 30 cm to the side
    hangs higher; the fruit chosen is the highest of the truss in front (smallest |y|)."""
    loc = Localizer(Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0), np.eye(4))
    front = [_fit(0.035, 0.30), _fit(-0.035, 0.22)]
    side = [_fit(0.335, 0.42), _fit(0.265, 0.35)]
    peduncles = np.vstack([_rachis(0.0, 0.20, 0.36), _rachis(0.30, 0.33, 0.48)])
    chosen = loc._choose(front + side, front + side, peduncles, np.zeros(3))
    assert chosen is front[0]
    alone = loc._choose(side, side, peduncles, np.zeros(3))  # only the side truss in view: its highest fruit
    assert alone is side[0]


def test_the_truss_in_front_is_found_from_every_fruit_not_only_the_ripe_ones():
    """The truss in front has one ripe fruit, low and 16 cm out to the side; its green fruits
    hang nearer the robot's midplane. A neighbour's ripe fruit hangs higher, nearer the midplane
    than the front truss's ripe one: the ripe fruit of the truss in front is chosen, and with no
    ripe fruit on it, none is."""
    loc = Localizer(Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0), np.eye(4))
    green, ripe = _fit(-0.075, 0.34, "green"), _fit(-0.145, 0.28, "ripe")
    green2 = _fit(-0.075, 0.22, "green")
    neighbour = _fit(0.175, 0.42, "ripe")
    fits = [green, ripe, green2, neighbour]
    peduncles = np.vstack([_rachis(-0.11, 0.20, 0.42), _rachis(0.21, 0.40, 0.50)])
    assert loc._choose(fits, [ripe, neighbour], peduncles, np.zeros(3)) is ripe
    _, truss = loc._front_truss(fits, peduncles)
    assert {id(f) for f in truss} == {id(green), id(ripe), id(green2)}
    assert loc._choose([green, green2, neighbour], [neighbour], peduncles, np.zeros(3)) is None


def test_the_peduncle_of_a_truss_leaves_out_the_neighbours_beside_it():
    """Two trusses 0.3 m apart, each rachis seen in two pieces (a fruit hides the middle): the
    chosen fruit's peduncle is both pieces of its own rachis, joined through the fruit that hangs
    from both, and none of the neighbour's; its fruits are its own three."""
    loc = Localizer(Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0), np.eye(4))
    own = np.vstack([_rachis(0.0, 0.40, 0.50), _rachis(0.0, 0.26, 0.33)])  # a 7 cm gap at 0.33-0.40
    other = np.vstack([_rachis(0.30, 0.40, 0.50), _rachis(0.30, 0.26, 0.33)])
    top, middle, lower = _fit(0.035, 0.45), _fit(0.035, 0.365), _fit(0.035, 0.28)
    beside = [_fit(0.335, 0.45), _fit(0.335, 0.365)]
    ped, truss = loc.truss_peduncle(np.vstack([own, other]), top, [top, middle, lower, *beside])
    assert len(ped) > 0
    assert np.abs(ped[:, 1]).max() < 0.01  # none of the neighbour's rachis
    assert ped[:, 2].min() < 0.28 and ped[:, 2].max() > 0.48  # both pieces of its own
    assert sorted(map(id, truss)) == sorted(map(id, (top, middle, lower)))


def _rod(start: np.ndarray, direction: np.ndarray, length: float, radius: float = 0.006) -> np.ndarray:
    """Surface points (m) of a rod: the half facing a camera at -x, 3 mm apart along it."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    u = np.cross(d, [0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.cross(d, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    pts = []
    for t in np.arange(0.0, length, 0.003):
        for a in np.linspace(-1.2, 1.2, 7):
            n = np.cos(a) * u + np.sin(a) * w
            n = n if n[0] <= 0 else -n  # the side towards the camera
            pts.append(start + t * d + radius * n)
    return np.array(pts)


def test_the_grasp_point_is_refitted_on_the_grasp_segment_not_the_rachis_below():
    """The first line, fitted on the rachis below the first fruit, leans 12° off the grasp
    segment, and 12 cm up its far end misses the segment by 3 cm: the refit on the points around
    it puts the grasp point on the segment's axis; a stem crossing there at 45° is not taken."""
    cfg = PerceptionConfig()
    up = np.array([0.35, 0.0, 0.94])
    up /= np.linalg.norm(up)
    knuckle = np.array([0.55, 0.0, 0.30])
    segment = _rod(knuckle, up, 0.16)
    fruit = {"center": knuckle + np.array([0.0, 0.05, -0.03]), "radius": 0.03}
    tilt = np.array([0.14, 0.0, 0.99])
    tilt /= np.linalg.norm(tilt)  # 12° off the segment
    first = knuckle + 0.15 * tilt
    cam, rng = np.array([0.0, 0.0, 0.5]), np.random.default_rng(0)

    def off_axis(p: np.ndarray) -> float:
        v = p - knuckle
        return float(np.linalg.norm(v - (v @ up) * up))

    assert off_axis(first) > 0.025
    grasp, axis = refit_grasp(first, tilt, segment, fruit, cam, cfg, rng)
    assert off_axis(grasp) < 0.008  # the segment's surface is 6 mm from its axis
    assert float(axis @ up) > np.cos(np.radians(7.0))  # was 12° off
    stem = _rod(first - 0.08 * np.array([0.0, 0.7071, 0.7071]), [0.0, 0.7071, 0.7071], 0.16)
    same, axis2 = refit_grasp(first, tilt, stem, fruit, cam, cfg, rng)
    assert np.allclose(same, first) and np.allclose(axis2, tilt)
