"""Training pipeline: SAC with the decoupled network learns a trivial scene; `harvest train` runs,
logs, checkpoints, resumes and refuses a mismatched checkpoint.

The default tier keeps a fast check of each path (`make test`): a hundred-odd SAC / SAC+BC updates that
must move every network (and keep a warming-up actor frozen), a 16-step `train()` run with its
checkpoint, and the CLI's refusals. The full learning run and the `harvest train` run with
evaluation and resume are `slow` (`make test-slow`)."""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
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


@pytest.mark.slow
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


@pytest.mark.slow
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


# ---------------------------------------------------------------------- the default tier's fast checks
def snapshot(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before: dict, after: dict) -> set[str]:
    return {k for k in before if not th.equal(before[k], after[k])}


def test_sac_and_sac_bc_updates_move_every_network_and_the_warmup_freezes_the_actor():
    """A hundred-odd updates of the trainer's algorithm (sim.sacbc.WarmupSAC, the decoupled network):
    plain SAC moves every actor and critic tensor; with demonstrations, the actor (and the entropy
    coefficient) stay frozen during the critic warm-up while the critic learns, then the actor moves."""
    from sim.networks import StructuredSACPolicy
    from sim.sacbc import WarmupSAC

    th.set_num_threads(1)
    env = trivial_env()
    model = WarmupSAC(StructuredSACPolicy, env, policy_kwargs=dict(arch="decoupled", layout="relative", preset="cpu",
                                                                   net_arch=[]),
                      learning_starts=32, seed=0, batch_size=32, learning_rate=1e-3, gamma=0.95)
    a0, c0, e0 = snapshot(model.actor), snapshot(model.critic), model.log_ent_coef.detach().clone()
    model.learn(64)  # no demonstrations: SB3's SAC update
    a1, c1 = snapshot(model.actor), snapshot(model.critic)
    assert model.num_timesteps == 64 and model.replay_buffer.size() == 64 and model._n_updates == 32
    assert changed(a0, a1) == set(a0), f"actor tensors never updated: {set(a0) - changed(a0, a1)}"
    assert changed(c0, c1) == set(c0), f"critic tensors never updated: {set(c0) - changed(c0, c1)}"
    assert not th.equal(model.log_ent_coef.detach(), e0)
    assert all(th.isfinite(v).all() for v in (*a1.values(), *c1.values()))

    rng = np.random.default_rng(0)
    obs, _ = env.reset(options={"scene_seed": 0})
    model.set_demos([(obs + rng.normal(0, 0.01, obs.shape).astype(np.float32), None,
                      rng.uniform(-0.5, 0.5, 12).astype(np.float32)) for _ in range(64)])
    model.critic_warmup = 10_000
    e1 = model.log_ent_coef.detach().clone()
    model.learn(32, reset_num_timesteps=False)
    a2, c2 = snapshot(model.actor), snapshot(model.critic)
    assert model._n_updates == 64
    assert not changed(a1, a2), f"the actor moved during the critic warm-up: {sorted(changed(a1, a2))}"
    assert th.equal(model.log_ent_coef.detach(), e1), "the entropy coefficient chased a frozen actor"
    assert changed(c1, c2) == set(c1), "the critic did not learn during its warm-up"

    model.critic_warmup = 0
    model.learn(32, reset_num_timesteps=False)
    a3 = snapshot(model.actor)
    assert changed(a2, a3) == set(a2), f"SAC+BC left actor tensors alone: {set(a2) - changed(a2, a3)}"
    logged = model.logger.name_to_value
    assert math.isfinite(logged["train/bc_loss"]) and math.isfinite(logged["train/actor_loss"])
    env.close()


def cli(capsys, *args) -> tuple[int, str]:
    """`harvest …` in this process (torch and SB3 are imported already): exit status, stderr."""
    from harvest.cli import main

    capsys.readouterr()
    rc = main(list(args))
    return rc, capsys.readouterr().err


def test_a_tiny_train_run_checkpoints_and_a_rerun_or_a_foreign_checkpoint_is_refused(tmp_path, capsys):
    """sim.train.train end to end, 16 steps (no demonstrations, no evaluation): the checkpoint and the
    logs; then `harvest train` refuses to overwrite the run without --resume, and refuses to resume a
    checkpoint of another architecture."""
    from sim.run_args import TrainArgs
    from sim.train import train

    args = TrainArgs.from_preset("cpu", arch="decoupled", seed=3, steps=16, demos=0, bc_steps=1, critic_warmup=0,
                                 eval_every=1000, checkpoint_every=8, n_envs=1, batch_size=16, buffer_size=1000,
                                 runs=str(tmp_path))
    run = train(args)
    assert run == tmp_path / "decoupled-cpu-relative-s3"
    for name in ("model.zip", "replay.pkl", "state.json", "arch.json", "train_args.json", "progress.csv"):
        assert (run / name).exists(), name
    assert any(p.name.startswith("events.out.tfevents") for p in run.iterdir())
    state = json.loads((run / "state.json").read_text())
    assert state["steps"] == 16 and state["buffer_saved_at"] == 16
    assert json.loads((run / "arch.json").read_text())["arch"] == "decoupled"
    assert json.loads((run / "train_args.json").read_text())["steps"] == 16
    from sim.networks import StructuredSACPolicy
    from sim.sacbc import WarmupSAC

    saved = WarmupSAC.load(run / "model.zip", device="cpu", custom_objects={"policy_class": StructuredSACPolicy})
    assert saved.num_timesteps == 16 and saved._n_updates == 16, "not one gradient step per environment step"

    env = trivial_env()  # the same observation layout ("relative")
    obs = th.as_tensor(env.reset(options={"scene_seed": 0})[0][None])
    env.close()
    with th.no_grad():
        act = saved.policy.actor.deterministic(obs)
    assert act.shape == (1, 12) and th.isfinite(act).all() and act.abs().max() <= 1.0
    # tiny settings here too, so that a refusal that fails to happen costs seconds, not a training run
    common = ["train", "--seed", "3", "--runs", str(tmp_path), "--steps", "32", "--n-envs", "1", "--buffer-size", "1000",
              "--demos", "0", "--bc-steps", "1", "--eval-every", "1000"]
    rc, err = cli(capsys, *common, "--arch", "decoupled")
    assert rc == 2 and "--resume" in err and "Traceback" not in err
    assert json.loads((run / "state.json").read_text())["steps"] == 16, "the refused run touched the checkpoint"
    other = tmp_path / "mlp-cpu-relative-s3"
    other.mkdir()
    for name in ("model.zip", "arch.json"):
        shutil.copy(run / name, other / name)
    rc, err = cli(capsys, *common, "--arch", "mlp", "--resume")
    assert rc == 2 and "decoupled" in err and "Traceback" not in err


def test_train_command_validates_its_arguments(tmp_path, capsys):
    for bad in (["--steps", "0"], ["--buffer-size", "10"], ["--threads", "0"]):
        rc, err = cli(capsys, "train", "--runs", str(tmp_path), *bad)
        assert rc == 2 and bad[0].lstrip("-").replace("-", "_") in err.replace("-", "_"), (bad, err)
    with pytest.raises(SystemExit) as exc:
        cli(capsys, "train", "--arch", "transformer", "--runs", str(tmp_path))
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert not any(tmp_path.iterdir()), "a refused command created a run folder"


def test_the_plan_expert_takes_the_straight_way_in_even_off_it():
    """The greenhouse scene's straight approach, followed from wherever the arms are: it succeeds
    with the arm lagging its commands, and after a push off the path it steers back onto it."""
    from sim.demos import PlanExpert, expert_for
    from sim.env import DualArmHarvestEnv, EnvConfig, RobustConfig
    from sim.scenebank import load_or_sample

    scenes = load_or_sample([1_000_000], tier="greenhouse")
    env = DualArmHarvestEnv(EnvConfig(tier="greenhouse", robust=RobustConfig.training()), scenes=scenes)
    for push in (0, 12):
        obs, _ = env.reset(seed=push, options={"scene_seed": 1_000_000})
        expert = expert_for(env, "plan")
        assert isinstance(expert, PlanExpert) and expert.path is not None
        rng = np.random.default_rng(push)
        for t in range(env.task.max_steps):
            a = rng.uniform(-0.3, 0.3, 12) if t < push else expert(obs)
            assert np.all(np.abs(a) <= 1.0 + 1e-6)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        assert info["is_success"], f"push {push}: {info}"
    env.close()


def test_a_run_trains_on_a_pool_of_its_tier(tmp_path):
    from sim.demos import training_env, training_seed_range
    from sim.run_args import TrainArgs

    a = TrainArgs(tier="greenhouse", scene_pool=2, seed=3)
    assert a.run_name == "decoupled-cpu-relative-greenhouse-s3" and TrainArgs().run_name == "decoupled-cpu-relative-s0"
    assert training_seed_range(a) == (0, 2) and training_seed_range(TrainArgs()) == (0, 900_000)
    env = training_env(a, robust=False)
    seen = set()
    for k in range(6):
        env.reset(seed=k)
        seen.add(env.scene.seed)
        assert env.scene.tier == "greenhouse"
    assert seen <= {0, 1}
    env.close()


def test_the_routed_recipe_trains_on_the_routed_goal_hint(tmp_path):
    """`--preset routed`: the training environment's goal hint goes round the plant (it reads the
    look's cloud), the command on the card says so, and a layout without the goal hint is refused."""
    import dataclasses

    from sim.demos import training_env
    from sim.run_args import TrainArgs, train_command
    from sim.train import train

    args = TrainArgs.from_preset("routed", tier="simple", scene_pool=0)
    env = training_env(args, robust=False)
    try:
        assert env.cfg.route and env.obs_builder.uses_obstacles
    finally:
        env.close()
    assert "--preset routed" in train_command(dataclasses.asdict(args))
    assert "--route" in train_command(dataclasses.asdict(TrainArgs.from_preset("goal", route=True)))
    with pytest.raises(ValueError, match="--route"):
        train(TrainArgs.from_preset("routed", layout="relative", demo_source="hint", runs=str(tmp_path)))
