"""A disk cache of sampled scenes (sampling costs ~0.3 s a scene; evaluations reuse the same seeds).

Files live under `data/scenes/` (not in git), keyed by the seed range and a hash of the sampler's
source and configuration, so a changed sampler never serves stale scenes.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

from sim import sampler as sampler_module
from sim.scene import SCENE_VERSION, Scene

CACHE = Path(__file__).resolve().parent.parent / "data" / "scenes"


def _key() -> str:
    src = Path(sampler_module.__file__).read_bytes() + Path(__file__).with_name("scene.py").read_bytes()
    cfg = json.dumps(asdict(sampler_module.SamplerConfig()), sort_keys=True).encode()
    return hashlib.sha256(src + cfg + str(SCENE_VERSION).encode()).hexdigest()[:12]


def load_or_sample(seeds: list[int], sampler=None, progress: bool = False) -> list[Scene]:
    """The scenes of `seeds` (contiguous), from the cache when present; samples and stores otherwise."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"scenes-{seeds[0]}-{len(seeds)}-{_key()}.json"
    if path.exists():
        try:
            return [Scene.from_dict(d) for d in json.loads(path.read_text())]
        except (ValueError, KeyError):
            pass  # a damaged cache file is resampled
    s = sampler or sampler_module.SceneSampler()
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="sampling scenes", unit="scene")
    scenes = [s.sample(seed) for seed in it]
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps([sc.to_dict() for sc in scenes]))
    os.replace(tmp, path)
    return scenes
