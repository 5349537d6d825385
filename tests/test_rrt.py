"""RRT-Connect baseline: valid executable paths, the constrained variant, time-outs, `compare`."""

from __future__ import annotations

import numpy as np
import pytest

from controller.task import DEFAULT_TASK
from sim.rrt import RRTConnectPlanner


@pytest.fixture(scope="module")
def scene(sampler):
    return sampler.sample(1_000_001)


@pytest.mark.parametrize("constrained", [False, True])
def test_plans_a_collision_free_path_within_the_step_bound(sampler, scene, constrained):
    p = RRTConnectPlanner(sampler, time_limit=10.0, constrained=constrained)
    r = p.plan(scene)
    assert r.status == "solved" and r.path is not None and r.checks > 0
    assert np.allclose(r.path[0], sampler.model.home_dual())
    assert np.allclose(r.path[-1], scene.goal_q, atol=1e-6) or constrained
    steps = np.abs(np.diff(r.path, axis=0)).max(axis=1)
    assert steps.max() <= DEFAULT_TASK.dq_max + 1e-12
    sampler.world.load_scene(scene)
    assert not any(sampler.world.in_collision(q) for q in r.path[::3])
    tcp = p.sampler.kin.tcp(scene.tomato_arm, r.path[-1][:6] if scene.tomato_arm == "left" else r.path[-1][6:])
    assert np.linalg.norm(tcp[:3, 3] - np.array(scene.tomato_center)) < 0.005


def test_an_unreachable_goal_times_out_in_bounded_time(sampler, scene):
    sampler.world.load_scene(scene)
    rng = np.random.default_rng(0)
    home = sampler.model.home_dual()
    goal = next(q for q in (home + rng.uniform(-1.5, 1.5, 12) for _ in range(1000)) if sampler.world.in_collision(q))
    blocked = type(scene)(**{**scene.__dict__, "goal_q": tuple(goal)})  # a goal inside an obstacle
    p = RRTConnectPlanner(sampler, time_limit=0.3)
    r = p.plan(blocked)
    assert r.status == "timeout" and r.path is None
    assert r.planning_s < 1.5


def test_compare_runs_all_methods_on_the_same_scenes(tmp_path):
    from sim.compare import compare, markdown_table

    report, traces = compare([1_000_002], methods=("decoupled", "rrt", "rrt-constrained"), progress=False)
    m = report["methods"]
    assert set(m) == {"decoupled", "rrt", "rrt-constrained"}
    for k in ("success_rate", "collision_rate", "final_error_mm", "orientation_ok_fraction", "theta_max_deg", "steps",
              "joint_path_rad", "compute_ms_per_scene"):
        assert k in m["rrt"], k
    assert m["rrt"]["compute_ms_per_scene"]["median"] > 0
    assert m["rrt-constrained"]["orientation_ok_fraction"] == 1.0  # straight final approach keeps θ and d
    assert set(traces) == set(m) and traces["rrt"]["tomato"].shape[1] == 3
    assert markdown_table(report).count("\n") == 5
