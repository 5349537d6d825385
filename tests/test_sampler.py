"""Scene sampler: deterministic, feasible, the paper's arm rule, JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.kinematics import DualArmKinematics
from controller.task import DEFAULT_TASK, assign_arms
from sim.scene import Scene


def test_same_seed_same_scene(sampler):
    a, b = sampler.sample(21).to_dict(), sampler.sample(21).to_dict()
    assert a == b
    assert sampler.sample(22).to_dict() != a


def test_scene_meets_the_method(sampler):
    kin = DualArmKinematics()
    arms = set()
    for seed in range(30, 40):
        s = sampler.sample(seed)
        arms.add(s.tomato_arm)
        assert s.tomato_arm == assign_arms(np.array(s.tomato_center), np.array(s.branch_point))
        assert 0.045 <= s.tomato_radius <= 0.055 and 0.005 <= s.branch_radius <= 0.0075
        assert 0.30 - 1e-9 <= s.branch_length <= 0.40 + 1e-9
        assert np.degrees(np.arccos(s.branch_axis[2])) <= 20.0 + 1e-6
        assert s.branch_point[2] > s.tomato_center[2], "the branch grasp point lies above the tomato"
        assert s.rejected >= 0
        q = np.array(s.goal_q)
        targets = s.targets()
        for k, arm in enumerate(("left", "right")):
            t = kin.tcp(arm, q[6 * k: 6 * k + 6])
            assert np.linalg.norm(t[:3, 3] - targets[arm]) < DEFAULT_TASK.success_radius / 10
        assert sampler.world.collisions(q) == []
        assert {o.kind for o in s.obstacles} >= {"stem", "string", "leaf"}
    assert arms == {"left", "right"}


def test_rejections_are_reported(sampler):
    from sim.sampler import SamplerConfig, SceneSampler

    # a short bound on the demonstration's length: seed 1's first candidate needs a longer one
    hard = SceneSampler(world=sampler.world, config=SamplerConfig(max_demo_steps=110))
    assert hard.sample(1).rejected > 0


def test_scene_json_round_trip(sampler):
    s = sampler.sample(23)
    back = Scene.from_dict(json.loads(s.to_json()))
    assert back.to_json() == s.to_json()


@pytest.mark.parametrize("bad", [{"seed": 1}, [], {"tomato_center": [0, 0]}])
def test_malformed_scene_is_refused(bad):
    with pytest.raises(ValueError):
        Scene.from_dict(bad)


@pytest.mark.parametrize("seed", ["3", 1.5, -1, True])
def test_bad_seed_is_refused(sampler, seed):
    with pytest.raises(ValueError):
        sampler.sample(seed)


def test_scene_is_the_same_in_another_process(sampler):
    import subprocess
    import sys

    code = "from sim.sampler import SceneSampler; print(SceneSampler().sample(24).to_json())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == sampler.sample(24).to_json()


def test_the_scene_cache_reuses_the_scenes_it_holds_for_a_longer_range(tmp_path, monkeypatch, sampler):
    from sim import scenebank

    monkeypatch.setattr(scenebank, "CACHE", tmp_path)
    first = scenebank.load_or_sample([1_000_000, 1_000_001], sampler=sampler)
    drawn: list[int] = []

    class Counting:
        def sample(self, seed):
            drawn.append(seed)
            return sampler.sample(seed)

    longer = scenebank.load_or_sample([1_000_000, 1_000_001, 1_000_002], sampler=Counting())
    assert drawn == [1_000_002]  # only the scene no file held
    assert [s.to_dict() for s in longer[:2]] == [s.to_dict() for s in first]
    assert len(list(tmp_path.glob("scenes-1000000-3-*.json"))) == 1
    (tmp_path / next(tmp_path.glob("scenes-1000000-2-*.json")).name).write_text("{broken")
    again = scenebank.load_or_sample([1_000_000, 1_000_001, 1_000_002], sampler=Counting())
    assert [s.seed for s in again] == [1_000_000, 1_000_001, 1_000_002] and drawn == [1_000_002]
