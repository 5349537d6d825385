"""Shared fixtures: one PyBullet world and sampler per test session (building them costs ~0.1 s)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def sampler():
    from sim.sampler import SceneSampler

    s = SceneSampler()
    yield s
    s.world.close()


@pytest.fixture(scope="session")
def world(sampler):
    return sampler.world
