"""Training pipeline: SAC with the decoupled network learns a trivial scene; `harvest train` runs,
logs, checkpoints, resumes and refuses a mismatched checkpoint."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import torch as th

from controller.kinematics import DualArmKinematics
from controller.robot_model import DEFAULT_MODEL
from controller.task import TaskSpec


def trivial_env():
    from sim.env import DualArmHarvestEnv, EnvConfig
    from sim.scene import Scene

    kin = DualArmKinematics()
    goal = DEFAULT_MODEL.home_dual().copy()
    goal[0] += math.radians(8)
    goal[6] += math.radians(8)  # both targets: 8 deg of base yaw away (5 cm)
    tom, br = kin.tcp("left", goal[:6])[:3, 3], kin.tcp("right", goal[6:])[:3, 3]
    scene = Scene(seed=0, tomato_center=tuple(tom), tomato_radius=0.01, branch_start=tuple(br + [0.06, 0, -0.1]),
                  branch_end=tuple(br + [0.06, 0, 0.1]), branch_radius=0.005, branch_point=tuple(br),
                  tomato_arm="left", tomato_approach=(1, 0, 0), branch_approach=(1, 0, 0), goal_q=tuple(goal))
    task = TaskSpec(theta_max=math.pi, d_max=1.0, max_steps=50)  # no orientation constraint
    return DualArmHarvestEnv(EnvConfig(seed_range=(0, 1)), scenes=[scene], task=task)


def test_sac_with_the_decoupled_network_learns_a_trivial_scene():
    from stable_baselines3 import SAC

    from sim.networks import StructuredSACPolicy

    th.set_num_threads(1)
    env = trivial_env()

    def success() -> bool:
        obs, _ = env.reset(options={"scene_seed": 0})
        for _ in range(50):
            with th.no_grad():
                a = model.policy.actor.deterministic(th.as_tensor(obs[None]))[0].numpy()
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        return bool(info["is_success"])

    model = SAC(StructuredSACPolicy, env, policy_kwargs=dict(arch="decoupled", layout="relative", preset="cpu",
                                                             net_arch=[]),
                learning_starts=200, seed=0, batch_size=64, learning_rate=1e-3, gamma=0.95)
    assert not success()
    model.learn(1500)
    assert success()
    env.close()


def harvest(*args):
    return subprocess.run([sys.executable, "-m", "harvest", *args], capture_output=True, text=True, timeout=600)


def test_train_command_logs_checkpoints_and_resumes(tmp_path):
    common = ["train", "--arch", "mlp", "--seed", "3", "--runs", str(tmp_path), "--demos", "2",
              "--eval-every", "200", "--eval-episodes", "2", "--buffer-size", "5000"]
    r = harvest(*common, "--steps", "400")
    assert r.returncode == 0, r.stderr[-2000:]
    run = tmp_path / "mlp-cpu-relative-s3"
    for name in ("model.zip", "replay.pkl", "state.json", "eval.csv", "curves.png", "best.zip", "progress.csv"):
        assert (run / name).exists(), name
    assert any(p.name.startswith("events.out.tfevents") for p in run.iterdir())
    rows = list(csv.DictReader((run / "eval.csv").open()))
    assert [int(x["step"]) for x in rows] == [200, 400]
    assert json.loads((run / "state.json").read_text())["steps"] == 400
    r = harvest(*common, "--steps", "600", "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((run / "state.json").read_text())["steps"] == 600
    again = harvest(*common, "--steps", "800")
    assert again.returncode == 2 and "--resume" in again.stderr
    # a checkpoint of another architecture, copied under this run's name, is refused
    bad = tmp_path / "decoupled-cpu-relative-s4"
    bad.mkdir()
    for name in ("model.zip", "arch.json"):
        (bad / name).write_bytes((run / name).read_bytes())
    r = harvest("train", "--arch", "decoupled", "--seed", "4", "--runs", str(tmp_path), "--steps", "800", "--resume",
                "--buffer-size", "5000")
    assert r.returncode == 2 and "mlp" in r.stderr


def test_eval_refuses_a_missing_model(tmp_path):
    r = harvest("eval", "--policy", str(tmp_path / "nothing.zip"), "--seeds", "1000000:2")
    assert r.returncode == 2 and "no policy" in r.stderr
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    r = harvest("eval", "--policy", str(junk), "--seeds", "1000000:2")
    assert r.returncode == 2 and "Traceback" not in r.stderr
