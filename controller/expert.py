"""The scripted IK-hint expert: the baseline controller, the teacher of training, and the close-in.

The observation carries, for each arm, a damped least-squares joint step towards its target in
action units (`ObservationBuilder.ik_hint`). Following it is a complete (if myopic) controller.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from controller.observation import ObservationBuilder, get_layout

Policy = Callable[[np.ndarray], np.ndarray]  # observation (n,) float32 → role-ordered action (12,) in [-1, 1]


class ScriptedPolicy:
    """A scripted controller that follows one of the observation's hints; `layout` names the
    observation it reads (as a loaded model's does)."""

    def __init__(self, layout: str, source: str) -> None:
        self.layout, self.source = layout, source
        self._idx = get_layout(layout).expert_indices(source)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs)[self._idx]


def hint_policy(layout: str = "relative", source: str = "hint") -> Policy:
    """The policy that follows the observation's IK hint, or with `source="goal"` its goal hint
    (`controller.pregrasp.GoalHint`), role order, action units."""
    return ScriptedPolicy(layout, source)


def close_in_action(builder: ObservationBuilder, q12: np.ndarray, targets: dict[str, np.ndarray],
                    radius: float | dict[str, float]) -> tuple[np.ndarray, bool]:
    """The close-in step after the policy's arrival: the IK hint (action units, *model* order) for
    each arm still farther than `radius` (m; or per arm, "left"/"right") from its target, zero for
    an arm already there.
    `targets` maps "left"/"right" to a point (m, robot frame). Returns (action, both_inside)."""
    a, inside = np.zeros(12), True
    for k, arm in enumerate(("left", "right")):
        q6 = np.asarray(q12[6 * k: 6 * k + 6], dtype=float)
        r = radius[arm] if isinstance(radius, dict) else radius
        if np.linalg.norm(builder.kin.tcp(arm, q6)[:3, 3] - targets[arm]) > r:
            a[6 * k: 6 * k + 6] = builder.ik_hint(arm, q6, targets[arm])
            inside = False
    return a, inside
