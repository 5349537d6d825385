"""The greenhouse and cluttered scene tiers: procedural plants, their trusses, the tier rules,
collision-only worlds that agree with rendered ones, labelled renders and the --tier option."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.classes import CLASS_BRANCH, CLASS_TOMATO
from controller.task import DEFAULT_TASK, branch_grasp_point
from sim.greenhouse import GreenhouseSampler
from sim.scene import TIERS, Scene
from sim.scenebank import load_or_sample
from sim.tiers import check_tier, sampler_for
from sim.world import HarvestWorld

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_or_sample([1_000_000], tier="greenhouse")[0]


def test_the_cli_knows_every_tier():
    from harvest.common import TIERS as CLI_TIERS

    assert CLI_TIERS == TIERS
    with pytest.raises(ValueError, match="simple, greenhouse, cluttered"):
        check_tier("orchard")
    with pytest.raises(ValueError):
        sampler_for("orchard")


def test_same_seed_same_plant_also_in_another_process():
    a = GreenhouseSampler("greenhouse").candidate(7)
    b = GreenhouseSampler("greenhouse").candidate(7)
    assert a.to_json() == b.to_json()
    assert a.to_json() != GreenhouseSampler("greenhouse").candidate(8).to_json()
    code = ("from sim.greenhouse import GreenhouseSampler; import sys; "
            "sys.stdout.write(GreenhouseSampler('greenhouse').candidate(7).to_json())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out == a.to_json()


def test_a_greenhouse_truss_looks_like_one(scene):
    t = scene.truss
    assert scene.tier == "greenhouse" and t is not None and 3 <= len(t.fruits) <= 8
    for f in t.fruits:  # fruit Ø 50-100 mm, peduncle Ø 8-15 mm (docs/greenhouse.md)
        assert 0.025 <= f.radius <= 0.05
    assert 0.004 <= t.peduncle_radius <= 0.0075
    assert t.fruits[t.target].ripeness == "red" and t.ripe()[0] == t.target  # the stem-side fruit ripens first
    for i, a in enumerate(t.fruits):
        for b in t.fruits[i + 1:]:
            gap = np.linalg.norm(np.subtract(a.center, b.center)) - a.radius - b.radius
            assert gap > 0.0, "fruits of a truss do not overlap"
    assert np.allclose(scene.tomato_center, t.fruits[t.target].center)
    # the perception's grasp rule gives the scene's branch point from the straight peduncle segment
    rule = branch_grasp_point(np.array(scene.tomato_center), scene.tomato_radius,
                              np.array(scene.branch_start), scene.branch_axis)
    assert np.linalg.norm(rule - np.array(scene.branch_point)) < 1e-6
    kinds = {o.kind for o in scene.obstacles}
    assert {"stem", "leaf", "pedicel", "calyx", "fruit", "pipe", "wire", "clip", "string"} <= kinds
    assert any(o.shape == "leaflet" for o in scene.obstacles)
    assert any(not o.collide for o in scene.obstacles), "the row behind is for the camera only"


def test_the_scene_is_kept_by_the_tier_rule(scene):
    world = HarvestWorld(visual=False)
    world.load_scene(scene)
    assert scene.straight_ok is True and len(scene.goal_q) == 12
    assert world.collisions(np.array(scene.goal_q)) == []
    from controller.kinematics import DualArmKinematics

    kin = DualArmKinematics()
    q = np.array(scene.goal_q)
    for k, arm in enumerate(("left", "right")):
        tcp = kin.tcp(arm, q[6 * k: 6 * k + 6])[:3, 3]
        assert np.linalg.norm(tcp - scene.targets()[arm]) < DEFAULT_TASK.success_radius
    world.close()


def test_a_collision_only_world_agrees_with_the_rendered_one(scene):
    seen, bare = HarvestWorld(), HarvestWorld(visual=False)
    seen.load_scene(scene)
    bare.load_scene(scene)
    rng = np.random.default_rng(0)
    goal = np.array(scene.goal_q)
    hits = 0
    for k in range(40):
        q = goal + rng.normal(0.0, 0.15 * (k % 4), 12)
        a = sorted((c.a, c.b) for c in seen.collisions(q))
        b = sorted((c.a, c.b) for c in bare.collisions(q))
        assert a == b
        hits += bool(a)
    assert hits > 0, "some of the configurations touch the plant"
    seen.close()
    bare.close()


def test_collisions_name_the_plant_part(scene):
    world = HarvestWorld(visual=False)
    world.load_scene(scene)
    leaf = next(o for o in scene.obstacles if o.shape == "leaflet" and o.collide)
    # put a tool into a leaflet: the contact names that leaflet
    from controller.kinematics import DualArmKinematics

    kin = DualArmKinematics()
    arm = "left" if leaf.position[1] > 0 else "right"
    home = world.model.home_dual()
    k = 0 if arm == "left" else 6
    sol = kin.ik(arm, np.array(leaf.position), np.vstack([home[k: k + 6]] * 8) + np.random.default_rng(1).normal(
        0, 0.4, (8, 6)), iters=150)
    if not sol.ok.any():
        pytest.skip("that leaflet is out of reach")
    q = home.copy()
    q[k: k + 6] = sol.q[sol.ok][0]
    names = {c.b for c in world.collisions(q)}
    assert f"plant.{leaf.name}" in names
    world.close()


def test_a_render_labels_every_fruit_and_the_peduncle(scene):
    from sim.camera import CameraConfig, render

    world = HarvestWorld()
    world.load_scene(scene)
    frame = render(world, CameraConfig())
    assert (frame.mask == CLASS_TOMATO).sum() > 500 and (frame.mask == CLASS_BRANCH).sum() > 100
    names = frame.instance_names
    assert names[1] == "tomato" and "branch" in names.values()
    fruit_ids = [k for k, v in names.items() if "fruit" in v or v == "tomato"]
    seen = [k for k in fruit_ids if (frame.instances == k).any()]
    assert len(seen) >= 2, "a truss shows several fruits"
    assert np.all(frame.mask[np.isin(frame.instances, fruit_ids)] == CLASS_TOMATO)
    # every peduncle in view is of the branch class, the neighbours' too; "target" keeps the target's
    target = render(world, CameraConfig(), peduncles="target")
    own = frame.instances == next(k for k, v in names.items() if v == "branch")
    assert np.all(target.mask[own] == CLASS_BRANCH) and np.all(frame.mask[own] == CLASS_BRANCH)
    others = (frame.mask == CLASS_BRANCH) & ~own
    assert others.sum() > 50, "the neighbouring plants' peduncles are labelled"
    assert not np.any(target.mask[others] == CLASS_BRANCH)
    assert np.array_equal(frame.mask[~others], target.mask[~others]) and np.array_equal(frame.rgb, target.rgb)
    with pytest.raises(ValueError, match="peduncles"):
        render(world, CameraConfig(), peduncles="some")
    world.close()


def test_a_truss_scene_round_trips_and_a_broken_one_is_refused(scene):
    back = Scene.from_dict(json.loads(scene.to_json()))
    assert back.to_json() == scene.to_json()
    d = json.loads(scene.to_json())
    for bad in ({"ripeness": "purple"}, {"radius": -0.01}, {"center": [0, 0]}):
        broken = json.loads(json.dumps(d))
        broken["truss"]["fruits"][0].update(bad)
        with pytest.raises(ValueError, match="truss"):
            Scene.from_dict(broken)
    for key, value in (("target", 99), ("stiffness", 0), ("peduncle", [[0, 0, 0]])):
        broken = json.loads(json.dumps(d))
        broken["truss"][key] = value
        with pytest.raises(ValueError, match="truss"):
            Scene.from_dict(broken)
    broken = json.loads(json.dumps(d))
    broken["tier"] = "orchard"
    with pytest.raises(ValueError, match="tier"):
        Scene.from_dict(broken)
    broken = json.loads(json.dumps(d))
    broken["obstacles"][0]["shape"] = "leaflet"
    broken["obstacles"][0]["size"] = [0.01]
    with pytest.raises(ValueError, match="shape or size"):
        Scene.from_dict(broken)


def test_scene_command_with_a_tier(tmp_path, capsys):
    from harvest.cli import main

    out = tmp_path / "frame"
    assert main(["scene", "--tier", "greenhouse", "--seed", "1000000", "--out", str(out)]) == 0
    meta = json.loads((out / "scene.json").read_text())
    assert meta["scene"]["tier"] == "greenhouse" and (out / "instances.png").exists()
    assert meta["instances"]["1"]["part"] == "tomato"
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["scene", "--tier", "orchard", "--seed", "1", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert "orchard" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.mark.slow
def test_a_cluttered_scene_blocks_the_straight_way_but_not_every_way():
    s = GreenhouseSampler("cluttered")
    scene = s.sample(1_000_000)
    assert scene.tier == "cluttered" and scene.straight_ok is False
    assert s.plan(scene) is None, "the straight IK approach collides or breaks the constraint"
    world = HarvestWorld(visual=False)
    world.load_scene(scene)
    assert world.collisions(np.array(scene.goal_q)) == []


def test_a_greenhouse_dataset_records_the_truss_and_keeps_to_its_tier(tmp_path):
    from sim.dataset import read_index, write_split

    index = write_split("train", 1, tmp_path, progress=False, tier="greenhouse")
    assert index["tier"] == "greenhouse"
    rec = read_index(tmp_path / "train")[0]
    truth = rec["truth"]
    assert truth["tier"] == "greenhouse" and 3 <= len(truth["fruits"]) <= 8
    assert truth["fruits"][truth["target"]]["ripeness"] == "red"
    assert rec["pixels"]["tomato"] > 0
    with pytest.raises(ValueError, match="greenhouse frames"):
        write_split("train", 2, tmp_path, progress=False, tier="simple")


def test_the_localizer_takes_the_fruit_that_hangs_from_the_seen_peduncle():
    """Neighbouring plants show larger fruits than the target; the target is the highest fruit
    within reach hanging from a peduncle the mask shows (truth masks here, every peduncle in view:
    the choice, not the segmenter). The row behind is out of reach: never a candidate."""
    from controller.perception import Localizer, NoTarget, PerceptionConfig
    from sim.camera import CameraConfig, render

    scenes = load_or_sample([1_000_001, 1_000_002, 1_000_004], tier="greenhouse")
    with HarvestWorld() as world:
        for s in scenes:
            world.load_scene(s)
            world.set_joints(world.model.home_dual())
            f = render(world, CameraConfig())
            depth = np.clip(np.round(f.depth * 1000), 0, 65535).astype(np.uint16)
            res = Localizer(f.intrinsics, f.cam_to_robot).locate(depth, f.mask)
            assert not isinstance(res, NoTarget), (s.seed, res)
            assert np.linalg.norm(res.tomato_center - np.array(s.tomato_center)) < 0.01, s.seed
            assert np.linalg.norm(res.branch_point - np.array(s.branch_point)) < 0.015, s.seed
            short = Localizer(f.intrinsics, f.cam_to_robot, PerceptionConfig(max_reach=0.3)).locate(depth, f.mask)
            assert isinstance(short, NoTarget) and "within reach" in short.reason


def test_a_dataset_frame_labels_every_fruit_with_its_ripeness(tmp_path):
    from sim.dataset import read_index, write_split

    write_split("train", 1, tmp_path, progress=False, tier="greenhouse")
    rec = read_index(tmp_path / "train")[0]
    import cv2

    inst = cv2.imread(str(tmp_path / "train" / rec["files"]["instances"]), cv2.IMREAD_UNCHANGED)
    table = rec["truth"]["instances"]
    fruits = {int(k): v for k, v in table.items() if v["class"] == "tomato"}
    assert fruits and all(v["ripeness"] in ("green", "turning", "ripe") for v in fruits.values())
    assert table["1"]["part"] == "tomato" and table["1"]["ripeness"] == "ripe"  # the target is red
    assert any(v["class"] == "branch" for v in table.values())
    assert set(np.unique(inst)) - {0} <= {int(k) for k in table}
