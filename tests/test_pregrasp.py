"""The pre-grasp configuration, the goal hint and the observation layout that carries it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.expert import hint_policy
from controller.kinematics import DualArmKinematics
from controller.observation import ObservationBuilder, get_layout
from controller.pregrasp import GoalHint, solve_pregrasp
from controller.reach import approach_vector
from controller.robot_model import DEFAULT_MODEL
from controller.task import DEFAULT_TASK

KIN = DualArmKinematics()
HOME = DEFAULT_MODEL.home_dual()
TARGET = np.array([0.60, 0.10, 0.40])  # m, in front of the left arm


def tcp_and_axis(q6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left arm's TCP position (m) and approach axis at `q6`."""
    t = KIN.tcp("left", q6)
    return t[:3, 3], t[:3, 2]


def test_the_pregrasp_points_at_the_target_from_its_distance_back():
    pre = solve_pregrasp(KIN, "left", TARGET, back=0.10)
    assert pre is not None
    tcp = KIN.tcp("left", pre.q)
    assert np.linalg.norm(tcp[:3, 3] - (TARGET - 0.10 * pre.approach)) < 1e-3
    assert float(np.dot(tcp[:3, 2], pre.approach)) > math.cos(math.radians(0.5))
    # level in plan view from the arm's base, tilted down by the first pitch that works
    a = approach_vector(DEFAULT_MODEL, "left", TARGET, math.radians(7.5))
    assert np.allclose(pre.approach, a)
    assert -pre.approach[2] == pytest.approx(math.sin(math.radians(7.5)))


def test_an_unreachable_target_has_no_pregrasp_and_the_hint_takes_over():
    far = np.array([3.0, 0.0, 0.4])
    assert solve_pregrasp(KIN, "left", far) is None
    g = GoalHint(KIN, DEFAULT_TASK.dq_max)
    hint = np.full(6, 0.5)
    step, gap = g.step("left", HOME[:6], *tcp_and_axis(HOME[:6]), far, hint)
    assert np.array_equal(step, hint) and gap == 0.0


def test_the_goal_hint_heads_for_the_pregrasp_then_follows_the_ik_hint():
    g = GoalHint(KIN, DEFAULT_TASK.dq_max)
    hint = np.full(6, 0.25)
    q = HOME[:6]
    step, gap = g.step("left", q, *tcp_and_axis(q), TARGET, hint)
    pre = g.pregrasp("left", TARGET)
    want = (pre.q - q) / np.abs(pre.q - q).max()  # the joint line, scaled as a whole
    assert np.allclose(step, want) and gap == pytest.approx(np.abs(pre.q - q).max())
    assert np.abs(step).max() == pytest.approx(1.0)
    # at the pre-grasp the tool is on the approach line: the IK hint from there
    step, gap = g.step("left", pre.q, *tcp_and_axis(pre.q), TARGET, hint)
    assert np.array_equal(step, hint) and gap == 0.0


def test_a_pregrasp_is_solved_again_only_when_its_target_moves():
    g = GoalHint(KIN, DEFAULT_TASK.dq_max, refresh=0.03)
    first = g.pregrasp("left", TARGET)
    assert g.pregrasp("left", TARGET + 0.005) is first  # perception noise: the same solution
    moved = g.pregrasp("left", TARGET + np.array([0.0, 0.05, 0.0]))
    assert moved is not first and np.allclose(moved.target, TARGET + np.array([0.0, 0.05, 0.0]))


def test_the_goal_layout_extends_the_relative_one():
    rel, goal = get_layout("relative"), get_layout("goal")
    assert goal.size == rel.size + 14 and goal.names[: len(rel.hint_indices)] != ()
    assert len(goal.goal_hint_indices) == 12 and not rel.goal_hint_indices
    assert goal.fingerprint() != rel.fingerprint()
    assert set(goal.goal_hint_indices) <= set(goal.collision_part)
    with pytest.raises(ValueError, match="carries no goal hint"):
        rel.expert_indices("goal")
    with pytest.raises(ValueError, match="expected hint or goal"):
        goal.expert_indices("plan")
    with pytest.raises(ValueError, match="carries no goal hint"):
        hint_policy("relative", "goal")


def test_the_goal_observation_carries_the_goal_hint():
    b = ObservationBuilder("goal")
    branch = np.array([0.60, -0.10, 0.45])
    b.prepare(TARGET, branch, "left")
    obs = b.build(HOME, TARGET, branch, "left")
    lay = b.layout
    assert obs.shape == (lay.size,) and np.isfinite(obs).all()
    act = hint_policy("goal", "goal")(obs)
    pre = b.goal.pregrasp("left", TARGET)
    gap = pre.q - HOME[:6]
    assert np.allclose(act[:6], gap / np.abs(gap).max(), atol=1e-6)  # tomato arm first (role order)
    assert obs[lay.names.index("t.pregrasp_gap_over_pi")] == pytest.approx(np.abs(gap).max() / math.pi, rel=1e-5)


def test_following_the_goal_hint_solves_a_scene_where_the_ik_hint_collides():
    from sim.env import DualArmHarvestEnv, EnvConfig
    from sim.evaluate import run_episode
    from sim.scenebank import load_or_sample

    seed = 1_000_001  # the IK hint swings an arm into the plant here
    scenes = load_or_sample([seed], tier="greenhouse")
    results = {}
    for layout, source in (("relative", "hint"), ("goal", "goal")):
        env = DualArmHarvestEnv(EnvConfig(layout=layout, tier="greenhouse", seed_range=(seed, seed + 1)), scenes=scenes)
        results[source] = run_episode(env, hint_policy(layout, source), seed)
        env.close()
    assert results["hint"]["collision"] and not results["hint"]["success"]
    assert results["goal"]["success"] and not results["goal"]["collision"]


def test_a_goal_demonstration_needs_the_goal_layout(tmp_path):
    from sim.run_args import TrainArgs
    from sim.train import train

    with pytest.raises(ValueError, match="needs --layout goal"):
        train(TrainArgs(layout="relative", demo_source="goal", runs=str(tmp_path)))
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_the_approach_controller_solves_the_pregrasps_before_its_first_cycle():
    from controller.approach import ApproachController, ApproachLimits
    from controller.safety import SafetyLimits

    b = ObservationBuilder("goal")
    branch = np.array([0.60, -0.10, 0.45])
    ticks: list[float] = []
    ApproachController(hint_policy("goal", "goal"), b, TARGET, branch, "left", HOME, ApproachLimits(),
                       SafetyLimits(), period=1 / 30, tick=lambda: ticks.append(0.0))
    assert len(ticks) >= 2  # the watchdog hears from it during each arm's IK
    assert b.goal.solved == {"left": TARGET.tolist(), "right": branch.tolist()}


def test_a_new_approach_never_inherits_the_last_ones_pregrasp():
    g = GoalHint(KIN, DEFAULT_TASK.dq_max, refresh=0.03)
    first = g.pregrasp("left", TARGET)
    g.prepare({"left": TARGET + 0.01})  # a new approach to a target close to the last one
    assert g.pregrasp("left", TARGET + 0.01) is not first
    assert g.solved["left"] == pytest.approx((TARGET + 0.01).tolist())
