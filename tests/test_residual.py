"""Residual policies: the actor learns a correction on the observation's goal hint. The environment,
the saved actor and the exported ONNX graph compose it the same way, and no correction is the
goal-hint controller itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from controller.expert import hint_policy
from sim.env import DualArmHarvestEnv, EnvConfig
from sim.networks import PRESETS, build_actor_net, compose_residual
from sim.policies import TorchActorPolicy, save_actor

LAYOUT = "goal"


def zero_correction_net():
    net = build_actor_net("mlp", LAYOUT, PRESETS["cpu"])
    with th.no_grad():
        for p in net.parameters():
            p.zero_()
    return net


def test_the_composed_action_is_the_goal_hint_plus_the_scaled_correction_clipped():
    from controller.observation import get_layout

    idx = get_layout(LAYOUT).expert_indices("goal")
    obs = th.zeros(1, get_layout(LAYOUT).size)
    obs[0, idx] = th.linspace(-0.9, 0.9, 12)
    corr = th.full((1, 12), 0.5)
    out = compose_residual(obs, corr, LAYOUT, 0.4)
    assert th.allclose(out, th.clamp(th.linspace(-0.9, 0.9, 12) + 0.2, -1, 1)[None])
    assert compose_residual(obs, corr, LAYOUT, 0.0) is corr  # a plain policy


def test_no_correction_steps_the_environment_like_the_goal_hint_controller():
    a = DualArmHarvestEnv(EnvConfig(layout=LAYOUT, residual=0.5))
    b = DualArmHarvestEnv(EnvConfig(layout=LAYOUT))
    teacher = hint_policy(LAYOUT, "goal")
    oa, _ = a.reset(options={"scene_seed": 1000000})
    ob, _ = b.reset(options={"scene_seed": 1000000})
    for _ in range(40):
        oa, ra, *_ = a.step(np.zeros(12))
        ob, rb, *_ = b.step(teacher(ob))
    assert np.allclose(a.q, b.q) and np.allclose(oa, ob) and ra == pytest.approx(rb)
    with pytest.raises(ValueError, match="residual"):
        DualArmHarvestEnv(EnvConfig(layout=LAYOUT, residual=-0.1))
    a.close()
    b.close()


def test_a_saved_and_exported_residual_actor_runs_the_goal_hint_when_it_corrects_nothing(tmp_path):
    from controller.runtime import OnnxPolicy
    from export.policy import export_policy, parity, random_observations

    pt = tmp_path / "policy-mlp.pt"
    save_actor(zero_correction_net(), pt, "mlp", LAYOUT, "cpu", residual=0.5)
    pol = TorchActorPolicy(pt)
    assert pol.residual == 0.5
    teacher = hint_policy(LAYOUT, "goal")
    obs = random_observations(LAYOUT, 20, seed=3)
    assert np.allclose(np.stack([pol(o) for o in obs]), np.stack([np.clip(teacher(o), -1, 1) for o in obs]), atol=1e-6)
    onnx_path = tmp_path / "policy-mlp.onnx"
    card = export_policy(pt, onnx_path, {"trained": "test"})  # signed with the tests' throw-away key
    assert card["residual"] == 0.5
    ort = OnnxPolicy(onnx_path)
    assert np.allclose(np.stack([ort(o) for o in obs]), np.stack([pol(o) for o in obs]), atol=1e-5)
    assert parity(pt, onnx_path, obs)["max_abs_diff"] < 1e-5  # the check `harvest export` writes into the card
