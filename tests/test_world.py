"""PyBullet world: built from the robot model, FK agreement, named collision pairs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.kinematics import DualArmKinematics
from controller.robot_model import DEFAULT_MODEL


def test_numpy_fk_matches_pybullet_link_poses(world):
    kin = DualArmKinematics()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(1000):
        q = rng.uniform(-np.pi, np.pi, 12)
        world.set_joints(q)
        for k, arm in enumerate(("left", "right")):
            frames = kin.link_frames(arm, q[6 * k: 6 * k + 6])
            poses = world.link_poses(arm)
            worst = max(worst, float(np.abs(poses[:6, :3, 3] - frames[:, :3, 3]).max()))
            assert np.abs(poses[:6, :3, :3] - frames[:, :3, :3]).max() < 1e-5
    assert worst <= 1e-6


def test_home_is_collision_free(world, sampler):
    sampler.sample(11)
    assert world.collisions(DEFAULT_MODEL.home_dual()) == []


def test_collision_pairs_are_named(world, sampler):
    scene = sampler.sample(12)
    q = np.array(scene.goal_q)
    assert world.collisions(q) == [], "the sampler's goal must be collision-free"
    # swing the left arm's shoulder across into the right arm
    bad = DEFAULT_MODEL.home_dual().copy()
    bad[0] += np.radians(130)
    kinds = {c.kind for c in world.collisions(bad)}
    assert "arm-arm" in kinds
    # fold the right arm down into the plate / ground
    down = DEFAULT_MODEL.home_dual().copy()
    down[7] = np.radians(0)
    contacts = world.collisions(down)
    assert any(c.kind in ("arm-base", "arm-ground") for c in contacts)
    assert all(c.a.split(".")[0] in ("left", "right") for c in contacts)


def test_gripper_at_its_own_target_is_not_a_collision(world, sampler):
    scene = sampler.sample(13)
    q = np.array(scene.goal_q)
    # at the goal the tomato arm's tool is inside the tomato: allowed only for its own target
    assert world.collisions(q) == []
    raw = world.collisions(q, allow_tool_targets=False)
    assert any(c.b == "tomato" and c.a == f"{scene.tomato_arm}.tool" for c in raw)


def test_truss_mode_lets_either_tool_touch_the_truss(world, sampler):
    """The controller, not the scene, chooses which arm picks: in truss mode a gripper at the
    truss is no collision whichever arm the scene's sampler gave the tomato."""
    scene = sampler.sample(13)
    q = np.array(scene.goal_q)
    swapped = dataclasses.replace(scene, tomato_arm=scene.branch_arm)
    world.load_scene(swapped)
    try:
        pairs = {(c.a, c.b) for c in world.collisions(q)}
        assert (f"{scene.tomato_arm}.tool", "tomato") in pairs  # the scene's roles: someone else's target
        world.tool_touches_truss = True
        assert world.collisions(q) == []
        # the truss's parts only: the tool still may not touch the plate or the other arm
        down = DEFAULT_MODEL.home_dual().copy()
        down[7] = np.radians(0)
        assert any(c.kind in ("arm-base", "arm-ground") for c in world.collisions(down))
    finally:
        world.tool_touches_truss = False
        world.load_scene(scene)


def test_bad_joint_vector_is_refused(world):
    with pytest.raises(ValueError):
        world.set_joints(np.zeros(7))
