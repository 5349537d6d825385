"""Localisation error on purpose, for benchmarks only (`harvest bench hil --perception-noise-mm`):
a localizer factory whose targets are offset by seeded Gaussian noise (std per axis, m), drawn
afresh for every located frame: the PERCEIVE frame and each frame target tracking takes
(`controller/tracking.py`), which can therefore average it out. `harvest eval --target-noise-mm`
draws one offset per attempt instead; a systematic error (a camera off its calibration) is what
`harvest bench hil --perturb-camera-mm --no-calibrate` measures. With a zero std the factory is
the one given, untouched; a robot's config keeps it 0."""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np


def noisy_localizer(factory: Callable, sigma_m: float, seed: int = 0) -> Callable:
    """`factory(intrinsics, cam_to_robot)` whose `locate` results carry offsets of std `sigma_m`
    on the tomato centre and on the branch grasp point (independent, per call)."""
    if sigma_m <= 0:
        return factory
    rng = np.random.default_rng(seed)

    class Noisy:
        def __init__(self, intrinsics, cam_to_robot) -> None:
            self.inner = factory(intrinsics, cam_to_robot)

        def locate(self, depth_mm, mask, *ripeness_and_pick, **kw):
            res = self.inner.locate(depth_mm, mask, *ripeness_and_pick, **kw)
            if not hasattr(res, "tomato_center"):  # NoTarget: nothing to offset
                return res
            return dataclasses.replace(res, tomato_center=res.tomato_center + rng.normal(0.0, sigma_m, 3),
                                       branch_point=res.branch_point + rng.normal(0.0, sigma_m, 3))

        def locate_on(self, *args, **kw):
            """The next fruit of a held truss, its centre offset (the hold point is where it is)."""
            res = self.inner.locate_on(*args, **kw)
            if not hasattr(res, "tomato_center"):
                return res
            return dataclasses.replace(res, tomato_center=res.tomato_center + rng.normal(0.0, sigma_m, 3))

    return Noisy
