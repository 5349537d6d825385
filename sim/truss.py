"""Truss dynamics: a flexible peduncle, fruits on breakable pedicels, and the grippers' jaws (SI units).

`TrussPhysics(scene)` builds, in its own PyBullet DIRECT client (apart from `sim.world`'s kinematic
world), the scene's `Truss`:

* the peduncle as a chain of capsules along its polyline (radius `peduncle_radius`, tissue density
  `PEDUNCLE_DENSITY` kg/m³), anchored at the stem end (`peduncle[0]`); every joint between
  segments is spherical and driven each physics step by a spring–damper torque
  τ = −k·θ − c·ω (N·m; k = `Truss.stiffness` N·m/rad, θ the rotation vector from the joint's
  unloaded rotation to its rotation now, rad, ω its angular velocity, rad/s). The unloaded
  rotation is the one whose spring torque holds the scene's pose against gravity, so that pose is
  the rest pose: the truss hangs as sampled, deflects under an extra load and springs back; it
  springs up when a fruit comes off;
* each fruit on a stalk: a thin link from a spherical knuckle joint at its `pedicel_top` (the
  same law, k = `detach_torque` / `KNUCKLE_BREAK_RAD`) to the calyx on the fruit's surface, and
  the fruit, a sphere of density `FRUIT_DENSITY`, on a second spherical joint there (k the
  stalk's bending, `CALYX_STIFFNESS`, or what holds the fruit's pose); the pedicel breaks at
  the knuckle (the fruit becomes a free body) when the knuckle's load change reaches
  ΔF/`Truss.detach_force` + ΔM/`Truss.detach_torque` ≥ 1 (ΔF low-passed over 10 ms);
* each gripper's jaws (the same end effector on each arm) as two kinematic finger pads
  (`JAW_PAD_HALF`, m) on the TCP frame's x axis,
  their inner faces ±width/2 from the approach axis (tool z), set every step from the arm's TCP
  pose and the firmware's jaw width; a `twist` (rad) swings them about the approach axis through
  the held fruit's knuckle (a bending pick), a `pull` (m) draws them back along it.

What lies between the jaws is found by ray tests between the pads (`between_jaws`), never from a
distance to a target; jaws close on a fruit where both pads touch it. `grasp()` fixes the held
object to a pad; a fruit's grasp holds by friction only (it carries at most `FRICTION` × grip
force on both pads: a larger pull draws the fruit out, and `SLIP_M` of sliding lets it go), the
peduncle's up to `BRANCH_HOLD_N`. Leaves and other plant parts are static and only seen by the jaws' rays (the
truss passes through them).

Explicit springs on light links need a small step: links are given at least the rotational
inertia that keeps ω·dt ≤ 0.5 at `rate_hz` (the free tip of a peduncle is slower than a real one;
loaded segments are unchanged). Cost: see `docs/greenhouse.md` ("Truss physics").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from controller.kinematics import rot_axis
from sim.scene import Fruit, Scene, Truss

FRUIT_DENSITY = 1000.0  # kg/m³ (a tomato is mostly water)
PEDUNCLE_DENSITY = 1000.0  # kg/m³ (green tissue)
FRICTION = 0.6  # pad–fruit friction coefficient (rubber on tomato skin, assumed)
BRANCH_HOLD_N = 60.0  # N: what the branch gripper's grasp holds before it gives
JAW_PAD_HALF = (0.004, 0.015, 0.02)  # m: half thickness (jaw axis, tool x), half height (tool y), half depth (tool z)
DAMPING_RATIO = 0.15  # of a fruit-loaded joint
GRAVITY = 9.81  # m/s²
PEDICEL_DENSITY = 1000.0  # kg/m³
PEDICEL_RADIUS = 0.0022  # m (the stalk the greenhouse plant draws)
MIN_STALK = 0.005  # m: the shortest stalk between knuckle and calyx
CALYX_STIFFNESS = 0.05  # N·m/rad: the stalk bending at the calyx (E·I/L: E 60 MPa, r 2.2 mm, L 2 cm)
KNUCKLE_BREAK_RAD = 1.0  # rad: a pedicel bent this far at its knuckle reaches `detach_torque` (assumed)
SAG_RAD = 0.15  # rad: the most a peduncle joint is bent by the truss's weight from its unloaded rotation
SLIP_M = 0.01  # m: how far a fruit slides in the tomato gripper's jaws before it is out of them
SLIP_LOAD = 0.9  # of the friction force: the load at which the fruit slides in the jaws (below it, it sticks)
TWIST_RAD = 1.4  # rad: the tomato gripper's wrist twist about the approach axis while DETACHING
PULL_M = 0.03  # m: and its pull back along the approach axis meanwhile
WAKE_DISTANCE = 0.2  # m: a TCP closer than this to the truss keeps the physics stepping
GRIPPERS = ("left", "right")  # the grippers' jaws, by default named for the arms that carry them
_RAY, _TRUSS, _PADS, _STATIC = 1, 2, 4, 8  # collision groups (bullet's rays are in group 1)
STATIC_REACH = 0.30  # m around the two grasp points: the parts the jaws' rays may meet
_TRUSS_KINDS = {"fruit", "pedicel", "calyx", "peduncle"}


def _quat_from_z(d: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation taking +z onto the unit vector `d` (x, y, z, w)."""
    z = np.array([0.0, 0.0, 1.0])
    a = np.cross(z, d)
    s, c = float(np.linalg.norm(a)), float(z @ d)
    if s < 1e-9:
        return (0.0, 0.0, 0.0, 1.0) if c > 0 else (1.0, 0.0, 0.0, 0.0)
    a /= s
    th = math.atan2(s, c)
    return (*(a * math.sin(th / 2)), math.cos(th / 2))


def _rotvecs(quats: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) of unit quaternions (n, 4) in (x, y, z, w) order, angle in (−π, π]."""
    q = np.where(quats[:, 3:4] < 0, -quats, quats)
    s = np.linalg.norm(q[:, :3], axis=1)
    ang = 2.0 * np.arctan2(s, q[:, 3])
    scale = np.where(s > 1e-12, ang / np.maximum(s, 1e-12), 2.0)
    return q[:, :3] * scale[:, None]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a ⊗ b of quaternion rows (n, 4), (x, y, z, w) order."""
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=1)


def _quat_exp(v: np.ndarray) -> np.ndarray:
    """Unit quaternions (n, 4) of rotation vectors (n, 3)."""
    ang = np.linalg.norm(v, axis=1)
    axis = v / np.maximum(ang, 1e-12)[:, None]
    return np.concatenate([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)[:, None]], axis=1)


def _mat_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = math.copysign(x, r[2, 1] - r[1, 2])
    y = math.copysign(y, r[0, 2] - r[2, 0])
    z = math.copysign(z, r[1, 0] - r[0, 1])
    return (x, y, z, w)


@dataclass
class _Grasp:
    kind: str  # "peduncle", "fruit:<i>"
    body: int
    link: int
    cid: int
    pad: int
    force_cap: float  # N
    torque_cap: float  # N·m
    rel_pos: np.ndarray  # m: the held object's centre in the pad's frame when grasped


class TrussPhysics:
    """The truss of `scene` with both grippers' jaws; `step()` advances it (see the module doc)."""

    def __init__(self, scene: Scene, rate_hz: float = 240.0, sleep: bool = True,
                 grippers: tuple[str, ...] = GRIPPERS) -> None:
        """`sleep`: skip steps while no jaw is near and the truss is at rest (False: always step,
        e.g. to push it with external forces); `grippers`: the names of the jaws (the same end
        effector each: what a grasp holds and how follows from what lies between the jaws)."""
        if scene.truss is None:
            raise ValueError("scene has no truss")
        self.scene, self.truss = scene, scene.truss
        self.dt = 1.0 / rate_hz
        self.sleep = sleep
        self.cid = p.connect(p.DIRECT)
        c = self.cid
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        self._names: dict[tuple[int, int], str] = {}
        self._build_truss(self.truss)
        self._build_static(scene)
        self.pads: dict[str, tuple[int, int]] = {}
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=JAW_PAD_HALF, physicsClientId=c)
        for g in grippers:
            pair = tuple(p.createMultiBody(0, box, -1, (0.0, 0.0, -10.0 - k), physicsClientId=c) for k in range(2))
            for b in pair:
                p.setCollisionFilterGroupMask(b, -1, _PADS, _TRUSS, physicsClientId=c)
            self.pads[g] = pair  # type: ignore[assignment]
        self._pad_pose: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}  # centre, rotation, width
        self._twist: dict[str, float] = {}  # rad, the last step's wrist twist per gripper
        self._tcp_pos: dict[str, np.ndarray] = {}  # m, the last step's TCP position per gripper
        self.grasps: dict[str, _Grasp] = {}
        self.detached: set[int] = set()
        #: each pedicel that broke: its share of the detach force (pull) and torque (bend) and
        #: which grippers' pads touched the fruit or its stalk then
        self.breaks: list[dict] = []
        self.free_fruit: dict[int, int] = {}  # fruit index → its free body once off the plant
        self.slipped: dict[str, bool] = {g: False for g in grippers}
        self.steps = 0
        self._force_lp = np.zeros(len(self.truss.fruits))  # N, the knuckles' load change, low-passed
        self._slip_lp: dict[str, float] = {}  # N·m: each fruit grasp's torque, low-passed
        # the knuckles' reaction forces in the sampled pose (world frame, N): one step at rest
        self._f0 = np.zeros((len(self.truss.fruits), 3))
        self._springs()
        p.stepSimulation(physicsClientId=c)
        self._f0 = self._knuckle_forces(p.getJointStatesMultiDof(self.body, self.joints, physicsClientId=c))

    # ------------------------------------------------------------------ construction
    def _build_truss(self, t: Truss) -> None:
        c = self.cid
        pts = np.asarray(t.peduncle, dtype=float)
        self._rest = pts.copy()
        nseg = len(pts) - 1
        r = t.peduncle_radius
        on_seg = [self._segment_of(pts, np.asarray(f.pedicel_top, float)) for f in t.fruits]
        # links in depth-first order (each segment, then the fruits on it): pybullet numbers a
        # multibody's links depth-first from the base, so only this order keeps our indices its own
        masses, shapes, lpos, ipos, parents = [], [], [], [], []
        self.seg_link: list[int] = []
        self.fruit_link: list[int] = [0] * len(t.fruits)
        self.knuckle_link: list[int] = [0] * len(t.fruits)  # each fruit's stalk, on its knuckle joint
        self.fruit_mass: list[float] = [0.0] * len(t.fruits)
        self._seg_vec = []
        com_expected = []
        for i in range(nseg):
            seg = pts[i + 1] - pts[i]
            length = float(np.linalg.norm(seg))
            q = _quat_from_z(seg / length)
            shapes.append(p.createCollisionShape(p.GEOM_CAPSULE, radius=r, height=max(length - 2 * r, 1e-4),
                                                 collisionFramePosition=tuple(seg / 2), collisionFrameOrientation=q,
                                                 physicsClientId=c))
            masses.append(PEDUNCLE_DENSITY * math.pi * r * r * length)
            lpos.append(tuple(pts[i] - pts[i - 1]) if i > 0 else (0.0, 0.0, 0.0))
            ipos.append(tuple(seg / 2))
            parents.append(self.seg_link[-1] + 1 if i > 0 else 0)  # pybullet numbers the base 0 here
            self.seg_link.append(len(masses) - 1)
            self._seg_vec.append(seg)
            com_expected.append(pts[i] + seg / 2)
            for k, f in enumerate(t.fruits):
                if on_seg[k] != i:
                    continue
                top, ctr = np.asarray(f.pedicel_top, float), np.asarray(f.center, float)
                calyx = self._calyx(f)
                # the stalk: knuckle to calyx, on the breakable knuckle joint (no collision shape)
                shapes.append(-1)
                masses.append(PEDICEL_DENSITY * math.pi * PEDICEL_RADIUS ** 2 * float(np.linalg.norm(calyx - top)))
                lpos.append(tuple(top - pts[i]))
                ipos.append(tuple((calyx - top) / 2))
                parents.append(self.seg_link[-1] + 1)
                self.knuckle_link[k] = len(masses) - 1
                com_expected.append((top + calyx) / 2)
                # the fruit on the calyx joint at the stalk's end
                shapes.append(p.createCollisionShape(p.GEOM_SPHERE, radius=f.radius,
                                                     collisionFramePosition=tuple(ctr - calyx), physicsClientId=c))
                m = FRUIT_DENSITY * 4.0 / 3.0 * math.pi * f.radius ** 3
                masses.append(m)
                lpos.append(tuple(calyx - top))
                ipos.append(tuple(ctr - calyx))
                parents.append(self.knuckle_link[k] + 1)
                self.fruit_link[k] = len(masses) - 1
                self.fruit_mass[k] = m
                com_expected.append(ctr)
        n = len(masses)
        # inertial frames world-aligned: a rotated one misplaces joint torques in pybullet
        self.body = p.createMultiBody(
            0, -1, -1, tuple(pts[0]), (0, 0, 0, 1), linkMasses=masses, linkCollisionShapeIndices=shapes,
            linkVisualShapeIndices=[-1] * n, linkPositions=lpos, linkOrientations=[(0, 0, 0, 1)] * n,
            linkInertialFramePositions=ipos, linkInertialFrameOrientations=[(0, 0, 0, 1)] * n,
            linkParentIndices=parents, linkJointTypes=[p.JOINT_SPHERICAL] * n, linkJointAxis=[(0, 0, 1)] * n,
            physicsClientId=c)
        com = np.array([p.getLinkState(self.body, j, physicsClientId=c)[0] for j in range(n)])
        if np.abs(com - np.array(com_expected)).max() > 1e-6:
            raise RuntimeError("pybullet numbered the truss's links otherwise than built")
        self.nseg, self.nlinks = nseg, n
        self.joints = list(range(n))
        self._is_knuckle = np.zeros(n, dtype=bool)
        self._is_knuckle[self.knuckle_link] = True
        self._is_calyx = np.zeros(n, dtype=bool)
        self._is_calyx[self.fruit_link] = True
        # each joint's unloaded (rest) rotation: the spring holds the scene's pose against gravity
        self._bias, i_sub = self._gravity_load(np.asarray(masses), parents)
        # stiffness: the truss's k per peduncle joint, at least what holds the sampled pose within
        # SAG_RAD of the unloaded one (the peduncle thickens towards the stem, where it carries
        # the whole truss); the pedicels' knuckles k = detach_torque / KNUCKLE_BREAK_RAD
        sag = np.linalg.norm(self._bias, axis=1) / SAG_RAD
        self.k = np.maximum(t.stiffness, sag)
        self.k[self._is_knuckle] = t.detach_torque / KNUCKLE_BREAK_RAD
        self.k[self._is_calyx] = np.maximum(CALYX_STIFFNESS, sag[self._is_calyx])
        # damping: DAMPING_RATIO of what each joint carries swinging on it as one rigid body
        self.damping = 2.0 * DAMPING_RATIO * np.sqrt(self.k * i_sub)
        # the inertia floor keeps the explicit spring–damper stable in the chain's fastest mode
        # (twice a lone link's frequency): ω·dt ≤ 0.25 and c·dt/I ≤ 0.125, over the link's own
        # joint and the joints of the links it carries
        kk, cc = self.k.copy(), self.damping.copy()
        for j, par in enumerate(parents):
            if par > 0:
                kk[par - 1] = max(kk[par - 1], self.k[j])
                cc[par - 1] = max(cc[par - 1], self.damping[j])
        for j in range(n):
            info = p.getDynamicsInfo(self.body, j, physicsClientId=c)
            i_min = max(16.0 * kk[j] * self.dt ** 2, 8.0 * cc[j] * self.dt)
            diag = [max(max(info[2]), i_min)] * 3  # isotropic (the inertial frame is world-aligned)
            p.changeDynamics(self.body, j, localInertiaDiagonal=diag, physicsClientId=c)  # alone: with
            # damping arguments in the same call pybullet leaves the inertia as it was
            p.setJointMotorControlMultiDof(self.body, j, p.POSITION_CONTROL, targetPosition=[0, 0, 0, 1],
                                           targetVelocity=[0, 0, 0], positionGain=0, velocityGain=0, force=[0, 0, 0],
                                           physicsClientId=c)
            p.enableJointForceTorqueSensor(self.body, j, True, physicsClientId=c)
            p.setCollisionFilterGroupMask(self.body, j, _TRUSS, _PADS | _RAY, physicsClientId=c)
        for s, j in enumerate(self.seg_link):
            self._names[(self.body, j)] = "peduncle"
        for k, j in enumerate(self.fruit_link):
            self._names[(self.body, j)] = f"fruit:{k}"
        self._rest_conj = _quat_exp(-self._bias / self.k[:, None])
        self._active = np.ones(n, dtype=bool)

    @staticmethod
    def _calyx(f: Fruit) -> np.ndarray:
        """Where fruit `f`'s stalk meets it (m): on its surface towards the knuckle, the stalk at
        least `MIN_STALK` long."""
        top, ctr = np.asarray(f.pedicel_top, float), np.asarray(f.center, float)
        d = top - ctr
        dist = float(np.linalg.norm(d))
        if dist < 1e-9:
            raise ValueError("a fruit's knuckle lies at its centre")
        return ctr + d / dist * min(f.radius, dist - MIN_STALK)

    @staticmethod
    def _segment_of(pts: np.ndarray, x: np.ndarray) -> int:
        """The polyline segment nearest to `x` (the first of two that meet at a knuckle there)."""
        best, arg = math.inf, 0
        for i in range(len(pts) - 1):
            a, d = pts[i], pts[i + 1] - pts[i]
            u = float(np.clip((x - a) @ d / (d @ d), 0.0, 1.0))
            dist = float(np.linalg.norm(a + u * d - x))
            if dist < best - 1e-12:
                best, arg = dist, i
        return arg

    def _gravity_load(self, masses: np.ndarray, parents: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """τ₀ per joint (n, 3), N·m: what holds the scene's pose against gravity (link frames
        are world-aligned there, so world = joint frame); and the inertia (kg·m²) of all that a
        joint carries about it, as one rigid body (point masses at the links' centres)."""
        c = self.cid
        states = [p.getLinkState(self.body, j, computeForwardKinematics=1, physicsClientId=c) for j in range(self.nlinks)]
        com = np.array([st[0] for st in states])
        origin = np.array([st[4] for st in states])
        carried = [[j] for j in range(self.nlinks)]
        for j in reversed(range(self.nlinks)):  # children come after their parents
            if parents[j] > 0:
                carried[parents[j] - 1] += carried[j]
        g = np.array([0.0, 0.0, -GRAVITY])
        bias = np.zeros((self.nlinks, 3))
        inertia = np.zeros(self.nlinks)
        for j in range(self.nlinks):
            arm = com[carried[j]] - origin[j]
            bias[j] = -np.cross(arm, masses[carried[j], None] * g).sum(axis=0)
            inertia[j] = float((masses[carried[j]] * (arm ** 2).sum(axis=1)).sum())
        return bias, inertia

    def _build_static(self, scene: Scene) -> None:
        c = self.cid
        near = np.array([scene.tomato_center, scene.branch_point])
        for o in scene.obstacles:
            if not o.collide or o.kind in _TRUSS_KINDS:
                continue
            if np.linalg.norm(near - np.asarray(o.position), axis=1).min() > STATIC_REACH:
                continue  # only what can come between the jaws near the two grasps
            if o.shape == "cylinder":
                shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=o.size[0], height=o.size[1], physicsClientId=c)
            elif o.shape == "box":
                shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=o.size, physicsClientId=c)
            elif o.shape == "sphere":
                shape = p.createCollisionShape(p.GEOM_SPHERE, radius=o.size[0], physicsClientId=c)
            elif o.shape == "leaflet":  # a flat blade (the camber is left out): 1 mm thick
                shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(o.size[0], o.size[1], 0.0005),
                                               physicsClientId=c)
            else:
                continue
            b = p.createMultiBody(0, shape, -1, o.position, o.quat, physicsClientId=c)
            p.setCollisionFilterGroupMask(b, -1, _STATIC, _RAY, physicsClientId=c)
            self._names[(b, -1)] = o.kind

    # ------------------------------------------------------------------ jaws
    def _set_pads(self, g: str, centre: np.ndarray, rot: np.ndarray, width: float) -> None:
        a, b = self.pads[g]
        off = (width / 2 + JAW_PAD_HALF[0]) * rot[:, 0]
        q = _mat_to_quat(rot)
        p.resetBasePositionAndOrientation(a, tuple(centre + off), q, physicsClientId=self.cid)
        p.resetBasePositionAndOrientation(b, tuple(centre - off), q, physicsClientId=self.cid)
        self._pad_pose[g] = (centre, rot, width)

    @staticmethod
    def _bend_frame(tcp: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
        """The bending pick's pivot (m) and pull direction (unit) at the TCP frame `tcp`: where a
        pedicel leaves a held fruit, half the jaw width plus 2 cm above the TCP, and straight back
        along the approach axis."""
        return tcp[:3, 3] + np.array([0.0, 0.0, width / 2 + 0.02]), -tcp[:3, 2]

    def _twisted(self, tcp: np.ndarray, twist: float, width: float) -> tuple[np.ndarray, np.ndarray]:
        """The pads' centre (m) and rotation for the TCP frame `tcp` turned by `twist` (rad) about
        the approach axis through the pivot (`_bend_frame`): the fruit swings about its knuckle,
        a bending pick."""
        pos, rot = tcp[:3, 3], tcp[:3, :3]
        if not twist:
            return pos, rot
        pivot = self._bend_frame(tcp, width)[0]
        r = rot_axis(rot[:, 2], twist)
        return pivot + r @ (pos - pivot), r @ rot

    def between_jaws(self, gripper: str) -> tuple[str, float] | None:
        """What both pads would close on: (kind, width m) or None. Kinds: "peduncle", "fruit:<i>"
        and the obstacles' kinds ("leaf", "stem", …); a leaf anywhere between the jaws wins
        (it is what gets pinched). From ray tests across the gap, 3×3 rays each way."""
        if gripper not in self._pad_pose:
            return None
        centre, rot, width = self._pad_pose[gripper]
        x = rot[:, 0]
        hy, hz = 0.8 * JAW_PAD_HALF[1], 0.8 * JAW_PAD_HALF[2]
        half = width / 2 + JAW_PAD_HALF[0]  # pad centre from the axis
        grid = [centre + u * hy * rot[:, 1] + v * hz * rot[:, 2] for u in (-1, 0, 1) for v in (-1, 0, 1)]
        starts = [g0 + half * x for g0 in grid] + [g0 - half * x for g0 in grid]
        ends = [g0 - half * x for g0 in grid] + [g0 + half * x for g0 in grid]
        hits = p.rayTestBatch(starts, ends, collisionFilterMask=_TRUSS | _STATIC, physicsClientId=self.cid)
        span = 2 * half
        found: dict[str, float] = {}
        parts: dict[str, set[tuple[int, int]]] = {}  # the bodies and links the rays met, per kind
        stacked: set[tuple[int, int]] = set()  # stalks met between a pad and a fruit
        for i in range(len(grid)):
            ha, hb = hits[i], hits[i + len(grid)]
            if ha[0] < 0 or hb[0] < 0:
                continue
            hit_a = (ha[0], ha[1] if ha[0] == self.body else -1)
            hit_b = (hb[0], hb[1] if hb[0] == self.body else -1)
            ka, kb = self._names.get(hit_a, "other"), self._names.get(hit_b, "other")
            w = max(0.0, span * (1.0 - ha[2] - hb[2]))
            pair = ((ka, hit_a), (kb, hit_b))
            if ka != kb and "leaf" not in (ka, kb) and any(k.startswith("fruit:") for k in (ka, kb)):
                # a stalk (pedicel, peduncle) on one side and a fruit on the other: the gap between
                # them spans the fruit, and the stalk lies pressed between it and a pad
                stacked.update(h for k, h in pair if not k.startswith("fruit:"))
                pair = tuple((k, h) for k, h in pair if k.startswith("fruit:"))
            for kind, hit in pair:
                found[kind] = max(found.get(kind, 0.0), w)
                parts.setdefault(kind, set()).add(hit)
        if not found:
            return None
        if "leaf" in found:
            return "leaf", max(found.values())
        kind = max(found, key=lambda k: found[k])
        if kind.startswith("fruit:"):  # jaws close on a fruit where they touch it (a stem is clamped)
            return kind, self._touch_width(gripper, sorted(parts[kind] | stacked))
        return kind, found[kind]

    def _touch_width(self, gripper: str, parts: list[tuple[int, int]]) -> float:
        """The jaw width (m) at which both pads touch the truss `parts` (body, link) as they lie
        now: the width now less each pad's gap to them (negative where a pad already presses in),
        from the shapes' closest points. The rays' chord is shorter than a part's extent when it
        lies off the pads' centre, and closing to it would crush the part."""
        width = self._pad_pose[gripper][2]
        gaps = []
        for pad in self.pads[gripper]:
            d = [pt[8] for body, link in parts
                 for pt in p.getClosestPoints(pad, body, 0.2, -1, link, physicsClientId=self.cid)]
            gaps.append(min(d, default=0.0))
        return max(0.0, width - gaps[0] - gaps[1])

    def grasp(self, gripper: str, force: float = 20.0) -> str | None:
        """Fix what lies between the jaws to a pad (a constraint); returns its kind, or None when
        nothing or something the hand cannot hold (a leaf, a stem) is there. `force`: the grip
        force per pad (N); a fruit's grasp holds up to FRICTION·2·force (N) and that times the
        object's half width (N·m) in torque."""
        self.release(gripper)
        self.slipped[gripper] = False
        got = self.between_jaws(gripper)
        if got is None:
            return None
        kind, width = got
        if kind == "peduncle":
            body, link = self.body, self._nearest_segment(gripper)
            cap_f, cap_t = BRANCH_HOLD_N, BRANCH_HOLD_N * 0.05
            self._stop_truss()
        elif kind.startswith("fruit:"):
            i = int(kind.split(":")[1])
            body, link = (self.free_fruit[i], -1) if i in self.free_fruit else (self.body, self.fruit_link[i])
            mu_n = FRICTION * 2.0 * force
            cap_f, cap_t = mu_n, mu_n * width / 2
        else:
            return kind  # pinched, not held
        self._attach(gripper, kind, body, link, cap_f, cap_t)
        return kind

    def _stop_truss(self) -> None:
        """Every joint of the truss at rest where it is: the clamp takes the truss as the pads'
        squeeze leaves it. A fixed constraint made on a peduncle still moving under the pads stops
        it within one physics step, and the solver's impulse through the stiff chain jolts every
        pedicel (0.84 of a fruit's detach force on seed 1,000,014, no pad near it); a real clamp's
        pads give and take that motion up over milliseconds."""
        for j in self.joints:
            st = p.getJointStateMultiDof(self.body, j, physicsClientId=self.cid)
            p.resetJointStateMultiDof(self.body, j, st[0], [0.0] * len(st[1]), physicsClientId=self.cid)

    def _nearest_segment(self, gripper: str) -> int:
        centre = self._pad_pose[gripper][0]
        best, arg = math.inf, 0
        for i, j in enumerate(self.seg_link):
            st = p.getLinkState(self.body, j, computeForwardKinematics=1, physicsClientId=self.cid)
            a = np.array(st[4])
            rot = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            d = rot @ self._seg_vec[i]
            u = float(np.clip((centre - a) @ d / (d @ d), 0, 1))
            dist = float(np.linalg.norm(a + u * d - centre))
            if dist < best:
                best, arg = dist, j
        return arg

    def _com_pose(self, body: int, link: int):
        if link < 0:
            return p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        st = p.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=self.cid)
        return st[0], st[1]

    def _in_pad_frame(self, pad: int, body: int, link: int):
        """The pose (position m, quaternion) of `body`'s `link` centre of mass in the frame of `pad`."""
        pad_pos, pad_orn = p.getBasePositionAndOrientation(pad, physicsClientId=self.cid)
        obj_pos, obj_orn = self._com_pose(body, link)
        inv = p.invertTransform(pad_pos, pad_orn)
        return p.multiplyTransforms(inv[0], inv[1], obj_pos, obj_orn)

    def _attach(self, gripper: str, kind: str, body: int, link: int, cap_f: float, cap_t: float) -> None:
        c = self.cid
        pad = self.pads[gripper][0]
        rel_pos, rel_orn = self._in_pad_frame(pad, body, link)
        cid = p.createConstraint(pad, -1, body, link, p.JOINT_FIXED, (0, 0, 0), rel_pos, (0, 0, 0),
                                 parentFrameOrientation=rel_orn, childFrameOrientation=(0, 0, 0, 1), physicsClientId=c)
        # a fruit's grasp is friction: it carries at most what friction holds, and beyond that the
        # fruit slides in the jaws (`_check_slip`); the peduncle's is a clamp
        friction = kind.startswith("fruit:")
        p.changeConstraint(cid, maxForce=cap_f if friction else max(cap_f, cap_t) * 3.0, physicsClientId=c)
        for pb in self.pads[gripper]:
            p.setCollisionFilterPair(pb, body, -1, link, 0, physicsClientId=c)
        self.grasps[gripper] = _Grasp(kind, body, link, cid, pad, cap_f, cap_t, np.asarray(rel_pos))
        if friction:
            self._slip_lp[gripper] = 0.0

    def release(self, gripper: str) -> None:
        """Open: the held object is let go."""
        gr = self.grasps.pop(gripper, None)
        if gr is None:
            return
        p.removeConstraint(gr.cid, physicsClientId=self.cid)
        for pb in self.pads[gripper]:
            p.setCollisionFilterPair(pb, gr.body, -1, gr.link, 1, physicsClientId=self.cid)

    def holding(self, gripper: str) -> str | None:
        gr = self.grasps.get(gripper)
        return gr.kind if gr else None

    # ------------------------------------------------------------------ stepping
    def step(self, tcp: dict[str, np.ndarray], widths: dict[str, float], dt: float,
             twist: dict[str, float] | None = None, pull: dict[str, float] | None = None) -> int:
        """Advance `dt` s (whole physics steps, at least one): pads move linearly from their last
        pose to `tcp[g]` (4×4, the TCP frame of gripper g's arm) opened to `widths[g]` (m), turned
        by `twist[g]` (rad) about the approach axis and drawn back `pull[g]` (m) along it.
        Returns the number of physics steps (0 while asleep)."""
        n = max(1, int(round(dt / self.dt)))
        twist = twist or {}
        if pull:
            tcp = dict(tcp)
            for g, d in pull.items():
                if d:
                    t = tcp[g].copy()
                    t[:3, 3] += d * self._bend_frame(t, widths[g])[1]
                    tcp[g] = t
        if self.sleep and self._asleep(tcp):  # nothing near the truss and the truss at rest: no need to step
            for g in tcp:
                self._set_pads(g, *self._twisted(tcp[g], twist.get(g, 0.0), widths[g]), widths[g])
                self._twist[g] = twist.get(g, 0.0)
                self._tcp_pos[g] = tcp[g][:3, 3].copy()
            return 0
        start = {g: self._pad_pose.get(g, (tcp[g][:3, 3], None, widths[g])) for g in tcp}
        start_tcp = {g: self._tcp_pos.get(g, tcp[g][:3, 3]) for g in tcp}
        tw0 = {g: self._twist.get(g, twist.get(g, 0.0)) for g in tcp}
        for s in range(n):
            a = (s + 1) / n
            for g in tcp:
                c0, _, w0 = start[g]
                tw = (1 - a) * tw0[g] + a * twist.get(g, 0.0)
                wa = (1 - a) * w0 + a * widths[g]
                t = tcp[g].copy()
                t[:3, 3] = (1 - a) * np.asarray(start_tcp[g]) + a * tcp[g][:3, 3]
                self._set_pads(g, *self._twisted(t, tw, wa), wa)
            self._one_step()
        self._twist.update({g: twist.get(g, 0.0) for g in tcp})
        self._tcp_pos.update({g: tcp[g][:3, 3].copy() for g in tcp})
        return n

    def _asleep(self, tcp: dict[str, np.ndarray]) -> bool:
        """True when no jaw is within `WAKE_DISTANCE` of the truss, nothing is held and every
        joint turns slower than 1e-3 rad/s."""
        if self.grasps:
            return False
        near = np.vstack([self._rest, [f.center for f in self.truss.fruits]])
        for g in tcp:
            if np.linalg.norm(near - tcp[g][:3, 3], axis=1).min() < WAKE_DISTANCE:
                return False
        states = p.getJointStatesMultiDof(self.body, self.joints, physicsClientId=self.cid)
        return max(float(np.abs(s[1]).max()) for s in states) < 1e-3 and not self.free_fruit

    def _springs(self) -> tuple[list, np.ndarray]:
        """Set every joint's spring–damper torque (N·m) for the next step; returns the joint
        states it was computed from and the torques."""
        c = self.cid
        states = p.getJointStatesMultiDof(self.body, self.joints, physicsClientId=c)
        quats = np.array([s[0] for s in states])
        omega = np.array([s[1] for s in states])
        torque = -self.k[:, None] * _rotvecs(_quat_mul(self._rest_conj, quats)) - self.damping[:, None] * omega
        torque[~self._active] = 0.0
        p.setJointMotorControlMultiDofArray(self.body, self.joints, p.TORQUE_CONTROL, forces=torque.tolist(),
                                            physicsClientId=c)
        return states, torque

    def _one_step(self) -> None:
        states, torque = self._springs()
        p.stepSimulation(physicsClientId=self.cid)
        self.steps += 1
        self._check_pedicels(states, torque)
        self._check_slip()

    def _knuckle_forces(self, states) -> np.ndarray:
        """The knuckles' reaction forces (n_fruits, 3), N, in the world frame (the sensor reads
        in the fruit's link frame)."""
        if not self.knuckle_link:
            return np.zeros((0, 3))
        links = p.getLinkStates(self.body, self.knuckle_link, physicsClientId=self.cid)
        return np.array([np.reshape(p.getMatrixFromQuaternion(st[5]), (3, 3)) @ np.asarray(states[j][2][:3])
                         for st, j in zip(links, self.knuckle_link)])

    def _check_pedicels(self, states, torque: np.ndarray) -> None:
        """Break a pedicel whose load beyond the one it carries in the sampled pose reaches the
        linear interaction ΔF/detach_force + ΔM/detach_torque ≥ 1 (tension and bending add their
        stresses at the abscission zone); ΔF is low-passed over 10 ms (contact impulses)."""
        alpha = self.dt / (self.dt + 0.01)
        forces = self._knuckle_forces(states)
        t = self.truss
        for k, j in enumerate(self.knuckle_link):
            if k in self.detached:
                continue
            df = float(np.linalg.norm(forces[k] - self._f0[k]))
            self._force_lp[k] += alpha * (df - self._force_lp[k])
            spring = torque[j] + self.damping[j] * np.asarray(states[j][1])
            dm = float(np.linalg.norm(spring - self._bias[j]))
            if self._force_lp[k] / t.detach_force + dm / t.detach_torque >= 1.0:
                self.breaks.append({"fruit": k, "pull": round(self._force_lp[k] / t.detach_force, 3),
                                    "bend": round(dm / t.detach_torque, 3), "pads_on_it": self._pads_on(k),
                                    "pads_touch": self._pads_touch()})
                self._detach(k)

    def _pads_touch(self) -> dict[str, list[str]]:
        """What of the truss each gripper's pads touch now (the parts' names), held parts left out."""
        out = {}
        for g, pair in self.pads.items():
            names = {self._names.get((self.body, c[4]), "stalk") for pad in pair
                     for c in p.getContactPoints(pad, self.body, physicsClientId=self.cid)}
            if names:
                out[g] = sorted(names)
        return out

    def _pads_on(self, k: int) -> list[str]:
        """The grippers whose pads touch fruit k, or its stalk, now."""
        links = (self.fruit_link[k], self.knuckle_link[k])
        return sorted(g for g, pair in self.pads.items() for pad in pair
                      if any(c[4] in links for c in p.getContactPoints(pad, self.body, physicsClientId=self.cid)))

    def _detach(self, k: int) -> None:
        """The pedicel of fruit k breaks: the fruit goes on as a free body."""
        c = self.cid
        j = self.fruit_link[k]
        st = p.getLinkState(self.body, j, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c)
        f = self.truss.fruits[k]
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=f.radius, physicsClientId=c)
        body = p.createMultiBody(self.fruit_mass[k], shape, -1, st[0], st[1], physicsClientId=c)
        held = any(gr.body == self.body and gr.link == j for gr in self.grasps.values())
        # a fruit in the hand goes on with the pads (the break's own impulse is the stiff solver's,
        # not the fruit's); a fruit nothing holds keeps the speed it had
        p.resetBaseVelocity(body, (0.0, 0.0, 0.0) if held else st[6], (0.0, 0.0, 0.0) if held else st[7],
                            physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, _TRUSS, _PADS | _RAY, physicsClientId=c)
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        self._names[(body, -1)] = f"fruit:{k}"
        # the plant's stalk and fruit links become weightless ghosts
        p.setCollisionFilterGroupMask(self.body, j, 0, 0, physicsClientId=c)
        for link in (self.knuckle_link[k], j):
            p.changeDynamics(self.body, link, mass=1e-4, localInertiaDiagonal=[1e-4] * 3, physicsClientId=c)
            self._active[link] = False
        self.detached.add(k)
        self.free_fruit[k] = body
        for g, gr in list(self.grasps.items()):
            if gr.body == self.body and gr.link == j:
                p.removeConstraint(gr.cid, physicsClientId=c)
                del self.grasps[g]
                self._attach(g, gr.kind, body, -1, gr.force_cap, gr.torque_cap)

    def _check_slip(self) -> None:
        """A fruit's grasp gives (the fruit is let go) when the fruit has slid `SLIP_M` in the
        jaws while the grasp carries what friction holds (it carries at most the friction force,
        so a larger pull draws the fruit out; below it the constraint's own give, which lets a
        free fruit trail the swinging pads, is not sliding), or when its torque, low-passed over
        10 ms like the knuckles', exceeds what friction holds."""
        for g, gr in list(self.grasps.items()):
            if not gr.kind.startswith("fruit:"):
                continue
            st = p.getConstraintState(gr.cid, physicsClientId=self.cid)
            lp = self._slip_lp.get(g, 0.0)
            lp += self.dt / (self.dt + 0.01) * (float(np.linalg.norm(st[3:6])) - lp)
            self._slip_lp[g] = lp
            rel = np.asarray(self._in_pad_frame(gr.pad, gr.body, gr.link)[0])
            at_friction = float(np.linalg.norm(st[:3])) >= SLIP_LOAD * gr.force_cap
            if (at_friction and float(np.linalg.norm(rel - gr.rel_pos)) > SLIP_M) or lp > gr.torque_cap:
                self.release(g)
                self.slipped[g] = True

    # ------------------------------------------------------------------ state
    def fruit_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Fruit i's centre (m) and orientation (x, y, z, w)."""
        if i in self.free_fruit:
            pos, orn = p.getBasePositionAndOrientation(self.free_fruit[i], physicsClientId=self.cid)
        else:
            st = p.getLinkState(self.body, self.fruit_link[i], computeForwardKinematics=1, physicsClientId=self.cid)
            pos, orn = st[0], st[1]
        return np.array(pos), np.array(orn)

    def pedicel_loads(self) -> np.ndarray:
        """Each pedicel's pull beyond the one it carries in the sampled pose, low-passed as the
        break test reads it, as a share of the truss's detach force (n_fruits,)."""
        return self._force_lp / self.truss.detach_force

    def fruit_displacement(self, i: int) -> float:
        """How far fruit i's centre is from where the scene put it (m)."""
        return float(np.linalg.norm(self.fruit_pose(i)[0] - np.asarray(self.truss.fruits[i].center)))

    def peduncle_points(self) -> np.ndarray:
        """The peduncle polyline's points now (n + 1, 3), m."""
        c = self.cid
        out = [np.asarray(self._rest[0])]
        for i, j in enumerate(self.seg_link):
            st = p.getLinkState(self.body, j, computeForwardKinematics=1, physicsClientId=c)
            rot = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            out.append(np.array(st[4]) + rot @ self._seg_vec[i])
        return np.array(out)

    def peduncle_deflection(self) -> float:
        """The largest displacement of a peduncle point from its rest pose (m)."""
        return float(np.linalg.norm(self.peduncle_points() - self._rest, axis=1).max())

    def close(self) -> None:
        if self.cid is not None and p.isConnected(self.cid):
            p.disconnect(self.cid)
        self.cid = None

    def __enter__(self) -> "TrussPhysics":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: The hand-built truss's figures (until the greenhouse sampler gives each truss its own):
#: the stiffness from E·I/L (E = 22.5 MPa, d = 2·branch radius, L = segment length; see
#: docs/greenhouse.md "Truss physics"); detachment thresholds as written there.
HAND_DETACH_FORCE = 20.0  # N
HAND_DETACH_TORQUE = 0.25  # N·m
PEDUNCLE_E = 100e6  # Pa (see docs/greenhouse.md: the 22.5 MPa cherry-tomato stem figure buckles this truss)


def hand_truss(scene: Scene, e_modulus: float = PEDUNCLE_E, detach_force: float = HAND_DETACH_FORCE,
               detach_torque: float = HAND_DETACH_TORQUE) -> Scene:
    """A copy of a `simple` scene with a truss built by hand around its branch and tomato: the
    peduncle from the branch's upper end (the stem junction) down its axis past the grasp point,
    then across to a knuckle 2 cm above the tomato, which hangs from it."""
    import copy

    s = copy.deepcopy(scene)
    axis = s.branch_axis
    bp = np.asarray(s.branch_point)
    ctr = np.asarray(s.tomato_center)
    knuckle = ctr + np.array([0.0, 0.0, s.tomato_radius + 0.02])
    a = np.asarray(s.branch_start) + ((knuckle - np.asarray(s.branch_start)) @ axis) * axis
    pts = [np.asarray(s.branch_end), bp + 0.03 * axis, bp - 0.03 * axis, a, knuckle]
    seg = float(np.mean([np.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1)]))
    d = 2 * s.branch_radius
    k = e_modulus * math.pi * d ** 4 / 64 / seg
    fruit = Fruit(center=tuple(ctr), radius=s.tomato_radius, ripeness="red", pedicel_top=tuple(knuckle))
    s.truss = Truss(peduncle=[tuple(map(float, q)) for q in pts], peduncle_radius=s.branch_radius, fruits=[fruit],
                    target=0, stiffness=k, detach_force=detach_force, detach_torque=detach_torque)
    return s
