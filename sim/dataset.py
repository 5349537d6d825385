"""Labelled synthetic RGB-D frames (background / tomato / branch) rendered from sampled scenes.

One frame per scene seed. Each frame randomises, from its own seed: tomato ripeness and colour,
branch colour (green to brown), textures (procedural mottling on tomato, branch, leaves, ground and
backdrop), occluding leaves between camera and fruit, clutter stems, the backdrop (a textured wall
at 1.2-2.5 m or nothing), light direction / colour / ambient / diffuse / specular / shadows,
the camera pose (eye ±3-5 cm, look-at ±6 cm), the arms' pose near home, and the camera's own
effects (sim/sensor_noise.py: depth noise growing with z², edge holes, missing returns; exposure,
white balance, noise, blur).

Layout of a split directory (`harvest dataset --split S --count N --out DIR`):
  DIR/S/color/<seed>.png   RGB (8-bit PNG)
  DIR/S/depth/<seed>.png   depth, 16-bit PNG, millimetres, 0 = no return
  DIR/S/mask/<seed>.png    class per pixel: 0 background, 1 tomato, 2 branch
  DIR/S/instances/<seed>.png  one id per fruit (and the peduncle) per pixel, 0 background; the
                           record's `instances` gives each id's part, class and ripeness
  DIR/S/frames.jsonl       one JSON line per frame: files, seed, intrinsics, cam_to_robot (4x4,
                           camera (OpenCV axes) → robot frame, m), truth (tomato centre/radius,
                           branch grasp point and axis, m), appearance
  DIR/S/index.json         split, seed range, classes, count, complete
Interrupted runs resume: frames already listed in frames.jsonl are kept and skipped.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from controller.camera_model import project
from controller.classes import CLASSES, RIPENESS_OF
from controller.seeds import split_range
from sim.camera import DEFAULT_EYE, DEFAULT_TARGET, CameraConfig, Frame, depth_to_mm16, render
from sim.sensor_noise import camera_colour, noisy_depth
from sim.tiers import sampler_for
from sim.world import HarvestWorld

INDEX_VERSION = 1
N_TEXTURES = 10


@dataclass
class Sample:
    """A rendered, noise-corrupted frame and what is really there (robot frame, m)."""

    seed: int
    frame: Frame  # rgb and depth as the camera delivers them; mask = ground truth
    truth: dict
    appearance: dict


def _textures(rng: np.random.Generator, folder: Path) -> list[Path]:
    """Grey mottled textures (value 0.55-1.0), multiplied by a colour when applied."""
    paths = []
    for i in range(N_TEXTURES):
        size = 128
        acc = np.zeros((size, size), np.float32)
        for cell, amp in ((32, 1.0), (8, 0.5), (2, 0.25)):
            small = rng.standard_normal((size // cell + 1, size // cell + 1)).astype(np.float32)
            acc += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
        acc = (acc - acc.min()) / max(float(acc.max() - acc.min()), 1e-6)
        lo = float(rng.uniform(0.45, 0.8))
        img = ((lo + (1 - lo) * acc) * 255).astype(np.uint8)
        path = folder / f"tex{i}.png"
        cv2.imwrite(str(path), np.dstack([img] * 3))
        paths.append(path)
    return paths


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float, float]:
    px = cv2.cvtColor(np.uint8([[[h / 2, s * 255, v * 255]]]), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return (float(px[0]), float(px[1]), float(px[2]), 1.0)


def _tomato_colour(rng: np.random.Generator) -> tuple[str, tuple]:
    r = rng.uniform()
    if r < 0.55:
        return "ripe", _ripeness_colour(rng, "ripe")
    if r < 0.75:
        return "turning", _ripeness_colour(rng, "turning")
    return "unripe", _ripeness_colour(rng, "green")


def _ripeness_colour(rng: np.random.Generator, ripeness: str) -> tuple:
    """A fruit colour of one ripeness stage (controller.classes.RIPENESS or a scene's own name)."""
    stage = RIPENESS_OF.get(ripeness, ripeness)
    if stage == "ripe":
        return _hsv((rng.uniform(-8, 12)) % 360, rng.uniform(0.7, 0.97), rng.uniform(0.45, 0.95))
    if stage == "turning":
        return _hsv(rng.uniform(12, 45), rng.uniform(0.55, 0.95), rng.uniform(0.55, 0.95))
    return _hsv(rng.uniform(55, 105), rng.uniform(0.35, 0.85), rng.uniform(0.35, 0.85))


def _palette_ripeness(rgba) -> str:
    """The ripeness of a fruit coloured by sim.plant's palettes (neighbours' fruits carry only a colour)."""
    r, g, _ = rgba[:3]
    return "ripe" if g < 0.25 else ("turning" if r > 0.7 else "green")


def _branch_colour(rng: np.random.Generator) -> tuple[str, tuple]:
    if rng.uniform() < 0.65:
        return "green", _hsv(rng.uniform(75, 125), rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.7))
    return "brown", _hsv(rng.uniform(20, 45), rng.uniform(0.35, 0.7), rng.uniform(0.25, 0.55))


def _leaf_colour(rng: np.random.Generator) -> tuple:
    return _hsv(rng.uniform(70, 130), rng.uniform(0.4, 0.85), rng.uniform(0.25, 0.75))


def _quat_axis_angle(axis: np.ndarray, angle: float) -> tuple[float, float, float, float]:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    s = math.sin(angle / 2)
    return (float(a[0] * s), float(a[1] * s), float(a[2] * s), math.cos(angle / 2))


class FrameRenderer:
    """Renders `Sample`s by seed; one PyBullet world and one texture set reused for every frame."""

    def __init__(self, tier: str = "simple") -> None:
        self.world = HarvestWorld()
        self.tier = tier
        self.sampler = sampler_for(tier, world=self.world)
        self._tmp = tempfile.TemporaryDirectory(prefix="harvest-tex-")
        tex_paths = _textures(np.random.default_rng(2024), Path(self._tmp.name))
        self.textures = [self.world.load_texture(p) for p in tex_paths]

    def close(self) -> None:
        self.world.close()
        self._tmp.cleanup()

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _tex(self, rng: np.random.Generator) -> int:
        return self.textures[int(rng.integers(len(self.textures)))]

    def render(self, seed: int, randomise: bool = True) -> Sample:
        """The frame of scene `seed`. `randomise=False` gives the plain simulator look (no noise)."""
        w = self.world
        scene = self.sampler.candidate(seed)
        self.fruit_ripeness: dict[str, str] = {}
        rng = np.random.default_rng([int(seed), 77])
        app: dict = {}
        ripeness, t_rgba = _tomato_colour(rng) if randomise else ("ripe", (0.85, 0.1, 0.05, 1))
        b_kind, b_rgba = _branch_colour(rng) if randomise else ("green", (0.3, 0.55, 0.2, 1))
        w.load_scene(scene, tomato_rgba=t_rgba, branch_rgba=b_rgba)
        if scene.truss is not None:  # a greenhouse plant carries its own colours (ripeness is the truth)
            t = scene.truss
            ripeness, t_rgba = t.fruits[t.target].ripeness, t.fruits[t.target].rgba
        q = w.model.home_dual()
        cam = CameraConfig()
        light: dict = {}
        if randomise:
            app.update(tomato=ripeness, branch=b_kind)
            q = q + rng.normal(0.0, 0.05, size=12)
            for name in ("tomato", "branch"):
                if rng.uniform() < 0.7:
                    w.set_texture(name, self._tex(rng), t_rgba if name == "tomato" else b_rgba)
            for name in w.part_names("plant") if scene.truss is None else []:
                if "leaf" in name or "stem" in name:
                    w.set_rgba(name, _leaf_colour(rng))
                    if rng.uniform() < 0.6:
                        w.set_texture(name, self._tex(rng), _leaf_colour(rng))
            if scene.truss is not None:
                self._greenhouse_look(rng, scene)
            ground = _hsv(rng.uniform(0, 360), rng.uniform(0.0, 0.5), rng.uniform(0.2, 0.9))
            w.set_texture("ground", self._tex(rng), ground)
            eye = np.array(DEFAULT_EYE) + rng.uniform(-1, 1, 3) * np.array([0.03, 0.05, 0.03])
            target = np.array(DEFAULT_TARGET) + rng.uniform(-0.06, 0.06, 3)
            cam = CameraConfig(eye=tuple(eye), target=tuple(target))
            if scene.truss is None:  # the greenhouse world has its own leaves, neighbours and rows
                self._clutter(rng, scene, eye, app)
            direction = rng.normal(size=3)
            direction[2] = abs(direction[2]) + 0.3
            light = dict(light_direction=tuple(direction), shadow=bool(rng.uniform() < 0.6),
                         light_color=tuple(rng.uniform(0.8, 1.0, 3)), ambient=float(rng.uniform(0.3, 0.8)),
                         diffuse=float(rng.uniform(0.3, 0.8)), specular=float(rng.uniform(0.0, 0.5)))
            app["light"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in light.items()}
        w.set_joints(q)
        frame = render(w, cam, **light)
        if randomise:
            frame.depth = noisy_depth(frame.depth, rng)
            frame.rgb = camera_colour(frame.rgb, rng)
        truth = {
            "tomato_center": list(scene.tomato_center), "tomato_radius": scene.tomato_radius,
            "branch_point": list(scene.branch_point), "branch_axis": scene.branch_axis.tolist(),
            "branch_radius": scene.branch_radius, "tomato_arm": scene.tomato_arm,
            "tomato_distance": float(np.linalg.norm(np.subtract(scene.tomato_center, cam.eye))),
            "tier": scene.tier,
        }
        if scene.truss is not None:
            truth["fruits"] = [{"center": list(f.center), "radius": f.radius, "ripeness": f.ripeness}
                               for f in scene.truss.fruits]
            truth["target"] = scene.truss.target
            # the peduncle's straight grasp segment, from the bend below the junction down to the
            # first fruit's knuckle (m): where a branch gripper may close
            truth["grasp_segment"] = [list(scene.truss.peduncle[1]), list(scene.truss.peduncle[2])]
        truth["instances"] = self._instance_table(frame, scene, ripeness)
        return Sample(seed=int(seed), frame=frame, truth=truth, appearance=app)

    def _greenhouse_look(self, rng: np.random.Generator, scene) -> None:
        """Randomise a greenhouse plant's look: every fruit recoloured within its own ripeness stage
        (and textured on 60 %), the leaves, stems and peduncle tinted; the ripeness stays the truth."""
        w = self.world
        t = scene.truss
        fruits = {"tomato": t.fruits[t.target].ripeness}
        fruits.update({f"truss.fruit{i}": f.ripeness for i, f in enumerate(t.fruits) if i != t.target})
        colours = {o.name: o.rgba for o in scene.obstacles if o.kind == "fruit"}
        fruits.update({n: _palette_ripeness(colours[n[len("plant."):]]) for n in w.part_names("fruit")
                       if n.startswith("plant.") and n[len("plant."):] in colours})
        self.fruit_ripeness = {n: RIPENESS_OF.get(r, r) for n, r in fruits.items()}
        for name, ripe in fruits.items():
            rgba = _ripeness_colour(rng, ripe)
            w.set_rgba(name, rgba)
            if rng.uniform() < 0.6:
                w.set_texture(name, self._tex(rng), rgba)
        w.set_rgba("branch", _branch_colour(rng)[1])
        for name in w.part_names("plant"):  # compound bodies of leaves, stems, pipes
            if rng.uniform() < 0.7:
                w.set_rgba(name, _leaf_colour(rng))

    def _instance_table(self, frame: Frame, scene, ripeness: str) -> dict:
        """id → part, class and ripeness (fruits) of the frame's instance map."""
        table = {}
        for k, name in frame.instance_names.items():
            if name == "branch":
                table[str(k)] = {"part": name, "class": "branch"}
            else:
                r = fruit_ripeness_default(name, scene, self.fruit_ripeness, ripeness)
                table[str(k)] = {"part": name, "class": "tomato", "ripeness": r}
        return table

    def _clutter(self, rng: np.random.Generator, scene, eye: np.ndarray, app: dict) -> None:
        w = self.world
        tomato = np.array(scene.tomato_center)
        n_occ = int(rng.choice([0, 1, 1, 2, 3]))
        for i in range(n_occ):  # leaves between the camera and the fruit, covering part of it
            ray = tomato - eye
            along = rng.uniform(0.35, 0.8)
            side = np.cross(ray, [0, 0, 1.0])
            side /= np.linalg.norm(side)
            off = side * rng.uniform(-1, 1) * scene.tomato_radius * 2.2 + np.array([0, 0, rng.uniform(-1, 1)]) * 0.06
            pos = eye + along * ray + off
            half = (float(rng.uniform(0.03, 0.07)), float(rng.uniform(0.015, 0.035)), 0.0015)
            quat = _quat_axis_angle(rng.normal(size=3), float(rng.uniform(0, math.pi)))
            w.add_decor(f"occluder{i}", "box", half, tuple(pos), quat, _leaf_colour(rng))
            if rng.uniform() < 0.6:
                w.set_texture(f"decor.occluder{i}", self._tex(rng), _leaf_colour(rng))
        for i in range(int(rng.integers(0, 4))):  # other stems and leaves further back
            pos = tomato + np.array([rng.uniform(0.1, 0.6), rng.uniform(-0.5, 0.5), 0.0])
            pos[2] = 0.5
            w.add_decor(f"stem{i}", "cylinder", (float(rng.uniform(0.006, 0.015)), 1.6), tuple(pos),
                        rgba=_leaf_colour(rng))
        app["occluders"] = n_occ
        if rng.uniform() < 0.8:  # a backdrop (greenhouse wall, film, other rows)
            x = float(tomato[0] + rng.uniform(0.5, 1.8))
            colour = _hsv(rng.uniform(0, 360), rng.uniform(0.0, 0.6), rng.uniform(0.3, 1.0))
            w.add_decor("backdrop", "box", (0.01, 3.0, 2.0), (x, 0.0, 0.8), rgba=colour)
            w.set_texture("decor.backdrop", self._tex(rng), colour)
            app["backdrop_x"] = x


def fruit_ripeness_default(name: str, scene, known: dict, target_ripeness: str) -> str:
    """The ripeness stage (controller.classes.RIPENESS) of the fruit body `name` of a rendered scene."""
    if name in known:
        return known[name]
    if scene.truss is not None:
        t = scene.truss
        if name == "tomato":
            return RIPENESS_OF.get(t.fruits[t.target].ripeness, "ripe")
        if name.startswith("truss.fruit"):
            return RIPENESS_OF.get(t.fruits[int(name[len("truss.fruit"):])].ripeness, "ripe")
    return RIPENESS_OF.get(target_ripeness, target_ripeness) if name == "tomato" else "ripe"


def visible_fraction(sample: Sample) -> float:
    """Share of the tomato's projected disk that the mask labels tomato (occlusion measure)."""
    f, t = sample.frame, sample.truth
    uv, z = project(np.array([t["tomato_center"]]), f.intrinsics, f.cam_to_robot)
    rad = f.intrinsics.fx * t["tomato_radius"] / z[0]
    h, w = f.mask.shape
    vs, us = np.ogrid[0:h, 0:w]
    disk = (us - uv[0, 0]) ** 2 + (vs - uv[0, 1]) ** 2 <= rad**2
    return float((f.mask[disk] == 1).mean()) if disk.any() else 0.0


def write_split(split: str, count: int, out: Path, start: int | None = None, progress: bool = True,
                tier: str = "simple") -> dict:
    """Render `count` frames of `split` of scene tier `tier` into out/split (resuming); returns the
    index dict. A folder holds one tier: resuming with another is refused."""
    lo, hi = split_range(split)
    start = lo if start is None else start
    if not (lo <= start and start + count <= hi):
        raise ValueError(f"seeds {start}..{start + count - 1} leave the {split} range {lo}..{hi - 1}")
    root = out / split
    for sub in ("color", "depth", "mask", "instances"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    lines = root / "frames.jsonl"
    tier_file = root / "tier"
    if tier_file.exists() and tier_file.read_text().strip() != tier:
        raise ValueError(f"{root} holds {tier_file.read_text().strip()} frames, not {tier}: use another --out")
    tier_file.write_text(tier + "\n")
    done = set()
    if lines.exists():
        for line in lines.read_text().splitlines():
            try:
                done.add(int(json.loads(line)["seed"]))
            except (ValueError, KeyError, TypeError):
                continue  # a line cut by a crash: its frame is rendered again
    todo = [s for s in range(start, start + count) if s not in done]
    from tqdm import tqdm

    with FrameRenderer(tier) as r, lines.open("a") as f:
        for seed in tqdm(todo, desc=f"render {split}", unit="frame", disable=not progress, mininterval=5):
            s = r.render(seed)
            files = {k: f"{k}/{seed}.png" for k in ("color", "depth", "mask", "instances")}
            cv2.imwrite(str(root / files["color"]), cv2.cvtColor(s.frame.rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(root / files["depth"]), depth_to_mm16(s.frame.depth))
            cv2.imwrite(str(root / files["mask"]), s.frame.mask)
            cv2.imwrite(str(root / files["instances"]), s.frame.instances)
            rec = {"seed": seed, "files": files, "intrinsics": s.frame.intrinsics.as_dict(),
                   "cam_to_robot": s.frame.cam_to_robot.tolist(), "truth": s.truth, "appearance": s.appearance,
                   "pixels": {c: int((s.frame.mask == k).sum()) for k, c in enumerate(CLASSES)}}
            f.write(json.dumps(rec) + "\n")
            f.flush()
    index = {"version": INDEX_VERSION, "split": split, "tier": tier, "seeds": [start, start + count], "count": count,
             "classes": dict(enumerate(CLASSES)), "depth_unit": "mm", "complete": True,
             "frames": "frames.jsonl", "layout": "color/<seed>.png, depth/<seed>.png (uint16 mm), mask/<seed>.png"}
    tmp = root / "index.json.tmp"
    tmp.write_text(json.dumps(index, indent=2))
    os.replace(tmp, root / "index.json")
    return index


def read_index(root: Path) -> list[dict]:
    """The frame records of a split directory; raises ValueError on a missing or malformed index."""
    root = Path(root)
    path = root / "frames.jsonl"
    if not path.exists():
        raise ValueError(f"{root} has no frames.jsonl (render it with `harvest dataset`)")
    frames = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
            files = rec["files"]
            if not all(isinstance(files[k], str) and ".." not in files[k] for k in ("color", "depth", "mask")):
                raise ValueError("bad file names")
            if isinstance(rec["seed"], bool) or not isinstance(rec["seed"], int) or rec["seed"] < 0:
                raise ValueError(f"seed {rec['seed']!r} is not a scene seed")
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}:{n}: malformed frame record ({exc})") from None
        frames.append(rec)
    return frames
