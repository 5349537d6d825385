"""The PyBullet harvesting world: the only module that talks to PyBullet.

It owns one PyBullet client (DIRECT), builds both arms from the controller's robot model, the
base plate, the ground and a scene's plant, and answers kinematic queries: set joints, link
poses, named collision pairs, camera images. Bodies are known by name; no ids leave here.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

from controller.classes import CLASS_BRANCH, CLASS_TOMATO
from controller.robot_model import ARM_NAMES, DEFAULT_MODEL, DualArmModel
from sim.geometry import quat_from_z
from sim.scene import Obstacle, Scene
from sim.urdf import LINK_NAMES, arm_urdf


@contextlib.contextmanager
def _quiet_c_output():
    """Silence what PyBullet's C code prints to fds 1 and 2 (build time, argv[0]=, warnings)."""
    saved = []
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):
            saved.append((fd, os.dup(fd)))
            os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass
    try:
        yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


with _quiet_c_output():
    import pybullet
    from pybullet_utils.bullet_client import BulletClient


@dataclass(frozen=True)
class Contact:
    """One colliding pair: `a` is an arm part ("left.link3"), `b` the other part, `kind` the pair class."""

    a: str
    b: str
    kind: str  # arm-arm, arm-plant, arm-fruit (another fruit of the truss), arm-base, arm-ground, arm-tomato, arm-branch
    distance: float  # m, negative = penetration


def leaflet_mesh(half_length: float, half_width: float, camber: float, n: int = 6) -> tuple[list, list]:
    """A leaflet blade in its local frame (m): an ellipse in x-y, midrib along x, the edges raised
    by `camber` (a shallow V); both faces, so it renders from either side. Returns (vertices, indices)."""
    verts = [[0.0, 0.0, 0.0]]
    for k in range(2 * n):
        a = math.pi * k / n
        x, y = half_length * math.cos(a), half_width * math.sin(a)
        verts.append([x, y, camber * abs(math.sin(a))])
    idx: list[int] = []
    m = 2 * n
    for k in range(m):
        i, j = 1 + k, 1 + (k + 1) % m
        idx += [0, i, j, 0, j, i]
    return verts, idx


MAX_LINKS = 120  # parts per compound body (PyBullet allows 127 links)
#: the parts of the target truss either tool may touch in truss mode (`tool_touches_truss`):
#: its fruits (the scene's target is "tomato"), their pedicels and the peduncle ("branch")
TRUSS_PARTS = ("truss.fruit", "plant.truss.pedicel")
TRUSS_BODIES = ("tomato", "branch")
ARM_GROUP, STATIC_GROUP = 1, 2  # collision filter groups: the arms (PyBullet's default) and a plant's parts


class HarvestWorld:
    """Both arms, plate, ground and (after `load_scene`) one plant, in a DIRECT PyBullet client."""

    def __init__(self, model: DualArmModel = DEFAULT_MODEL, visual: bool = True) -> None:
        """`visual=False`: a world for collision queries only (sampling, training): a greenhouse
        plant's parts get no visual shapes and the parts only the camera sees are left out."""
        self.model = model
        self.visual = visual
        with _quiet_c_output():
            self._p = BulletClient(connection_mode=pybullet.DIRECT)
        self._p.setPhysicsEngineParameter(enableFileCaching=0)
        self._bodies: dict[str, int] = {}
        self._names: dict[int, str] = {}
        self._link_names: dict[int, list[str]] = {}  # compound bodies: the part name of each link
        self._peduncle_links: dict[int, list[int]] = {}  # compound bodies: links that are a peduncle
        self._scene_bodies: list[str] = []
        self._kinds: dict[str, str] = {}
        #: either arm's tool may touch every part of the target truss, not only its own target (a
        #: whole truss is harvested: each fruit is a target in turn, and the controller, not the
        #: scene, chooses fruit by fruit which arm picks and which holds; what the jaws do to the
        #: truss is `sim.truss`'s to simulate: a fruit knocked off counts as dropped; the rig's
        #: `--truss` mode)
        self.tool_touches_truss = False
        self._arm_joint_ids = list(range(6))
        self._build_robot()
        self.scene: Scene | None = None
        self.last_seg = np.zeros((0, 0), np.int64)

    # ------------------------------------------------------------------ building
    def _add(self, name: str, body: int, kind: str) -> None:
        self._bodies[name] = body
        self._names[body] = name
        self._kinds[name] = kind

    def _build_robot(self) -> None:
        p, m = self._p, self.model
        text = arm_urdf(m)
        fd, path = tempfile.mkstemp(suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            for mount in m.mounts:
                quat = p.getQuaternionFromEuler([0.0, 0.0, mount.yaw])
                with _quiet_c_output():
                    body = p.loadURDF(path, mount.xyz, quat, useFixedBase=True)
                self._add(f"arm_{mount.arm}", body, "arm")
        finally:
            os.unlink(path)
        he = m.plate_half_extents
        self._add("plate", self._box(he, (0.0, 0.0, -he[2]), (0.4, 0.4, 0.45, 1)), "base")
        self._add("ground", self._box((5.0, 5.0, 0.05), (0.0, 0.0, m.ground_z - 0.05), (0.45, 0.38, 0.3, 1)), "ground")
        self.set_joints(m.home_dual())

    def _box(self, half, pos, rgba, quat=(0, 0, 0, 1)) -> int:
        p = self._p
        return p.createMultiBody(
            0, p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half),
            p.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba),
            basePosition=pos, baseOrientation=quat,
        )

    def _primitive(self, o: Obstacle) -> int:
        col, vis = self._shapes(o)
        return self._p.createMultiBody(0, col, vis, basePosition=o.position, baseOrientation=o.quat)

    def _shapes(self, o: Obstacle) -> tuple[int, int]:
        """Collision (-1 if `o` does not collide) and visual (-1 in a collision-only world) shape ids."""
        col = self._collision_shape(o) if o.collide else -1
        return col, self._visual_shape(o) if self.visual else -1

    def _collision_shape(self, o: Obstacle) -> int:
        p = self._p
        if o.shape == "cylinder":
            return p.createCollisionShape(pybullet.GEOM_CYLINDER, radius=o.size[0], height=o.size[1])
        if o.shape == "box":
            return p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=o.size)
        if o.shape == "sphere":
            return p.createCollisionShape(pybullet.GEOM_SPHERE, radius=o.size[0])
        if o.shape == "leaflet":  # the blade's convex hull: a thin curved plate
            return p.createCollisionShape(pybullet.GEOM_MESH, vertices=leaflet_mesh(*o.size)[0])
        raise ValueError(f"unknown obstacle shape {o.shape!r}")

    def _visual_shape(self, o: Obstacle) -> int:
        p = self._p
        if o.shape == "cylinder":
            return p.createVisualShape(pybullet.GEOM_CYLINDER, radius=o.size[0], length=o.size[1], rgbaColor=o.rgba)
        if o.shape == "box":
            return p.createVisualShape(pybullet.GEOM_BOX, halfExtents=o.size, rgbaColor=o.rgba)
        if o.shape == "sphere":
            return p.createVisualShape(pybullet.GEOM_SPHERE, radius=o.size[0], rgbaColor=o.rgba)
        if o.shape == "leaflet":
            vertices, indices = leaflet_mesh(*o.size)
            return p.createVisualShape(pybullet.GEOM_MESH, vertices=vertices, indices=indices, rgbaColor=o.rgba)
        raise ValueError(f"unknown obstacle shape {o.shape!r}")

    def _load_plant(self, obstacles: list[Obstacle]) -> None:
        """A greenhouse plant: fruits one body each (the camera's instances); every other part a link
        of a few compound bodies (one PyBullet call per 120 parts instead of one per part)."""
        rest = []
        for o in obstacles:
            if not (self.visual or o.collide):
                continue
            if o.kind == "fruit":
                self._add(f"plant.{o.name}", self._primitive(o), "fruit")
                self._scene_bodies.append(f"plant.{o.name}")
            else:
                rest.append(o)
        for k in range(0, len(rest), MAX_LINKS):
            chunk = rest[k: k + MAX_LINKS]
            shapes = [self._shapes(o) for o in chunk]
            n = len(chunk)
            body = self._p.createMultiBody(
                0, -1, -1, basePosition=[0, 0, 0], linkMasses=[0] * n,
                linkCollisionShapeIndices=[s[0] for s in shapes], linkVisualShapeIndices=[s[1] for s in shapes],
                linkPositions=[list(o.position) for o in chunk], linkOrientations=[list(o.quat) for o in chunk],
                linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
                linkParentIndices=[0] * n, linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
            for link in range(n):  # the plant's parts only meet the arms: no pairs among themselves
                self._p.setCollisionFilterGroupMask(body, link, STATIC_GROUP, ARM_GROUP)
            name = f"plant.parts{k // MAX_LINKS}"
            self._add(name, body, "plant")
            self._link_names[body] = [f"plant.{o.name}" for o in chunk]
            self._peduncle_links[body] = [i for i, o in enumerate(chunk) if o.kind == "peduncle"]
            self._scene_bodies.append(name)

    def _chain(self, points: list, radius: float, rgba) -> int:
        """One body of cylinders along a polyline (m): the truss's peduncle."""
        p = self._p
        pts = [np.asarray(q, float) for q in points]
        origin = pts[0]
        kw = {"shapeTypes": [], "radii": [], "lengths": [], "frame_positions": [], "frame_orientations": []}
        for a, b in zip(pts[:-1], pts[1:]):
            kw["shapeTypes"].append(pybullet.GEOM_CYLINDER)
            kw["radii"].append(radius)
            kw["lengths"].append(float(np.linalg.norm(b - a)))
            kw["frame_positions"].append(list((a + b) / 2 - origin))
            kw["frame_orientations"].append(list(quat_from_z(b - a)))
        col = p.createCollisionShapeArray(kw["shapeTypes"], radii=kw["radii"], lengths=kw["lengths"],
                                          collisionFramePositions=kw["frame_positions"],
                                          collisionFrameOrientations=kw["frame_orientations"])
        vis = p.createVisualShapeArray(kw["shapeTypes"], radii=kw["radii"], lengths=kw["lengths"],
                                       visualFramePositions=kw["frame_positions"],
                                       visualFrameOrientations=kw["frame_orientations"],
                                       rgbaColors=[list(rgba)] * len(kw["radii"]))
        return p.createMultiBody(0, col, vis, basePosition=list(origin))

    def load_scene(self, scene: Scene, tomato_rgba=(0.85, 0.1, 0.05, 1), branch_rgba=(0.3, 0.55, 0.2, 1)) -> None:
        """Replace the plant with `scene`'s tomato, branch and obstacles. With a truss, the branch
        body is the whole peduncle and every other fruit of the truss is a body of kind "fruit"."""
        self.clear_scene()
        truss = scene.truss
        if truss is None:  # the simple tier: one body per part, as every figure of that tier was made
            for o in scene.obstacles:
                self._add(f"plant.{o.name}", self._primitive(o), "fruit" if o.kind == "fruit" else "plant")
                self._scene_bodies.append(f"plant.{o.name}")
        else:
            self._load_plant(scene.obstacles)
        if truss is not None:
            tomato_rgba = truss.fruits[truss.target].rgba
        tomato = Obstacle("tomato", "tomato", "sphere", scene.tomato_center, (0, 0, 0, 1), (scene.tomato_radius,), tomato_rgba)
        self._add("tomato", self._primitive(tomato), "tomato")
        if truss is None:
            mid = 0.5 * (np.array(scene.branch_start) + np.array(scene.branch_end))
            branch = Obstacle(
                "branch", "branch", "cylinder", tuple(mid), quat_from_z(scene.branch_axis),
                (scene.branch_radius, scene.branch_length), branch_rgba,
            )
            self._add("branch", self._primitive(branch), "branch")
        else:
            self._add("branch", self._chain(truss.peduncle, truss.peduncle_radius, branch_rgba), "branch")
            for i, f in enumerate(truss.fruits):
                if i != truss.target:
                    body = self._primitive(Obstacle(f"fruit{i}", "fruit", "sphere", f.center, (0, 0, 0, 1),
                                                    (f.radius,), f.rgba))
                    self._add(f"truss.fruit{i}", body, "fruit")
                    self._scene_bodies.append(f"truss.fruit{i}")
        self._scene_bodies += ["tomato", "branch"]
        self.scene = scene

    def remove_part(self, name: str) -> None:
        """Take one scene body out of the world (e.g. the tomato once it is picked)."""
        if name in self._scene_bodies:
            body = self._bodies.pop(name)
            self._names.pop(body)
            self._kinds.pop(name)
            self._p.removeBody(body)
            self._scene_bodies.remove(name)

    def has_part(self, name: str) -> bool:
        return name in self._bodies

    def clear_scene(self) -> None:
        for name in self._scene_bodies:
            body = self._bodies.pop(name)
            self._names.pop(body)
            self._link_names.pop(body, None)
            self._peduncle_links.pop(body, None)
            self._kinds.pop(name)
            self._p.removeBody(body)
        self._scene_bodies = []
        self.scene = None

    def add_decor(self, name: str, shape: str, size: tuple, position, quat=(0, 0, 0, 1),
                  rgba=(1, 1, 1, 1)) -> None:
        """A visual-only scene body (no collision shape; background class in the mask): occluding
        leaves, backdrops and other clutter for rendered datasets. Removed with the scene."""
        p = self._p
        if shape == "box":
            vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=size, rgbaColor=rgba)
        elif shape == "cylinder":
            vis = p.createVisualShape(pybullet.GEOM_CYLINDER, radius=size[0], length=size[1], rgbaColor=rgba)
        elif shape == "sphere":
            vis = p.createVisualShape(pybullet.GEOM_SPHERE, radius=size[0], rgbaColor=rgba)
        else:
            raise ValueError(f"unknown decor shape {shape!r}")
        name = f"decor.{name}"
        self._add(name, p.createMultiBody(0, -1, vis, basePosition=position, baseOrientation=quat), "decor")
        self._scene_bodies.append(name)

    def move_part(self, name: str, position, quat=(0, 0, 0, 1)) -> None:
        """Place a body (e.g. a decor body carried by a tool) at `position` (m) and `quat` (x, y, z, w)."""
        self._p.resetBasePositionAndOrientation(self._bodies[name], list(position), list(quat))

    def load_texture(self, path: str) -> int:
        """Load an image file as a texture; returns its id for `set_texture`."""
        return self._p.loadTexture(str(path))

    def set_texture(self, name: str, texture: int, rgba=(1, 1, 1, 1)) -> None:
        """Texture a body's base (the texture is multiplied by `rgba`)."""
        self._p.changeVisualShape(self._bodies[name], -1, textureUniqueId=texture, rgbaColor=rgba)

    def part_names(self, kind: str | None = None) -> list[str]:
        """Names of the bodies in the world, optionally only those of one kind."""
        return [n for n, k in self._kinds.items() if kind is None or k == kind]

    def set_rgba(self, name: str, rgba) -> None:
        """Recolour a body (all its links) by name; used for domain randomisation."""
        body = self._bodies[name]
        for link in range(-1, self._p.getNumJoints(body)):
            self._p.changeVisualShape(body, link, rgbaColor=rgba)

    # ------------------------------------------------------------------ state
    def set_joints(self, q12: np.ndarray) -> None:
        """Place both arms at `q12` (rad, model joint order) kinematically."""
        q12 = np.asarray(q12, dtype=float)
        if q12.shape != (12,):
            raise ValueError(f"expected 12 joint values, got shape {q12.shape}")
        for k, arm in enumerate(ARM_NAMES):
            body = self._bodies[f"arm_{arm}"]
            self._p.resetJointStatesMultiDof(
                body, self._arm_joint_ids, [[float(v)] for v in q12[6 * k: 6 * k + 6]]
            )
        self._q = q12.copy()

    def link_poses(self, arm: str) -> np.ndarray:
        """World frames of links 1..6 and the tool of `arm`, shape (7, 4, 4) — for FK checks."""
        body = self._bodies[f"arm_{arm}"]
        out = np.zeros((7, 4, 4))
        for i in range(7):
            st = self._p.getLinkState(body, i, computeForwardKinematics=True)
            pos, quat = st[4], st[5]
            out[i, :3, :3] = np.array(self._p.getMatrixFromQuaternion(quat)).reshape(3, 3)
            out[i, :3, 3] = pos
            out[i, 3, 3] = 1.0
        return out

    # ------------------------------------------------------------------ collisions
    def _part(self, body: int, link: int) -> str:
        name = self._names[body]
        if body in self._link_names and 0 <= link < len(self._link_names[body]):
            return self._link_names[body][link]
        if name.startswith("arm_"):
            return f"{name[4:]}.{LINK_NAMES[link + 1]}"
        return name

    def collisions(self, q12: np.ndarray | None = None, margin: float = 0.0,
                   allow_tool_targets: bool = True) -> list[Contact]:
        """Every colliding pair at `q12` (or the current joints), closer than `margin` (m).

        Pairs: arm–arm, arm–plant, arm–base plate, arm–ground, and arm–tomato / arm–branch.
        The tool of the scene's tomato arm may touch the tomato and the tool of its branch arm
        the branch (a gripper at its own target); any other touch of those counts, except in truss
        mode (`tool_touches_truss`), where either tool may touch any part of the target truss.
        """
        if q12 is not None:
            self.set_joints(q12)
        p = self._p
        p.performCollisionDetection()
        found: dict[tuple[str, str], Contact] = {}
        scene = self.scene
        own = {}
        if scene is not None and allow_tool_targets:
            own = {f"{scene.tomato_arm}.tool": "tomato", f"{scene.branch_arm}.tool": "branch"}
        left = self._bodies["arm_left"]
        for arm in ARM_NAMES:
            body = self._bodies[f"arm_{arm}"]
            for c in p.getContactPoints(bodyA=body):
                other, dist = c[2], c[8]
                if dist >= margin:
                    continue
                if other == body:
                    continue
                if arm == "right" and other == left:
                    continue  # already reported from the left arm
                a = self._part(body, c[3])
                b = self._part(other, c[4])
                okind = self._kinds[self._names[other]]
                if okind == "base" and c[3] == -1:
                    continue  # the arm's base column stands on the plate
                if own.get(a) == b:
                    continue
                if self.tool_touches_truss and a.endswith(".tool") and (b in TRUSS_BODIES or b.startswith(TRUSS_PARTS)):
                    continue
                kind = "arm-arm" if okind == "arm" else f"arm-{okind}"
                key = (a, b)
                if key not in found or dist < found[key].distance:
                    found[key] = Contact(a, b, kind, float(dist))
        return list(found.values())

    def in_collision(self, q12: np.ndarray | None = None) -> bool:
        return bool(self.collisions(q12))

    # ------------------------------------------------------------------ camera
    def render(self, view: list[float], proj: list[float], width: int, height: int,
               light_direction=(0.5, 0.3, 1.0), shadow: bool = True, light_color=None,
               ambient: float | None = None, diffuse: float | None = None,
               specular: float | None = None, peduncles: str = "all") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render RGB (h, w, 3) uint8, the raw depth buffer (h, w) and the class mask (h, w) uint8.

        The branch class is every peduncle in view (`peduncles="all"`: a neighbouring plant's truss
        looks like the target's, and is one) or only the scene's target truss (`"target"`).

        `light_color` (RGB 0-1) and the ambient/diffuse/specular coefficients default to PyBullet's."""
        if peduncles not in ("all", "target"):
            raise ValueError(f"peduncles must be 'all' or 'target', got {peduncles!r}")
        p = self._p
        light = {k: v for k, v in (("lightColor", None if light_color is None else list(light_color)),
                                   ("lightAmbientCoeff", ambient), ("lightDiffuseCoeff", diffuse),
                                   ("lightSpecularCoeff", specular)) if v is not None}
        _, _, rgba, depth, seg = p.getCameraImage(
            width, height, viewMatrix=view, projectionMatrix=proj,
            renderer=pybullet.ER_TINY_RENDERER, lightDirection=list(light_direction),
            shadow=int(shadow), flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, **light,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
        depth = np.asarray(depth, dtype=np.float64).reshape(height, width)
        raw = np.asarray(seg, dtype=np.int64).reshape(height, width)
        # object id in the low 24 bits, link index + 1 above them; -1 where nothing was hit
        seg = np.where(raw >= 0, raw & ((1 << 24) - 1), -1)
        link = np.where(raw >= 0, (raw >> 24) - 1, -2)
        mask = np.zeros((height, width), np.uint8)
        for name in self.part_names("fruit") + self.part_names("tomato"):
            mask[seg == self._bodies[name]] = CLASS_TOMATO
        if "branch" in self._bodies:
            mask[seg == self._bodies["branch"]] = CLASS_BRANCH
        for body, links in self._peduncle_links.items():
            if links and peduncles == "all":
                mask[(seg == body) & np.isin(link, links)] = CLASS_BRANCH
        self.last_seg = seg
        return rgb, depth, mask

    def ray_cast(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """The fraction (0-1) of each ray start→end (N, 3, m) at its first hit of a collision shape;
        1 where it hits nothing. Visual-only parts are not hit."""
        starts, ends = np.asarray(starts, float), np.asarray(ends, float)
        out = np.ones(len(starts))
        step = pybullet.MAX_RAY_INTERSECTION_BATCH_SIZE - 1
        for k in range(0, len(starts), step):
            hits = self._p.rayTestBatch(starts[k:k + step].tolist(), ends[k:k + step].tolist())
            out[k:k + len(hits)] = [h[2] if h[0] >= 0 else 1.0 for h in hits]
        return out

    def instances(self, seg: np.ndarray | None = None) -> tuple[np.ndarray, dict[int, str]]:
        """Instance ids (h, w) uint8 of the last render (or of `seg`): 0 background, one id per
        fruit and one for the peduncle; and the id → part name table."""
        seg = self.last_seg if seg is None else seg
        ids = np.zeros(seg.shape, np.uint8)
        table: dict[int, str] = {}
        names = self.part_names("tomato") + sorted(self.part_names("fruit")) + self.part_names("branch")
        for k, name in enumerate(names[:254], start=1):
            ids[seg == self._bodies[name]] = k
            table[k] = name
        return ids, table

    def close(self) -> None:
        try:
            self._p.disconnect()
        except pybullet.error:
            pass

    def __enter__(self) -> "HarvestWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
