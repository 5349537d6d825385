"""The obstacle cloud and the proximity features of the `obstacle` observation (controller.obstacles),
the depth image simulation makes for it (sim.camera.ray_depth), and the Q-filtered BC term that lets
the critic overrule the teacher (sim.sacbc)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.camera_model import Intrinsics, look_at
from controller.kinematics import DualArmKinematics
from controller.observation import ObservationBuilder, get_layout
from controller.obstacles import (
    ARM_POINTS,
    FEATURES_PER_POINT,
    ObstacleCloud,
    ObstacleSpec,
    arm_points,
    cloud_from_depth,
    self_filter,
    voxel_down,
)
from controller.robot_model import DEFAULT_MODEL

KIN = DualArmKinematics()
HOME = DEFAULT_MODEL.home_dual()
SMALL = Intrinsics(width=64, height=48, fx=60.0, fy=60.0, cx=32.0, cy=24.0)


def test_a_depth_image_becomes_robot_frame_points_on_its_stride():
    cam = look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0]), up=(1.0, 0.0, 0.0))  # looking down
    depth = np.full((SMALL.height, SMALL.width), 0.8)
    depth[0, 0] = 0.0  # no return
    depth[0, 4] = np.nan  # a broken pixel
    pts = cloud_from_depth(depth, SMALL, cam, ObstacleSpec(stride=4))
    assert len(pts) == (48 // 4) * (64 // 4) - 2
    assert np.allclose(pts[:, 2], 0.2)  # a plane 0.8 m below a camera at 1 m
    with pytest.raises(ValueError, match="intrinsics"):
        cloud_from_depth(depth[:10], SMALL, cam)
    far = cloud_from_depth(depth, SMALL, cam, ObstacleSpec(stride=4, workspace=0.5))
    assert len(far) < len(pts) and np.linalg.norm(far, axis=1).max() <= 0.5


def test_the_robots_own_links_and_the_targets_surroundings_are_not_obstacles():
    frames = KIN.link_frames("left", HOME[:6])
    on_arm = arm_points(KIN, "left", frames)  # points on the left arm's centre line
    leaf = np.array([0.55, 0.0, 0.62])
    tomato, branch = np.array([0.6, 0.1, 0.4]), np.array([0.6, -0.1, 0.5])
    raw = np.vstack([on_arm, leaf, tomato + [0.0, 0.0, 0.03], branch + [0.02, 0.0, 0.0]])
    assert len(self_filter(raw, KIN, HOME, 0.03)) == 3
    cloud = ObstacleCloud.from_look(raw, KIN, HOME).without_targets(tomato, branch)
    assert np.allclose(cloud.points, [leaf])
    assert len(voxel_down(np.array([[0.0, 0, 0], [0.001, 0, 0], [0.1, 0, 0]]), 0.015)) == 2


def test_the_features_point_to_the_nearest_obstacle_and_fade_with_distance():
    cloud = ObstacleCloud(np.array([[0.0, 0.0, 0.1], [1.0, 0.0, 0.0]]), ObstacleSpec(reach=0.2))
    f = cloud.features(np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])).reshape(2, 4)
    assert np.allclose(f[0], [0.0, 0.0, 0.5, 0.5])  # 0.1 m away of a 0.2 m reach, straight up
    assert np.allclose(f[1], 0.0)  # nothing within reach
    assert np.allclose(ObstacleCloud(np.zeros((0, 3))).features(np.zeros((3, 3))), 0.0)
    with pytest.raises(ValueError, match="finite"):
        ObstacleCloud(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="stride"):
        ObstacleSpec(stride=0)


def test_the_obstacle_layout_is_the_goal_layout_plus_features_for_the_collision_part():
    goal, obst = get_layout("goal"), get_layout("obstacle")
    extra = 2 * len(ARM_POINTS) * FEATURES_PER_POINT
    assert obst.size == goal.size + extra and obst.names[:len(goal.names)] != ()
    near = [i for i, n in enumerate(obst.names) if ".near_" in n]
    assert len(near) == extra and set(near) <= set(obst.collision_part)
    assert not set(near) & (set(obst.tomato_part) | set(obst.branch_part))
    assert obst.goal_hint_indices  # the goal hint teaches it too

    b = ObservationBuilder("obstacle")
    tomato, branch = np.array([0.62, 0.05, 0.40]), np.array([0.62, -0.12, 0.50])
    with pytest.raises(ValueError, match="obstacle cloud"):
        b.prepare(tomato, branch, "left")
    clear = ObstacleCloud(np.zeros((0, 3)))
    b.prepare(tomato, branch, "left", obstacles=clear)
    far = b.build(HOME, tomato, branch, "left")
    tcp = KIN.tcp("left", HOME[:6])[:3, 3]
    b.prepare(tomato, branch, "left", obstacles=ObstacleCloud(tcp[None] + [0.0, 0.0, 0.05]))
    near_obs = b.build(HOME, tomato, branch, "left")
    assert np.allclose(far[near], 0.0)
    assert not np.allclose(near_obs[near], 0.0)
    same = [i for i in range(obst.size) if i not in near]
    assert np.allclose(far[same], near_obs[same])  # the cloud changes nothing else


def test_the_simulated_camera_sees_the_ground_where_it_lies():
    """ray_depth + cloud_from_depth (the robot's code) put the empty world's ground at its height."""
    from sim.camera import CameraConfig, ray_depth
    from sim.world import HarvestWorld

    cam = CameraConfig(intrinsics=SMALL, target=(0.9, 0.0, -0.7))
    with HarvestWorld(visual=False) as world:
        depth = ray_depth(world, cam, stride=2)
    assert (depth[::2, ::2] > 0).all() and (depth[1::2] == 0).all()
    pts = cloud_from_depth(depth, SMALL, cam.cam_to_robot(), ObstacleSpec(stride=2, workspace=3.0, max_depth=3.0))
    cloud = ObstacleCloud.from_look(pts, KIN, HOME)
    ground = cloud.points[cloud.points[:, 2] < -0.5]
    assert len(ground) > 0.5 * len(cloud) and np.allclose(ground[:, 2], DEFAULT_MODEL.ground_z, atol=2e-3)


def test_the_q_filter_drops_bc_only_where_the_critic_prefers_the_actor():
    import torch as th

    from sim.sacbc import WarmupSAC

    class Actor(th.nn.Module):
        def net(self, obs):
            return th.zeros(len(obs), 12), None  # the actor's action: 0 everywhere

    class Critic(th.nn.Module):  # Q = -|a - best|², best = the first observation value on every joint
        def forward(self, obs, act):
            q = -((act - obs[:, :1]) ** 2).sum(dim=1, keepdim=True)
            return q, q

    model = WarmupSAC.__new__(WarmupSAC)
    model.actor, model.critic = Actor(), Critic()
    obs = th.tensor([[1.0], [0.0]])  # state 0: the teacher's 1 is best; state 1: the actor's 0 is best
    label = th.ones(2, 12)
    model.bc_filter, model.bc_filter_margin = False, 1.0
    loss, kept = model._bc(obs, label)
    assert kept == 1.0 and float(loss) == pytest.approx(1.0)
    model.bc_filter = True
    loss, kept = model._bc(obs, label)
    assert kept == 0.5 and float(loss) == pytest.approx(0.5)
    model.bc_filter_margin = 20.0  # within the margin the teacher still counts
    assert model._bc(obs, label)[1] == 1.0


def test_a_harvest_with_the_obstacle_layout_reads_the_plant_from_its_perceive_frame():
    """The harvester turns PERCEIVE's depth frame into the approach's obstacle cloud (the robot's side
    of the same code the simulator trains with); every point lies on what the frame shows."""
    from controller.drivers import DualArmDriver
    from controller.expert import hint_policy
    from controller.harvester import HarvestConfig, Harvester
    from tests.test_approach import FakeArm, FakeCamera, FakeGrippers, Frame, localizer_for, reachable_targets

    cam = look_at(np.array([0.15, 0.0, 0.95]), np.array([0.6, 0.0, 0.26]))
    depth_mm = np.full((SMALL.height, SMALL.width), 1500, np.uint16)  # a wall 1.5 m ahead of the camera

    class Camera(FakeCamera):
        def get_frame(self):
            return Frame(stamp=__import__("time").monotonic(), depth_mm=depth_mm,
                         mask=np.zeros(depth_mm.shape, np.uint8), intrinsics=SMALL, cam_to_robot=cam)

    tomato, branch, _ = reachable_targets()
    tomato[1] = max(tomato[1], branch[1] + 0.01)
    arms = DualArmDriver(FakeArm("left", HOME[:6]), FakeArm("right", HOME[6:]))
    arms.startup()
    h = Harvester(arms, FakeGrippers(), Camera(), hint_policy("obstacle", "goal"), localizer_for(tomato, branch),
                  layout="obstacle", config=HarvestConfig())
    att = h.harvest("obstacle-1")
    assert att.outcome == "success", (att.failure_state, att.failure_cause)
    wall = h.look_cloud.points
    assert len(wall) > 20
    cam_z = (wall - cam[:3, 3]) @ cam[:3, 2]
    assert np.allclose(cam_z, 1.5, atol=1e-6)  # every point is on the wall the frame shows
    assert len(h.builder.obstacles) <= len(wall)
    # the goal hint went round that cloud (harvest.route, on by default), and the record says how
    assert att.phases["route_ms"] > 0 and set(att.phases["routes"].values()) <= {"direct", "turned", "via", "none"}


def test_the_ray_cast_cloud_agrees_with_the_rendered_depth_the_robot_gets():
    """On a greenhouse scene the cloud simulation trains with (collision shapes, ray-cast) lies on the
    cloud of the rendered depth frame the HIL camera sends; the render also shows visual-only leaves."""
    from sim.camera import CameraConfig, ray_depth, render
    from sim.scenebank import load_or_sample
    from sim.world import HarvestWorld

    cam = CameraConfig()
    spec = ObstacleSpec()
    scene = load_or_sample([1000000], tier="greenhouse")[0]
    with HarvestWorld(visual=True) as world:
        world.load_scene(scene)
        world.set_joints(HOME)
        rays = ObstacleCloud.from_look(cloud_from_depth(ray_depth(world, cam, spec.stride), cam.intrinsics,
                                                        cam.cam_to_robot(), spec), KIN, HOME, spec)
        seen = ObstacleCloud.from_look(cloud_from_depth(render(world, cam).depth, cam.intrinsics, cam.cam_to_robot(),
                                                        spec), KIN, HOME, spec)
    assert len(rays) > 1000 and len(seen) >= len(rays)
    _, d = seen.nearest(rays.points)
    assert np.mean(d <= 0.02) > 0.99


def test_the_environment_shows_the_policy_the_plant_it_would_hit():
    """An `obstacle` episode's observation reads the scene's cloud (made once per scene, less the seen
    targets), and the tomato arm's TCP feature is its proximity to the nearest point of it."""
    from sim.env import DualArmHarvestEnv, EnvConfig
    from sim.scenebank import load_or_sample

    scenes = load_or_sample([1000000], tier="greenhouse")
    env = DualArmHarvestEnv(EnvConfig(layout="obstacle", tier="greenhouse"), scenes=scenes)
    obs, _ = env.reset(options={"scene_seed": 1000000})
    look = env.look()
    assert len(env.cloud) < len(look) and env.setup_s >= env.look_s > 0.0
    env.reset(options={"scene_seed": 1000000})
    assert env.look() is look  # kept per scene
    near = [i for i, n in enumerate(env.obs_builder.layout.names) if n.startswith("t.near_tcp[")]
    tcp = env.measure(env.q)["tcp_tomato"]
    _, d = env.cloud.nearest(tcp[None])
    assert obs[near[3]] == pytest.approx(max(0.0, 1.0 - d[0] / 0.20), abs=1e-5)
    env.close()


def test_a_depth_frame_that_does_not_fit_its_camera_fails_perceive_before_the_arms_move():
    from controller.drivers import DualArmDriver
    from controller.expert import hint_policy
    from controller.harvester import HarvestConfig, Harvester
    from tests.test_approach import FakeArm, FakeCamera, FakeGrippers, localizer_for, reachable_targets

    tomato, branch, _ = reachable_targets()
    tomato[1] = max(tomato[1], branch[1] + 0.01)
    arms = DualArmDriver(FakeArm("left", HOME[:6]), FakeArm("right", HOME[6:]))
    arms.startup()
    h = Harvester(arms, FakeGrippers(), FakeCamera(), hint_policy("obstacle", "goal"), localizer_for(tomato, branch),
                  layout="obstacle", config=HarvestConfig())  # FakeCamera: a 2x2 depth image, no intrinsics
    att = h.harvest("obstacle-bad-frame")
    assert att.failure_state == "PERCEIVE" and "obstacle cloud" in att.failure_cause
    assert all(not a.commands for a in arms.arms.values())
