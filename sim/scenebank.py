"""A disk cache of sampled scenes (sampling costs ~0.3 s a scene; evaluations reuse the same seeds).

Files live under `data/scenes/` (not in git), keyed by the tier, the seed range and a hash of the
samplers' source and configuration, so a changed sampler never serves stale scenes.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

from controller import reach
from sim import connect, greenhouse, plant, tiers
from sim import sampler as sampler_module
from sim.scene import SCENE_VERSION, Scene

CACHE = Path(__file__).resolve().parent.parent / "data" / "scenes"


def _key(tier: str) -> str:
    modules = [sampler_module] if tier == "simple" else [sampler_module, greenhouse, plant, connect]
    src = b"".join(Path(m.__file__).read_bytes() for m in modules) + Path(__file__).with_name("scene.py").read_bytes()
    src += Path(reach.__file__).read_bytes()  # the approach vector and IK seeds the samplers use
    cfg = asdict(sampler_module.SamplerConfig())
    if tier != "simple":
        cfg["greenhouse"] = asdict(greenhouse.CLUTTERED if tier == "cluttered" else greenhouse.GreenhouseConfig())
    blob = json.dumps(cfg, sort_keys=True).encode()
    return hashlib.sha256(src + blob + str(SCENE_VERSION).encode()).hexdigest()[:12]


def _prefix(tier: str) -> str:
    return "scenes-" if tier == "simple" else f"scenes-{tier}-"


def _cached_parts(seeds: list[int], tier: str, key: str) -> dict[int, dict]:
    """Scenes of `seeds` already in other cache files of the same tier and key (seed → dict)."""
    want, found = set(seeds), {}
    prefix = _prefix(tier)
    for f in CACHE.glob(f"{prefix}*-{key}.json"):
        parts = f.name[len(prefix):-len(f"-{key}.json")].split("-")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            continue  # another tier's file (its name carries the tier first)
        start, count = int(parts[0]), int(parts[1])
        if not want.intersection(range(start, start + count)) or want <= set(found):
            continue
        try:
            for d in json.loads(f.read_text()):
                if d["seed"] in want:
                    found[d["seed"]] = d
        except (ValueError, KeyError):
            continue  # a damaged file contributes nothing
    return found


def load_or_sample(seeds: list[int], sampler=None, progress: bool = False, tier: str = "simple") -> list[Scene]:
    """The scenes of `seeds` (contiguous) of `tier`, from the cache when present; samples and
    stores otherwise (with `sampler` if given: it must draw that tier). Scenes that other cache
    files of the tier already hold (e.g. the first 100 of 500) are reused, not sampled again."""
    tiers.check_tier(tier)
    CACHE.mkdir(parents=True, exist_ok=True)
    key = _key(tier)
    path = CACHE / f"{_prefix(tier)}{seeds[0]}-{len(seeds)}-{key}.json"
    if path.exists():
        try:
            return [Scene.from_dict(d) for d in json.loads(path.read_text())]
        except (ValueError, KeyError):
            pass  # a damaged cache file is resampled
    have = _cached_parts(seeds, tier, key)
    missing = [seed for seed in seeds if seed not in have]
    fresh: dict[int, Scene] = {}
    if missing:
        s = sampler or tiers.sampler_for(tier)
        it = missing
        if progress:
            from tqdm import tqdm

            it = tqdm(missing, desc=f"sampling {tier} scenes", unit="scene")
        fresh = {seed: s.sample(seed) for seed in it}
    scenes = [fresh[seed] if seed in fresh else Scene.from_dict(have[seed]) for seed in seeds]
    tmp = path.with_suffix(f".{os.getpid()}.tmp")  # two processes may store the same scenes at once
    tmp.write_text(json.dumps([sc.to_dict() for sc in scenes]))
    os.replace(tmp, path)
    return scenes
