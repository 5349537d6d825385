"""Which way the tomato gripper's wrist twists a held fruit off (a DETACH's `twist`; SI units).

A DETACH turns the wrist `DETACH_TURN_RAD` about the approach axis (the tool's z), about a pivot
`PIVOT_ABOVE_M` above the top of the held fruit, where its pedicel leaves it: the fruit swings up
and to one side, about 7 cm for a fruit of 7 cm. Turned one way it sweeps through the truss's
fruits on that side and can break their pedicels or lose its own grip on them; `twist_way` turns
it the way whose swing passes farthest from the truss's other fruits, as the last look saw them.
The finger pads swing with it, on either side of the fruit along the jaw axis, and reach farther
out than the fruit does: given the jaw axis, their swing is checked too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from controller.kinematics import rot_axis

#: rad: how far a DETACH turns the wrist (the end effector's datasheet; the rig's gripper turns
#: the same, `sim.truss.TWIST_RAD`)
DETACH_TURN_RAD = 1.4
#: m: the turn's pivot above the held fruit's top (where its pedicel leaves it)
PIVOT_ABOVE_M = 0.02
#: points of the swing checked, evenly along the turn
SWING_POINTS = 6
#: m: half the finger pad's thickness (along the jaw axis), height and depth (along the approach)
#: (the end effector's datasheet; the rig's pads are the same, `sim.truss.JAW_PAD_HALF`)
PAD_HALF_M = (0.004, 0.015, 0.02)
#: m: a peduncle's radius, for the pads' clearance from it (the thickest, 15 mm across)
PEDUNCLE_RADIUS_M = 0.0075
UP = np.array([0.0, 0.0, 1.0])


def swing(approach: np.ndarray, fruit: np.ndarray, radius: float, way: int) -> np.ndarray:
    """The held fruit's centre (m, robot frame) along a DETACH's turn the `way` way (+1: right
    hand about the unit `approach` axis), `SWING_POINTS` × 3, from the fruit at `fruit`, `radius`
    m, to the end of the turn."""
    a = np.asarray(approach, float) / max(float(np.linalg.norm(approach)), 1e-9)
    pivot = np.asarray(fruit, float) + UP * (radius + PIVOT_ABOVE_M)
    arm = np.asarray(fruit, float) - pivot
    return np.array([pivot + rot_axis(a, way * DETACH_TURN_RAD * s / SWING_POINTS) @ arm
                     for s in range(1, SWING_POINTS + 1)])


def pad_swing(approach: np.ndarray, jaw: np.ndarray, fruit: np.ndarray, radius: float, way: int) -> np.ndarray:
    """The finger pads along a DETACH's turn the `way` way (as `swing`), jaws closed on the fruit at
    `fruit` (m, `radius` m) across the unit `jaw` axis: `SWING_POINTS` × 6 × 3 points (m), each pad
    as three points along the approach axis, each standing for a ball of `PAD_HALF_M[1]`."""
    a = np.asarray(approach, float) / max(float(np.linalg.norm(approach)), 1e-9)
    x = np.asarray(jaw, float) / max(float(np.linalg.norm(jaw)), 1e-9)
    fruit = np.asarray(fruit, float)
    pivot = fruit + UP * (radius + PIVOT_ABOVE_M)
    off = radius + PAD_HALF_M[0]
    pads = np.array([fruit + side * off * x + depth * PAD_HALF_M[2] * a
                     for side in (1, -1) for depth in (-1, 0, 1)]) - pivot
    return np.array([pivot + pads @ rot_axis(a, way * DETACH_TURN_RAD * s / SWING_POINTS).T
                     for s in range(1, SWING_POINTS + 1)])


def clearance(path: np.ndarray, radius: float, others: Iterable[dict]) -> float:
    """The least gap (m) between the held fruit, `radius` m, along `path` (centres, m) and the
    fruits `others` ({"center", "radius"} m); inf when there are none (negative: they meet)."""
    gaps = [float(np.min(np.linalg.norm(path - np.asarray(f["center"], float), axis=1))) - radius - float(f["radius"])
            for f in others]
    return min(gaps, default=math.inf)


def twist_way(approach: np.ndarray, fruit: np.ndarray, radius: float, truss: Iterable[dict],
              jaw: np.ndarray | None = None, peduncle: np.ndarray | None = None) -> int:
    """+1 or -1: the way to turn the wrist (right hand about the `approach` axis, robot frame)
    that keeps the swing of the fruit at `fruit` (m, `radius` m), and with the `jaw` axis given
    its finger pads' too, farthest from the other fruits of `truss` ({"center", "radius"} m; the
    held one, within half its radius, is left out) and from the `peduncle` points (N × 3, m, as
    the look saw them; a pad pushing the peduncle swings the whole truss); +1 when both ways are
    as clear."""
    fruit = np.asarray(fruit, float)
    others = [f for f in truss if float(np.linalg.norm(np.asarray(f["center"], float) - fruit)) > radius / 2]
    stem = [] if peduncle is None or jaw is None else \
        [{"center": c, "radius": PEDUNCLE_RADIUS_M} for c in np.asarray(peduncle, float).reshape(-1, 3)]
    if not others and not stem:
        return 1

    def gap(way: int) -> float:
        g = clearance(swing(approach, fruit, radius, way), radius, others)
        if jaw is not None:
            g = min(g, clearance(pad_swing(approach, jaw, fruit, radius, way).reshape(-1, 3), PAD_HALF_M[1],
                                 others + stem))
        return g

    plus, minus = gap(1), gap(-1)
    return -1 if minus > plus else 1
