"""Policy export: the deterministic SAC actor (tanh of the mean) → one self-contained ONNX file.

Input `obs` (batch, n) float32, output `action` (batch, 12) in [-1, 1], role-ordered; scaling to
joint deltas stays in `controller.observation`. The metadata carries the fingerprint of the
robot model and observation layout (`harvest.fingerprint`) and the training card.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import torch as th
from torch import nn

from controller.runtime import CARD_KEY, FINGERPRINT_KEY, card_path, sha256_file
from controller.signing import write_signed_card
from sim.networks import compose_residual
from sim.policies import TorchActorPolicy

OPSET = 20


class DeterministicActor(nn.Module):
    """The action the robot runs: tanh(mean), composed with the goal hint for a residual policy."""

    def __init__(self, net: nn.Module, layout: str, residual: float = 0.0) -> None:
        super().__init__()
        self.net, self.layout, self.residual = net, layout, residual

    def forward(self, obs: th.Tensor) -> th.Tensor:
        mean, _ = self.net(obs)
        return compose_residual(obs, th.tanh(mean), self.layout, self.residual)


def export_policy(src: Path, dst: Path, card: dict | None = None) -> dict:
    """Export the actor file `src` (.pt) to `dst` (.onnx) and write the card `dst.json`."""
    pol = TorchActorPolicy(src)
    model = DeterministicActor(pol.net, pol.layout, pol.residual).eval()
    example = th.zeros(2, _obs_size(pol))
    dst.parent.mkdir(parents=True, exist_ok=True)
    batch = th.export.Dim("batch", min=1, max=65536)
    th.onnx.export(model, (example,), str(dst), input_names=["obs"], output_names=["action"],
                   dynamic_shapes={"obs": {0: batch}}, opset_version=OPSET, dynamo=True, external_data=False)
    m = onnx.load(str(dst))
    fp = _fingerprint(pol)
    card = dict(card or {})
    card.update({"arch": pol.arch, "preset": pol.preset, "layout": pol.layout, "source": src.name})
    if pol.residual:
        card["residual"] = pol.residual  # the graph composes the correction with the observation's goal hint
    set_metadata(m, {FINGERPRINT_KEY: json.dumps(fp), CARD_KEY: json.dumps(card)})
    onnx.checker.check_model(m)
    onnx.save(m, str(dst))
    card["fingerprint"] = fp
    card["opset"] = OPSET
    card["sha256"] = sha256_file(dst)
    return write_signed_card(card_path(dst), card)


def _obs_size(pol: TorchActorPolicy) -> int:
    from controller.observation import get_layout

    return get_layout(pol.layout).size


def _fingerprint(pol: TorchActorPolicy) -> dict:
    from controller.observation import ObservationBuilder

    return ObservationBuilder(pol.layout).fingerprint()


def set_metadata(m: onnx.ModelProto, kv: dict[str, str]) -> None:
    keep = [p for p in m.metadata_props if p.key not in kv]
    del m.metadata_props[:]
    m.metadata_props.extend(keep)
    for k, v in kv.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v


def parity(src: Path, onnx_path: Path, observations: np.ndarray) -> dict:
    """Max |ONNX − torch| of the actions on `observations` (batched through both)."""
    from controller.runtime import OnnxPolicy

    pol = TorchActorPolicy(src)
    ort_pol = OnnxPolicy(onnx_path)
    obs = np.ascontiguousarray(observations, dtype=np.float32)
    with th.inference_mode():
        x = th.as_tensor(obs)
        ref = compose_residual(x, th.tanh(pol.net(x)[0]), pol.layout, pol.residual).numpy()
    got = np.concatenate([ort_pol.batch(obs[i: i + 4096]) for i in range(0, len(obs), 4096)])
    single = np.stack([ort_pol(o) for o in obs[:200]])
    diff = float(np.abs(got - ref).max())
    diff1 = float(np.abs(single - ref[:200]).max())
    return {"n": int(len(obs)), "max_abs_diff": max(diff, diff1), "batch_max_abs_diff": diff,
            "batch1_max_abs_diff": diff1}


def random_observations(layout: str, n: int, seed: int = 0, n_targets: int = 16) -> np.ndarray:
    """Observations of plausible scale: the features of random joints and targets (`n_targets`
    target pairs, each for a run of consecutive observations: a new target costs the `goal`
    layout an IK solve; the `obstacle` layout gets a random cloud with each)."""
    from controller.observation import ObservationBuilder
    from controller.robot_model import DEFAULT_MODEL

    rng = np.random.default_rng(seed)
    b = ObservationBuilder(layout)
    lo, hi = DEFAULT_MODEL.arm.lower, DEFAULT_MODEL.arm.upper
    k = max(1, min(n, n_targets))
    targets = []
    for _ in range(k):
        t = rng.uniform([0.3, -0.4, 0.0], [0.9, 0.4, 0.8])
        targets.append((t, t + rng.normal(0, 0.1, 3), "left" if rng.uniform() < 0.5 else "right"))
    out = np.empty((n, b.layout.size), np.float32)
    for i in range(n):
        t, br, arm = targets[i * k // n]
        if i == 0 or i * k // n != (i - 1) * k // n:
            cloud = None
            if b.needs_obstacles:  # leaves and stems scattered through the workspace
                from controller.obstacles import ObstacleCloud

                cloud = ObstacleCloud(rng.uniform([0.3, -0.6, -0.2], [1.0, 0.6, 0.9], (400, 3)))
            b.prepare(t, br, arm, obstacles=cloud)
        q = rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (2, 6)).ravel()
        out[i] = b.build(q, t, br, arm)
    return out
