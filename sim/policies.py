"""Loading policies by name or path: shipped actors (models/*.pt), SB3 checkpoints (.zip).

A shipped actor file is verified against the SHA-256 in its card (models/<name>.json) and its
fingerprint against the current robot model and observation layout; a mismatch is refused.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np
import torch as th

from controller.observation import ObservationBuilder
from controller.runtime import card_path, verify_card
from sim import MODELS
from sim.networks import PRESETS, build_actor_net, compose_residual

th.set_num_threads(1)  # batch-1 inference: one thread is fastest and leaves the other core to the simulator
SHIPPED = {"decoupled": "policy-decoupled", "mlp": "policy-mlp"}


def save_actor(net, path: Path, arch: str, layout: str, preset: str, extra: dict | None = None,
               residual: float = 0.0) -> None:
    """Write only what inference needs: the mean/log-std network (`actor.net`), its config and fingerprint
    (`residual`: the scale of a residual policy's correction on the goal hint)."""
    blob = {
        "arch": arch, "layout": layout, "preset": preset, "residual": float(residual),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "fingerprint": ObservationBuilder(layout).fingerprint(),
        "extra": extra or {},
    }
    th.save(blob, path)


class TorchActorPolicy:
    """obs (n,) float32 → deterministic action tanh(mean) (12,), from a saved actor file or a
    training checkpoint; a residual policy's action is its correction composed with the goal hint
    (`sim.networks.compose_residual`). Neither file is unpickled: tensors and plain data only."""

    def __init__(self, path: Path) -> None:
        try:
            blob = th.load(path, map_location="cpu", weights_only=True)  # tensors and plain data only: never run a pickle
        except Exception as exc:  # pickle and zip errors of a file that is not a saved actor
            raise ValueError(f"{path} is not a policy actor file ({type(exc).__name__})") from None
        if not isinstance(blob, dict) or "state_dict" not in blob or "arch" not in blob:
            raise ValueError(f"{path} is not a policy actor file")
        want = ObservationBuilder(blob["layout"]).fingerprint()
        if blob.get("fingerprint") != want:
            raise ValueError(f"{path} was trained against another robot model or observation layout; refusing it")
        self._build(path, blob["arch"], blob["layout"], blob["preset"], blob["state_dict"], blob.get("residual", 0.0))

    def _build(self, path: Path, arch: str, layout: str, preset: str, state_dict: dict, residual=0.0) -> None:
        if arch not in ("decoupled", "mlp") or preset not in PRESETS:
            raise ValueError(f"{path}: unknown network {arch!r}/{preset!r}")
        if not isinstance(residual, (int, float)) or not 0.0 <= residual <= 1.0:
            raise ValueError(f"{path}: residual scale {residual!r} is not in [0, 1]")
        self.arch, self.layout, self.preset, self.residual = arch, layout, preset, float(residual)
        try:
            self.net = build_actor_net(arch, layout, PRESETS[preset])
            self.net.load_state_dict(state_dict)
        except (RuntimeError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: weights do not fit a {arch}/{preset} network ({exc})") from None
        self.net.eval()

    @classmethod
    def from_checkpoint(cls, path: Path) -> "TorchActorPolicy":
        """The actor of an SB3 SAC checkpoint (`model.zip`, `best.zip`) of this project, read from
        its plain JSON and its weights only: SB3's own loader would unpickle parts of the file."""
        path = Path(path)
        try:
            with zipfile.ZipFile(path) as z:
                data = json.loads(z.read("data").decode())
                with z.open("policy.pth") as f:
                    weights = th.load(io.BytesIO(f.read()), map_location="cpu", weights_only=True)
        except (zipfile.BadZipFile, KeyError, OSError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{path} is not a SAC checkpoint of this project ({type(exc).__name__})") from None
        kw = data.get("policy_kwargs") if isinstance(data, dict) else None
        if not isinstance(kw, dict) or not {"arch", "layout", "preset"} <= set(kw) or ":serialized:" in kw:
            raise ValueError(f"{path} holds a policy of another architecture")
        if not isinstance(weights, dict):
            raise ValueError(f"{path}: policy.pth holds no state dict")
        self = cls.__new__(cls)
        prefix = "actor.net."
        self._build(path, kw["arch"], kw["layout"], kw["preset"],
                    {k[len(prefix):]: v for k, v in weights.items() if k.startswith(prefix)}, kw.get("residual", 0.0))
        return self

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        with th.inference_mode():
            x = th.as_tensor(np.asarray(obs, np.float32)[None])
            mean, _ = self.net(x)
            return compose_residual(x, th.tanh(mean), self.layout, self.residual)[0].numpy()


#: the scripted controllers by name: (observation layout, hint it follows, description)
SCRIPTED = {
    "hint": ("relative", "hint", "ik-hint scripted controller (follows the observation's ik_hint)"),
    "goal-hint": ("goal", "goal", "goal-hint scripted controller (joint line to the pre-grasp, then the ik_hint)"),
}


def load_policy(spec: str) -> tuple[Callable[[np.ndarray], np.ndarray], str, str]:
    """`decoupled`, `mlp`, `hint` (the scripted IK-hint controller), `goal-hint` (the scripted
    two-legged approach, controller.pregrasp), or a path to .pt / .zip / .onnx."""
    if spec in SCRIPTED:
        from controller.expert import hint_policy

        layout, source, what = SCRIPTED[spec]
        return hint_policy(layout, source), layout, what
    if spec in SHIPPED:
        path = MODELS / f"{SHIPPED[spec]}.pt"
        if not path.exists():
            raise FileNotFoundError(f"the shipped {spec} policy {path} is missing")
        verify_card(path)
        pol = TorchActorPolicy(path)
        return pol, pol.layout, f"{spec} ({path.name})"
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"no policy at {spec} (expected decoupled, mlp or a .pt/.zip/.onnx path)")
    if path.suffix == ".pt":
        if card_path(path).exists():
            verify_card(path)
        pol = TorchActorPolicy(path)
        return pol, pol.layout, str(path)
    if path.suffix == ".zip":
        pol = TorchActorPolicy.from_checkpoint(path)
        return pol, pol.layout, str(path)
    if path.suffix == ".onnx":
        from controller.runtime import OnnxPolicy

        pol = OnnxPolicy(path)
        return pol, pol.layout, str(path)
    raise ValueError(f"unknown policy file type {path.suffix!r} (expected .pt, .zip or .onnx)")
