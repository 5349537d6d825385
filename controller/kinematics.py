"""Forward and inverse kinematics of one JAKA Zu 5 arm, vectorised over batches (numpy only).

Frames follow the official URDF chain (jaka.md §3.1): each joint's origin is a fixed
translation + fixed-axis RPY rotation from the previous link, then a rotation q about local z.
Every function takes joint arrays of shape (..., 6) in rad and returns metres / rotation matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.robot_model import DEFAULT_MODEL, ArmModel, DualArmModel


def rot_x(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray | float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation by `angle` (rad, right hand) about the unit vector `axis` (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """Fixed-axis X-Y-Z roll-pitch-yaw (rad, shape (..., 3)) to R = Rz(yaw) Ry(pitch) Rx(roll)."""
    rpy = np.asarray(rpy, dtype=float)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def matrix_to_rpy(r: np.ndarray) -> np.ndarray:
    """Inverse of `rpy_to_matrix` (rad, shape (..., 3)); pitch in [-pi/2, pi/2]."""
    r = np.asarray(r, dtype=float)
    pitch = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 0, 0], r[..., 1, 0]))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def _homogeneous(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    t = np.zeros(rot.shape[:-2] + (4, 4))
    t[..., :3, :3] = rot
    t[..., :3, 3] = pos
    t[..., 3, 3] = 1.0
    return t


@dataclass
class ArmKinematics:
    """FK, Jacobian and IK of one arm in its own base frame (tool at `tool_length` on flange +z)."""

    arm: ArmModel
    tool_length: float

    def __post_init__(self) -> None:
        self._origins = [
            _homogeneous(rpy_to_matrix(np.array(j.rpy)), np.array(j.xyz)) for j in self.arm.joints
        ]
        self.lower = self.arm.lower
        self.upper = self.arm.upper

    # ---------------------------------------------------------------- forward
    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """Frames of links 1..6 (after each joint's rotation), shape (..., 6, 4, 4)."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1] != 6:
            raise ValueError(f"expected 6 joint values per arm, got {q.shape[-1]}")
        batch = q.shape[:-1]
        t = np.broadcast_to(np.eye(4), batch + (4, 4)).copy()
        frames = []
        for i, origin in enumerate(self._origins):
            rz = _homogeneous(rot_z(q[..., i]), np.zeros(batch + (3,)))
            t = t @ origin @ rz
            frames.append(t)
        return np.stack(frames, axis=-3)

    def flange(self, q: np.ndarray) -> np.ndarray:
        """Flange frame (tool 0), shape (..., 4, 4)."""
        return self.link_frames(q)[..., 5, :, :]

    def tcp(self, q: np.ndarray) -> np.ndarray:
        """TCP frame at the tool tip, shape (..., 4, 4); its z axis is the approach vector."""
        f = self.flange(q)
        out = f.copy()
        out[..., :3, 3] = f[..., :3, 3] + self.tool_length * f[..., :3, 2]
        return out

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian of the TCP (..., 6, 6) (rows: v, w) and the TCP frame (..., 4, 4)."""
        return self.jacobian_from_frames(self.link_frames(q))

    def jacobian_from_frames(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`jacobian` from link frames already computed (..., 6, 4, 4), in whatever frame they are given."""
        tcp_pos = frames[..., 5, :3, 3] + self.tool_length * frames[..., 5, :3, 2]
        axes = frames[..., :, :3, 2]  # joint i rotates about z of link frame i
        origins = frames[..., :, :3, 3]
        jv = np.cross(axes, tcp_pos[..., None, :] - origins)
        jac = np.concatenate([jv, axes], axis=-1).swapaxes(-1, -2)
        tcp = frames[..., 5, :, :].copy()
        tcp[..., :3, 3] = tcp_pos
        return jac, tcp

    # ---------------------------------------------------------------- inverse
    def ik(
        self,
        target_pos: np.ndarray,
        q0: np.ndarray,
        target_axis: np.ndarray | None = None,
        target_rot: np.ndarray | None = None,
        iters: int = 120,
        damping: float = 0.05,
        orient_weight: float = 0.3,
        pos_tol: float = 1e-4,
        ang_tol: float = 1e-3,
        max_step: float = 0.3,
    ) -> "IkResult":
        """Damped least-squares IK of the TCP, batched over the leading axes of `q0`.

        target_pos: (..., 3) m. target_axis: (..., 3) unit approach vector (tool z), roll free.
        target_rot: (..., 3, 3) full orientation (overrides the axis). Joint limits are enforced
        by clamping. Returns the final joints and per-sample errors.
        """
        q = np.array(q0, dtype=float)
        target_pos = np.broadcast_to(np.asarray(target_pos, float), q.shape[:-1] + (3,))
        if target_axis is not None:
            target_axis = np.asarray(target_axis, float)
            target_axis = target_axis / np.linalg.norm(target_axis, axis=-1, keepdims=True)
            target_axis = np.broadcast_to(target_axis, q.shape[:-1] + (3,))
        if target_rot is not None:
            target_rot = np.broadcast_to(np.asarray(target_rot, float), q.shape[:-1] + (3, 3))
        lam2 = damping**2
        for _ in range(iters):
            jac, tcp = self.jacobian(q)
            e_p = target_pos - tcp[..., :3, 3]
            e_w = self._orientation_error(tcp[..., :3, :3], target_axis, target_rot)
            if e_w is None:
                jj = jac[..., :3, :]
                err = e_p
            else:
                jj = jac.copy()
                jj[..., 3:, :] *= orient_weight
                err = np.concatenate([e_p, orient_weight * e_w], axis=-1)
            jjt = jj @ jj.swapaxes(-1, -2)
            eye = np.eye(jjt.shape[-1])
            sol = np.linalg.solve(jjt + lam2 * eye, err[..., None])[..., 0]
            dq = (jj.swapaxes(-1, -2) @ sol[..., None])[..., 0]
            norm = np.abs(dq).max(axis=-1, keepdims=True)
            dq = dq * np.minimum(1.0, max_step / np.maximum(norm, 1e-12))
            q = np.clip(q + dq, self.lower, self.upper)
        tcp = self.tcp(q)
        pos_err = np.linalg.norm(target_pos - tcp[..., :3, 3], axis=-1)
        e_w = self._orientation_error(tcp[..., :3, :3], target_axis, target_rot)
        ang_err = np.zeros_like(pos_err) if e_w is None else np.arcsin(
            np.clip(np.linalg.norm(e_w, axis=-1), 0.0, 1.0)
        )
        if target_axis is not None and target_rot is None:
            # arcsin cannot tell 10 deg from 170 deg: use the dot product for the axis case.
            cosang = np.sum(tcp[..., :3, 2] * target_axis, axis=-1)
            ang_err = np.arccos(np.clip(cosang, -1.0, 1.0))
        ok = (pos_err < pos_tol) & (ang_err < ang_tol)
        return IkResult(q=q, pos_err=pos_err, ang_err=ang_err, ok=ok)

    @staticmethod
    def _orientation_error(
        rot: np.ndarray, axis: np.ndarray | None, target_rot: np.ndarray | None
    ) -> np.ndarray | None:
        if target_rot is not None:
            # 0.5 * sum_i r_i x r_i*: small-angle rotation vector from rot to target_rot.
            return 0.5 * np.sum(np.cross(rot.swapaxes(-1, -2), target_rot.swapaxes(-1, -2)), axis=-2)
        if axis is not None:
            return np.cross(rot[..., :, 2], axis)
        return None


@dataclass
class IkResult:
    """Batched IK output: joints (..., 6) rad, position error (...) m, angle error (...) rad."""

    q: np.ndarray
    pos_err: np.ndarray
    ang_err: np.ndarray
    ok: np.ndarray


class DualArmKinematics:
    """Both arms in the robot frame, in the model's joint order (left 0-5, right 6-11)."""

    def __init__(self, model: DualArmModel = DEFAULT_MODEL) -> None:
        self.model = model
        self.arm = ArmKinematics(model.arm, model.tool.length)
        self.bases = {m.arm: model.base_transform(m.arm) for m in model.mounts}

    def split(self, q12: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q12 = np.asarray(q12, dtype=float)
        if q12.shape[-1] != 12:
            raise ValueError(f"expected 12 joint values (both arms), got {q12.shape[-1]}")
        return q12[..., :6], q12[..., 6:]

    def to_robot(self, arm: str, t_base: np.ndarray) -> np.ndarray:
        return self.bases[arm] @ t_base

    def to_base(self, arm: str, t_robot: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.bases[arm]) @ t_robot

    def tcp(self, arm: str, q6: np.ndarray) -> np.ndarray:
        """TCP frame of `arm` in the robot frame, (..., 4, 4)."""
        return self.bases[arm] @ self.arm.tcp(q6)

    def tcps(self, q12: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ql, qr = self.split(q12)
        return self.tcp("left", ql), self.tcp("right", qr)

    def link_frames(self, arm: str, q6: np.ndarray) -> np.ndarray:
        """Link frames 1..6 of `arm` in the robot frame, (..., 6, 4, 4)."""
        return self.bases[arm] @ self.arm.link_frames(q6)

    def ik(self, arm: str, target_pos: np.ndarray, q0: np.ndarray, **kw) -> IkResult:
        """IK for `arm` with targets given in the robot frame (see ArmKinematics.ik)."""
        inv = np.linalg.inv(self.bases[arm])
        p = (inv[:3, :3] @ np.asarray(target_pos, float)[..., None])[..., 0] + inv[:3, 3]
        if kw.get("target_axis") is not None:
            kw["target_axis"] = (inv[:3, :3] @ np.asarray(kw["target_axis"], float)[..., None])[..., 0]
        if kw.get("target_rot") is not None:
            kw["target_rot"] = inv[:3, :3] @ np.asarray(kw["target_rot"], float)
        return self.arm.ik(p, q0, **kw)


def flange_pose_mm_deg(q_deg: np.ndarray, model: DualArmModel = DEFAULT_MODEL) -> tuple[np.ndarray, np.ndarray]:
    """One arm's flange pose in its own base frame, as JAKA's kine_forward reports it (tool 0).

    Returns (position mm (3,), fixed X-Y-Z RPY deg (3,)); the wire units live only here.
    """
    kin = ArmKinematics(model.arm, model.tool.length)
    f = kin.flange(np.radians(np.asarray(q_deg, dtype=float)))
    return f[:3, 3] * 1000.0, np.degrees(matrix_to_rpy(f[:3, :3]))
