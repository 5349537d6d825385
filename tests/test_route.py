"""The goal hint's way around the plant: capsule clearance, the route search and how the hint follows it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.geometry import link_capsules
from controller.kinematics import DualArmKinematics
from controller.observation import ObservationBuilder
from controller.pregrasp import GoalHint, solve_pregrasp
from controller.robot_model import DEFAULT_MODEL
from controller.route import DEFAULT_ROUTE, ArmSweep, RouteSpec, joint_line, plan_route
from controller.task import DEFAULT_TASK

KIN = DualArmKinematics()
HOME = DEFAULT_MODEL.home_dual()
TARGET = np.array([0.60, 0.10, 0.40])  # m, in front of the left arm


def brute_clearance(q6: np.ndarray, points: np.ndarray) -> float:
    """The same gap as `ArmSweep.clearance`, one capsule and one point at a time (links 2..tool)."""
    frames = KIN.link_frames("left", q6)
    best = math.inf
    for link, caps in enumerate(link_capsules(DEFAULT_MODEL)):
        if link < 2:
            continue
        f = frames[min(link, 6) - 1]
        for c in caps:
            a = f[:3, :3] @ np.array(c.a) + f[:3, 3]
            b = f[:3, :3] @ np.array(c.b) + f[:3, 3]
            for p in points:
                t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
                best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))) - c.radius)
    return best


def test_the_sweep_measures_the_gap_between_the_links_and_the_points():
    rng = np.random.default_rng(3)
    q = HOME[:6] + rng.normal(0.0, 0.3, 6)
    tcp = KIN.tcp("left", q)[:3, 3]
    points = tcp + rng.normal(0.0, 0.12, (40, 3))
    sweep = ArmSweep(KIN, "left")
    fixed = sweep.fixed_gap(q[None])
    assert sweep.clearance(q[None], points) == pytest.approx(min(fixed, brute_clearance(q, points)), abs=1e-9)
    assert sweep.clearance(q[None], np.zeros((0, 3))) == fixed  # no points: the plate and floor still count
    assert sweep.clearance(q[None], np.array([[5.0, 5.0, 5.0]])) == fixed  # nothing near: not measured
    assert sweep.clearance(q[None], tcp[None] - 0.05 * KIN.tcp("left", q)[:3, 2]) < 0  # inside the tool


def test_the_sweep_keeps_off_the_plate_the_camera_never_shows():
    """The base plate is in no look's cloud (it is the robot's own); the route knows it from the
    robot model: about 6 cm below the links at home, and an arm folded down onto it is blocked."""
    sweep = ArmSweep(KIN, "right")
    assert 0.03 < sweep.fixed_gap(HOME[6:][None]) < 0.10
    down = HOME[6:].copy()
    down[1] = 0.0  # the shoulder folded flat: the upper arm lies on the plate
    assert sweep.fixed_gap(down[None]) < 0.0
    assert sweep.clearance(down[None], np.zeros((0, 3))) < 0.0


def test_a_joint_line_never_steps_more_than_its_resolution():
    a, b = np.zeros(6), np.array([0.5, -0.2, 0.0, 0.1, 0.0, 0.3])
    line = joint_line(a, b, math.radians(3))
    assert np.allclose(line[0], a) and np.allclose(line[-1], b)
    assert np.abs(np.diff(line, axis=0)).max() <= math.radians(3) + 1e-12


def blob_on_the_direct_line(pre) -> np.ndarray:
    """Points around the tool a third of the way along the joint line from home to the pre-grasp
    (clear of the straight way in)."""
    on_line = 0.65 * HOME[:6] + 0.35 * pre.q
    tcp = KIN.tcp("left", on_line)[:3, 3]
    rng = np.random.default_rng(0)
    return tcp + rng.uniform(-0.03, 0.03, (60, 3))


def test_a_clear_way_is_the_direct_line_and_a_blocked_one_goes_around():
    pre = solve_pregrasp(KIN, "left", TARGET)
    free = plan_route(KIN, "left", HOME[:6], TARGET, pre.q, pre.approach, np.zeros((0, 3)))
    assert free.kind == "direct" and len(free.waypoints) == 1 and np.allclose(free.waypoints[0], pre.q)
    blob = blob_on_the_direct_line(pre)
    sweep = ArmSweep(KIN, "left")
    assert sweep.clearance(joint_line(HOME[:6], pre.q, DEFAULT_ROUTE.resolution), blob) < 0
    route = plan_route(KIN, "left", HOME[:6], TARGET, pre.q, pre.approach, blob)
    assert route is not None and route.kind in ("turned", "via") and route.candidates >= 1
    legs = [HOME[:6]] + route.waypoints
    for a, b in zip(legs, legs[1:]):  # every leg it gives keeps the clearance
        assert sweep.clearance(joint_line(a, b, DEFAULT_ROUTE.resolution), blob) >= DEFAULT_ROUTE.clearance
    # the route still ends on a pre-grasp of the same target: 10 cm back on its approach
    tcp = KIN.tcp("left", route.waypoints[-1])
    assert np.linalg.norm(tcp[:3, 3] + 0.10 * route.approach - TARGET) < 2e-3


def test_a_target_walled_in_has_no_route():
    pre = solve_pregrasp(KIN, "left", TARGET)
    g = np.linspace(-0.15, 0.15, 13)
    wall = np.array([[TARGET[0] - 0.08, TARGET[1] + y, TARGET[2] + z] for y in g for z in g])  # right before it
    spec = RouteSpec(yaws=(math.radians(20.0),), pitches=(math.radians(7.5), 0.0), vias=4)
    assert plan_route(KIN, "left", HOME[:6], TARGET, pre.q, pre.approach, wall, spec=spec) is None


def test_the_goal_hint_drives_through_the_via_then_to_the_pregrasp():
    pre = solve_pregrasp(KIN, "left", TARGET)
    blob = blob_on_the_direct_line(pre)
    g = GoalHint(KIN, DEFAULT_TASK.dq_max, route=RouteSpec(yaws=(), pitches=(math.radians(7.5),)))
    g.prepare({"left": TARGET}, q12=HOME, obstacles=blob)
    route = g.routes["left"]
    assert route.kind == "via" and g.route_s > 0
    via, last = route.waypoints
    q = HOME[:6].copy()
    hint = np.zeros(6)
    step, gap = g.step("left", q, *_tcp_axis(q), TARGET, hint)
    want = (via - q) / np.abs(via - q).max()
    assert np.allclose(step, want)
    assert gap == pytest.approx(np.abs(via - q).max() + np.abs(last - via).max())  # the rest of the way
    step, gap = g.step("left", via, *_tcp_axis(via), TARGET, hint)  # at the via: on to the pre-grasp
    assert np.allclose(step, (last - via) / np.abs(last - via).max())
    assert gap == pytest.approx(np.abs(last - via).max())
    # a target that moves past `refresh` gets a new pre-grasp and the direct line: nothing planned in a cycle
    moved = TARGET + np.array([0.0, 0.05, 0.0])
    step, _ = g.step("left", via, *_tcp_axis(via), moved, hint)
    assert "left" not in g.routes
    new = g.pregrasp("left", moved)
    assert np.allclose(step, (new.q - via) / max(1.0, np.abs(new.q - via).max() / DEFAULT_TASK.dq_max)
                       / DEFAULT_TASK.dq_max)


def _tcp_axis(q6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = KIN.tcp("left", q6)
    return t[:3, 3], t[:3, 2]


def test_without_a_cloud_or_a_route_spec_the_goal_hint_keeps_its_direct_line():
    assert not ObservationBuilder("goal").uses_obstacles
    assert ObservationBuilder("goal", route=DEFAULT_ROUTE).uses_obstacles
    assert not ObservationBuilder("relative", route=DEFAULT_ROUTE).uses_obstacles  # no goal hint to route
    g = GoalHint(KIN, DEFAULT_TASK.dq_max, route=DEFAULT_ROUTE)
    g.prepare({"left": TARGET}, q12=HOME)  # no cloud
    assert g.routes == {}
    pre = g.pregrasp("left", TARGET)
    step, _ = g.step("left", HOME[:6], *_tcp_axis(HOME[:6]), TARGET, np.zeros(6))
    assert np.allclose(step, (pre.q - HOME[:6]) / np.abs(pre.q - HOME[:6]).max())


@pytest.mark.parametrize("seed", [1000035, 1000045])
def test_the_routed_goal_hint_clears_the_neighbouring_plant_the_direct_one_hits(seed):
    """Greenhouse scenes whose direct first leg swings the tool into the next plant's fruit."""
    from sim.env import DualArmHarvestEnv, EnvConfig
    from sim.evaluate import run_episode
    from sim.policies import load_policy
    from sim.scenebank import load_or_sample

    policy, layout, _ = load_policy("goal-hint")
    scenes = load_or_sample([seed], tier="greenhouse")
    results = {}
    for route in (False, True):
        env = DualArmHarvestEnv(EnvConfig(layout=layout, tier="greenhouse", route=route), scenes=scenes)
        results[route] = run_episode(env, policy, seed)
        env.close()
    assert results[False]["collision"] and "fruit" in str(results[False]["contacts"])
    assert results[True]["success"], results[True]["contacts"]
    assert "via" in results[True]["routes"].values() or "turned" in results[True]["routes"].values()


def test_the_arm_gap_is_the_distance_between_the_two_arms_link_surfaces():
    left, right = ArmSweep(KIN, "left"), ArmSweep(KIN, "right")
    ql, qr = HOME[:6][None], HOME[6:][None]
    pts, radii = left.axis_points(ql, spacing=0.005)
    # brute force over the right arm's capsules against points on the left's axes
    a, b = right.place(qr)
    best = math.inf
    for p, r in zip(pts[0], radii):
        for c in range(a.shape[1]):
            ab = b[0, c] - a[0, c]
            t = np.clip(np.dot(p - a[0, c], ab) / np.dot(ab, ab), 0.0, 1.0)
            best = min(best, float(np.linalg.norm(p - (a[0, c] + t * ab))) - r - right.radius[right.moving][c])
    assert right.arm_gap(qr, (pts, radii)) == pytest.approx(best, abs=1e-9)
    assert best > 0.05  # at home the arms are well apart
    # an arm that arrives first waits at its last step: a shorter timeline is held at its end
    longer = np.repeat(qr, 5, axis=0)
    assert right.arm_gap(longer, (pts, radii)) == pytest.approx(best, abs=1e-9)


def test_an_arm_that_holds_still_is_planned_around_and_gets_no_route():
    held_tcp = KIN.tcp("left", HOME[:6])[:3, 3]  # the left arm is at its target already
    g = GoalHint(KIN, DEFAULT_TASK.dq_max, route=DEFAULT_ROUTE)
    right_target = np.array([0.60, -0.10, 0.40])
    g.prepare({"right": right_target, "left": held_tcp}, q12=HOME, obstacles=np.array([[3.0, 3.0, 3.0]]))
    assert "left" not in g.routes and g.routes["right"] is not None
    steps = g.routes["right"].details["timeline"]
    gap = ArmSweep(KIN, "right").arm_gap(steps, ArmSweep(KIN, "left").axis_points(HOME[:6][None]))
    assert gap >= DEFAULT_ROUTE.arm_clearance
