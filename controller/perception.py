"""3-D localisation of the tomato and the branch grasp point from a class mask and depth (no torch).

masked depth → point cloud (camera frame) → robot frame through the camera extrinsic →
cleaning (voxel down-sampling, statistical outliers, DBSCAN clusters, Open3D) →
tomato: RANSAC + geometric least-squares sphere fit (the camera sees only the front half; a
centroid would sit ~2r/3 too close) → branch: RANSAC line on the branch points near the chosen
tomato, refined by a fixed-radius circle fit across the axis (the visible surface is offset from
the axis), and the grasp point `controller.task.branch_grasp_point` above the tomato.

Several tomatoes in view: the candidate with the most inlier points wins (the largest, least
occluded fruit), ties to the nearest. Every result has a confidence; a poor fit is
`NoTarget(reason)`, never a guess.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

# Open3D's OpenMP threads would otherwise spin for a while after each call, on the cores the
# 30 Hz loop and the arm streams need right after perception; set before Open3D loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from controller.camera_model import Intrinsics, backproject
from controller.classes import CLASS_BRANCH, CLASS_TOMATO, RIPENESS
from controller.task import branch_grasp_point, branch_line_distance


@dataclass(frozen=True)
class PerceptionConfig:
    voxel: float = 0.005  # m, tomato points (a 5 cm sphere keeps ~600 surface voxels)
    branch_voxel: float = 0.003  # m, branch points (a 12 mm stem needs the finer grid)
    outlier_neighbors: int = 16
    outlier_std: float = 2.0
    cluster_eps: float = 0.012  # m
    cluster_min_points: int = 15
    tomato_radius: tuple[float, float] = (0.022, 0.070)  # m, plausible radii (fruit Ø 44-140 mm)
    sphere_inlier: float = 0.003  # m
    min_tomato_points: int = 40
    max_sphere_rms: float = 0.004  # m
    branch_radius: float = 0.00625  # m, prior (Ø 10-15 mm)
    branch_search: float = 0.30  # m around the tomato
    attach_radius: float = 0.05  # m: a fruit whose surface is this close to a peduncle point hangs from it
    line_inlier: float = 0.006  # m from the RANSAC line
    min_branch_points: int = 25
    min_range: float = 0.15  # m, depth window of the camera
    max_range: float = 2.0
    #: m from the robot frame's origin (between the arm bases): a fruit farther out is out of both
    #: arms' useful reach (a JAKA Zu 5 reaches 0.95 m from its base, 0.3 m to the side), e.g. on
    #: the row behind, and is not a candidate
    max_reach: float = 0.85
    #: m: the peduncle of the chosen truss is the branch points joined to its fruit, through gaps
    #: (a fruit in front of it, a leaf) up to this wide and through the fruits hanging from it
    truss_gap: float = 0.025
    #: m: the fruits of one truss lie within this much of each other sideways (|Δy|), and a later
    #: fruit of a held truss within this much of the hold; the next plant in the row stands
    #: 0.25-0.40 m beside it
    truss_halfwidth: float = 0.22
    #: m: a fruit seen again this near where an earlier look saw it is that fruit (a truss sways
    #: when a fruit is picked from it)
    remember_radius: float = 0.04
    #: m: the grasp point is refitted on the branch points this near it (the peduncle's grasp
    #: segment; the first line is fitted where the truss's peduncle shows most, often the rachis
    #: below, whose bend tilts the line's far end off the segment)
    grasp_refit_radius: float = 0.05
    grasp_refit_iters: int = 2
    #: rad: a refitted line this far from the first is another branch (the stem), and is not taken
    grasp_refit_max_angle: float = math.radians(30.0)
    #: m: nor one whose distance to the fruit differs by more than this from the first line's (the
    #: fruit hangs from the grasp segment's lower end, so both pass it at the same distance)
    grasp_refit_gap_tol: float = 0.015
    ransac_iters: int = 200  # sphere hypotheses
    line_iters: int = 100  # branch-line hypotheses
    seed: int = 0


@dataclass
class Target:
    """Where to grasp (m, robot frame), with fit quality."""

    tomato_center: np.ndarray
    tomato_radius: float
    branch_point: np.ndarray
    branch_axis: np.ndarray
    confidence: float
    details: dict = field(default_factory=dict)


@dataclass
class NoTarget:
    reason: str
    seen: dict = field(default_factory=dict)  # fruits seen per ripeness stage (none of them may be picked)


def _validate(depth: np.ndarray, mask: np.ndarray, intr: Intrinsics) -> str | None:
    if not isinstance(depth, np.ndarray) or not isinstance(mask, np.ndarray):
        return "depth and mask must be arrays"
    if depth.ndim != 2 or mask.shape != depth.shape:
        return f"depth {getattr(depth, 'shape', None)} and mask {getattr(mask, 'shape', None)} must be the same 2-D size"
    if depth.shape != (intr.height, intr.width):
        return f"frame is {depth.shape[1]}x{depth.shape[0]}, the camera is {intr.width}x{intr.height}"
    if depth.dtype not in (np.uint16, np.float32, np.float64):
        return f"depth dtype {depth.dtype} is not uint16 mm or float m"
    if not np.issubdtype(mask.dtype, np.integer):
        return f"mask dtype {mask.dtype} is not an integer class map"
    return None


def depth_in_metres(depth: np.ndarray) -> np.ndarray:
    """uint16 mm → float m; float stays m. Non-finite and non-positive values become 0 (no return)."""
    d = depth * np.float32(1e-3) if depth.dtype == np.uint16 else depth.astype(np.float32)
    d[~np.isfinite(d) | (d <= 0)] = 0.0
    return d


def _to_robot(points: np.ndarray, cam_to_robot: np.ndarray) -> np.ndarray:
    return points @ cam_to_robot[:3, :3].T + cam_to_robot[:3, 3]


def warm_up() -> None:
    """Import Open3D and run its point-cloud steps once (~1-3 s on first use): done at start-up,
    so the first PERCEIVE of a harvest does not pay for it against its time-out."""
    rng = np.random.default_rng(0)
    _clean(rng.normal(0.0, 0.05, (400, 3)) + [0.6, 0.0, 0.4], PerceptionConfig(), 0.004)


def _clean(points: np.ndarray, cfg: PerceptionConfig, voxel: float) -> list[np.ndarray]:
    """Down-sample to `voxel` m, drop statistical outliers and split into DBSCAN clusters (largest first)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc = pc.voxel_down_sample(voxel)
    if len(pc.points) >= cfg.outlier_neighbors + 1:
        pc, _ = pc.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std)
    pts = np.asarray(pc.points)
    if len(pts) < cfg.cluster_min_points:
        return []
    labels = np.asarray(pc.cluster_dbscan(cfg.cluster_eps, cfg.cluster_min_points))
    clusters = [pts[labels == k] for k in range(labels.max() + 1)] if labels.size and labels.max() >= 0 else []
    return sorted(clusters, key=len, reverse=True)


def fit_sphere_algebraic(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares of |p|² = 2 p·c + k; r = sqrt(k + |c|²)."""
    a = np.hstack([2 * p, np.ones((len(p), 1))])
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    return c, float(np.sqrt(max(sol[3] + c @ c, 0.0)))


def fit_sphere_geometric(p: np.ndarray, c: np.ndarray, r: float, iters: int = 15) -> tuple[np.ndarray, float, float]:
    """Gauss-Newton on Σ(|p − c| − r)²; returns centre, radius and rms residual (m)."""
    x = np.append(c, r)
    for _ in range(iters):
        d = p - x[:3]
        n = np.linalg.norm(d, axis=1)
        n = np.maximum(n, 1e-9)
        res = n - x[3]
        jac = np.hstack([-d / n[:, None], -np.ones((len(p), 1))])
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        x += step
        if np.abs(step).max() < 1e-7:
            break
    res = np.linalg.norm(p - x[:3], axis=1) - x[3]
    return x[:3], float(x[3]), float(np.sqrt(np.mean(res**2)))


def fit_tomato(points: np.ndarray, cfg: PerceptionConfig, rng: np.random.Generator) -> dict | None:
    """RANSAC sphere (4-point algebraic fits) then a geometric refinement on the inliers."""
    n = len(points)
    if n < cfg.min_tomato_points:
        return None
    lo, hi = cfg.tomato_radius
    # all RANSAC hypotheses at once: spheres through 4 random points (|p|² = 2p·c + k)
    idx = rng.integers(0, n, (cfg.ransac_iters, 4))  # a repeated point makes a singular system: skipped
    q = points[idx]  # (iters, 4, 3)
    a = np.concatenate([2 * q, np.ones(q.shape[:2] + (1,))], axis=2)
    b = np.sum(q * q, axis=2)
    det_ok = np.abs(np.linalg.det(a)) > 1e-12
    sol = np.zeros((len(a), 4))
    sol[det_ok] = np.linalg.solve(a[det_ok], b[det_ok][..., None])[..., 0]
    c = sol[:, :3]
    r = np.sqrt(np.maximum(sol[:, 3] + np.sum(c * c, axis=1), 0.0))
    ok = det_ok & (r >= lo) & (r <= hi)
    best, best_in = None, None
    if ok.any():
        sub = points if n <= 600 else points[rng.choice(n, 600, replace=False)]
        d = np.abs(np.linalg.norm(sub[None, :, :] - c[ok][:, None, :], axis=2) - r[ok][:, None])
        k = int(np.argmax((d < cfg.sphere_inlier).sum(axis=1)))
        cb, rb = c[ok][k], r[ok][k]
        best = (cb, rb)
        best_in = np.abs(np.linalg.norm(points - cb, axis=1) - rb) < cfg.sphere_inlier
    if best is None or best_in.sum() < cfg.min_tomato_points:
        return None
    c, r = fit_sphere_algebraic(points[best_in])
    c, r, rms = fit_sphere_geometric(points[best_in], c, r)
    if not (lo <= r <= hi):
        return None
    return {"center": c, "radius": r, "rms": rms, "inliers": int(best_in.sum()), "points": n}


def fit_branch_axis(points: np.ndarray, cam_pos: np.ndarray, cfg: PerceptionConfig,
                    rng: np.random.Generator) -> dict | None:
    """RANSAC line, PCA on the inliers, then the axis moved off the visible surface by a circle fit."""
    n = len(points)
    if n < cfg.min_branch_points:
        return None
    pairs = rng.integers(0, n, (cfg.line_iters, 2))  # a repeated point gives length 0: skipped
    d = points[pairs[:, 1]] - points[pairs[:, 0]]
    length = np.linalg.norm(d, axis=1)
    keep = length >= 0.02
    best_in = None
    if keep.any():
        d = d[keep] / length[keep][:, None]
        p0 = points[pairs[keep, 0]]
        sub = points if n <= 400 else points[rng.choice(n, 400, replace=False)]
        v = sub[None, :, :] - p0[:, None, :]
        along = np.einsum("hnk,hk->hn", v, d)
        dist = np.linalg.norm(v - along[..., None] * d[:, None, :], axis=2)
        k = int(np.argmax((dist < cfg.line_inlier).sum(axis=1)))
        w = points - p0[k]
        best_in = np.linalg.norm(w - np.outer(w @ d[k], d[k]), axis=1) < cfg.line_inlier
    if best_in is None or best_in.sum() < cfg.min_branch_points:
        return None
    p = points[best_in]
    mean = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - mean, full_matrices=False)
    axis = vt[0] / np.linalg.norm(vt[0])
    if axis[2] < 0:
        axis = -axis
    # circle of known radius across the axis: start behind the visible surface, away from the camera
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    q = np.stack([(p - mean) @ u, (p - mean) @ w], axis=1)
    away = mean - cam_pos
    away = away - (away @ axis) * axis
    away /= max(np.linalg.norm(away), 1e-9)
    c = np.array([away @ u, away @ w]) * cfg.branch_radius * 0.64  # half-arc centroid sits 2r/π in front
    r = cfg.branch_radius
    for _ in range(10):
        dq = q - c
        nrm = np.maximum(np.linalg.norm(dq, axis=1), 1e-9)
        res = nrm - r
        jac = -dq / nrm[:, None]
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c += np.clip(step, -r, r)
        if np.abs(step).max() < 1e-7:
            break
    if np.linalg.norm(c) > 3 * r:
        c = c / np.linalg.norm(c) * 3 * r  # a thin, noisy arc cannot move the axis further than this
    point = mean + c[0] * u + c[1] * w
    along = (p - mean) @ axis
    extent = float(along.max() - along.min())
    return {"point": point, "axis": axis, "inliers": int(best_in.sum()), "points": n, "length": extent,
            "linearity": float(s[0] / max(s.sum(), 1e-12))}


def refit_grasp(grasp: np.ndarray, axis: np.ndarray, points: np.ndarray, tomato: dict, cam: np.ndarray,
                cfg: PerceptionConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The grasp point (m) and branch axis refitted on the branch `points` around `grasp`, up to
    `cfg.grasp_refit_iters` times; a refit that finds no line there, or one that is not the same
    branch (`grasp_refit_max_angle`, `grasp_refit_gap_tol`), keeps what it has."""
    gap = float(branch_line_distance(grasp, axis, tomato["center"]))
    for _ in range(cfg.grasp_refit_iters):
        near = points[np.linalg.norm(points - grasp, axis=1) < cfg.grasp_refit_radius]
        line = fit_branch_axis(near, cam, cfg, rng)
        if line is None or line["linearity"] < 0.6:
            break
        if float(np.arccos(min(1.0, abs(float(line["axis"] @ axis))))) > cfg.grasp_refit_max_angle or \
                abs(float(branch_line_distance(line["point"], line["axis"], tomato["center"])) - gap) > cfg.grasp_refit_gap_tol:
            break
        grasp = branch_grasp_point(tomato["center"], tomato["radius"], line["point"], line["axis"])
        axis = line["axis"]
    return grasp, axis


def _stages(fits: list[dict], ripeness: np.ndarray | None, shape: tuple, stage_of) -> dict[str, int]:
    """Sets each fit's "ripeness" (`stage_of(fit, ripeness)`, "unknown" when none) and returns the
    fits per stage; {} without a ripeness map of the mask's `shape`."""
    if ripeness is None or ripeness.shape != shape:
        return {}
    for f in fits:
        f["ripeness"] = stage_of(f, ripeness) or "unknown"
    return _count(fits)


def _count(fits: list[dict]) -> dict[str, int]:
    """Fits per ripeness stage (those that have one)."""
    seen: dict[str, int] = {}
    for f in fits:
        if "ripeness" in f:
            seen[f["ripeness"]] = seen.get(f["ripeness"], 0) + 1
    return seen


def _nothing_to_pick(seen: dict[str, int], pick: Sequence[str], where: str) -> NoTarget:
    listed = ", ".join(f"{n} {k}" for k, n in sorted(seen.items()))
    return NoTarget(f"no fruit ripe enough to pick {where} ({listed}; picking {', '.join(pick)})", seen=seen)


def _at_most(points: np.ndarray, n: int) -> np.ndarray:
    """`points` thinned evenly to at most `n`."""
    return points[np.linspace(0, len(points) - 1, min(len(points), n)).astype(int)]


def _confidence(fit: dict, cfg: PerceptionConfig) -> float:
    """A sphere fit's confidence, 0-1: its inliers (150 and more: full) and its rms."""
    return min(1.0, fit["inliers"] / 150.0) * max(0.0, 1.0 - fit["rms"] / cfg.max_sphere_rms)


def _memo(fit: dict, confidence: float) -> dict:
    """What a truss's memory keeps of a fit: centre (m), radius (m), ripeness, confidence."""
    return {"center": np.asarray(fit["center"], float), "radius": float(fit["radius"]),
            "ripeness": fit.get("ripeness"), "confidence": float(confidence)}


def _gap(points: np.ndarray, fruit: dict) -> float:
    """m from a fitted fruit's surface to the nearest of `points` (negative: inside it)."""
    return float(np.min(np.linalg.norm(points - fruit["center"], axis=1))) - fruit["radius"]


class Localizer:
    """Turns (depth, class mask) frames into a `Target` or a `NoTarget`."""

    def _disk(self, fit: dict) -> tuple[float, float, float, np.ndarray] | None:
        """A fitted sphere's projected disk: centre u, v (px), radius (px) and the centre in the
        camera frame (m); None behind the camera."""
        inv = np.linalg.inv(self.cam_to_robot)
        c = inv[:3, :3] @ fit["center"] + inv[:3, 3]
        if c[2] <= 0:
            return None
        rad = self.intr.fx * fit["radius"] / c[2]
        return self.intr.fx * c[0] / c[2] + self.intr.cx, self.intr.fy * c[1] / c[2] + self.intr.cy, rad, c

    def _disk_consistent(self, fit: dict, tomato_px: np.ndarray, depth: np.ndarray) -> bool:
        """The fitted sphere must agree with the image: inside its projected disk the camera must not
        see *through* it (depth well behind the sphere's front on non-tomato pixels; leaves in front
        of it are fine, so occluded fruit passes), some of the disk must be tomato, and the tomato
        pixels right around the disk must not extend far beyond it."""
        disk = self._disk(fit)
        if disk is None:
            return False
        u, v, rad, c = disk
        h, w = tomato_px.shape
        x0, x1 = int(max(0, np.floor(u - 1.6 * rad))), int(min(w, np.ceil(u + 1.6 * rad) + 1))
        y0, y1 = int(max(0, np.floor(v - 1.6 * rad))), int(min(h, np.ceil(v + 1.6 * rad) + 1))
        if x0 >= x1 or y0 >= y1:
            return False
        tomato_px, depth = tomato_px[y0:y1, x0:x1], depth[y0:y1, x0:x1]  # the disk and its ring only
        vs, us = np.ogrid[y0:y1, x0:x1]
        r2 = (us - u) ** 2 + (vs - v) ** 2
        inside = r2 <= (0.9 * rad) ** 2
        n_in = int(inside.sum())
        if n_in == 0:
            return False
        rho2 = r2[inside] * (c[2] / self.intr.fx) ** 2  # m², lateral offset from the centre
        front = c[2] - np.sqrt(np.maximum(fit["radius"] ** 2 - rho2, 0.0))
        d_in = depth[inside]
        through = (d_in > front + 0.015) & ~tomato_px[inside]
        seen_tomato = int(tomato_px[inside].sum())
        ring = int(tomato_px[(r2 > (1.15 * rad) ** 2) & (r2 <= (1.6 * rad) ** 2)].sum())
        area = np.pi * rad**2
        return int(through.sum()) <= 0.15 * n_in and seen_tomato >= 0.08 * n_in and ring <= 0.3 * area

    def __init__(self, intrinsics: Intrinsics, cam_to_robot: np.ndarray, config: PerceptionConfig | None = None) -> None:
        self.intr = intrinsics
        self.cam_to_robot = np.asarray(cam_to_robot, dtype=float)
        if self.cam_to_robot.shape != (4, 4) or not np.all(np.isfinite(self.cam_to_robot)):
            raise ValueError("camera extrinsic must be a finite 4x4 matrix")
        self.cfg = config or PerceptionConfig()

    def _fit_ripeness(self, fit: dict, ripeness: np.ndarray) -> str | None:
        """The ripeness stage most of the fruit pixels inside a fitted sphere's projected disk
        have in `ripeness` (RIPENESS ids, −1 none), or None when none has one."""
        disk = self._disk(fit)
        if disk is None:
            return None
        u, v, rad, _ = disk
        h, w = ripeness.shape
        x0, x1 = int(max(0, np.floor(u - rad))), int(min(w, np.ceil(u + rad) + 1))
        y0, y1 = int(max(0, np.floor(v - rad))), int(min(h, np.ceil(v + rad) + 1))
        if x0 >= x1 or y0 >= y1:
            return None
        vs, us = np.ogrid[y0:y1, x0:x1]
        r = ripeness[y0:y1, x0:x1][((us - u) ** 2 + (vs - v) ** 2) <= rad**2]
        r = r[r >= 0]
        return RIPENESS[int(np.bincount(r, minlength=len(RIPENESS)).argmax())] if len(r) else None

    def _choose(self, fits: list[dict], pickable: list[dict], pts_b: np.ndarray, cam: np.ndarray,
                front: tuple[np.ndarray, list[dict]] | None = None) -> dict | None:
        """The fruit to pick, of `pickable` (those of `fits` at a stage that may be picked): of the
        truss in front of the robot (`_front_truss`, or `front` when given), the highest, which on
        a truss is the one nearest the stem and the first to ripen; None when the truss in front
        has none to pick. With no fruit hanging from a peduncle, the best-seen pickable fruit (most
        sphere inliers, then the nearest)."""
        _, truss = front if front is not None else self._front_truss(fits, pts_b)
        if truss:
            ids = {id(f) for f in truss}
            mine = [f for f in pickable if id(f) in ids]
            return max(mine, key=lambda f: float(f["center"][2])) if mine else None
        return max(pickable, key=lambda f: (f["inliers"], -np.linalg.norm(f["center"] - cam)))

    def _front_truss(self, fits: list[dict], pts_b: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        """The truss in front of the robot (the platform stops before it): the one the fruit
        nearest the robot's midplane (smallest |y|) of those hanging from a peduncle, at any
        stage, hangs from (a neighbouring plant's truss beside it may hang higher, or be riper).
        Returns its peduncle points (m) and fruits (`truss_peduncle`); no fruits when none hangs
        from a peduncle."""
        hanging = self._hanging(fits, pts_b)
        if not hanging:
            return np.zeros((0, 3)), []
        return self.truss_peduncle(pts_b, min(hanging, key=lambda f: abs(float(f["center"][1]))), fits)

    def truss_peduncle(self, pts_b: np.ndarray, fruit: dict, fits: list[dict]) -> tuple[np.ndarray, list[dict]]:
        """The truss `fruit` hangs from: its peduncle points (m, robot frame), the branch points
        joined to the fruit through gaps up to `truss_gap` and through the fruits of `fits`
        hanging from what is joined (a fruit hides part of the rachis), within `truss_halfwidth`
        of it sideways, never a neighbouring plant's truss beside it; and its fruits (`fruit`
        first). No points when no branch point lies near the fruit."""
        import open3d as o3d

        cfg = self.cfg
        if not len(pts_b):
            return np.zeros((0, 3)), [fruit]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts_b, float)))
        pts = np.asarray(pc.voxel_down_sample(cfg.branch_voxel).points)
        labels = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
                            .cluster_dbscan(cfg.truss_gap, 3))
        pieces = [pts[labels == k] for k in range(labels.max() + 1)] if labels.size and labels.max() >= 0 else []
        joined: set[int] = set()
        visited, frontier, truss = {id(fruit)}, [fruit], [fruit]
        while frontier:
            f = frontier.pop()
            new = [k for k, piece in enumerate(pieces) if k not in joined and _gap(piece, f) <= cfg.attach_radius]
            joined.update(new)
            for k in new:
                for g in fits:
                    if id(g) not in visited and _gap(pieces[k], g) <= cfg.attach_radius \
                            and abs(float(g["center"][1] - fruit["center"][1])) <= cfg.truss_halfwidth:
                        visited.add(id(g))
                        frontier.append(g)
                        truss.append(g)
        return (np.vstack([pieces[k] for k in sorted(joined)]) if joined else np.zeros((0, 3))), truss

    def _fruits(self, depth: np.ndarray, mask: np.ndarray, ripeness: np.ndarray | None,
                pick: Sequence[str] | None):
        """The fruits in a frame that fit a sphere (dicts with "center" m, "radius" m, fit quality,
        and "ripeness" when a map is given); returns (every fit, those at a stage in `pick`, seen
        per stage, depth m, rng) or a NoTarget that says why there is none."""
        why = _validate(depth, mask, self.intr)
        if why:
            return NoTarget(why)
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        d = depth_in_metres(depth)  # float32 m, 0 = no return or outside the camera's range
        d[(d < cfg.min_range) | (d > cfg.max_range)] = 0.0
        if not d.any():
            return NoTarget("no valid depth in the frame")
        tom_px = mask == CLASS_TOMATO
        if not tom_px.any():
            return NoTarget("no tomato pixels in the mask")
        pts_t = _to_robot(backproject(d, self.intr, tom_px), self.cam_to_robot)
        if len(pts_t) < cfg.min_tomato_points:
            return NoTarget(f"only {len(pts_t)} tomato points with depth")
        fits = [f for f in (fit_tomato(c, cfg, rng) for c in _clean(pts_t, cfg, cfg.voxel)) if f is not None]
        good = [f for f in fits if f["rms"] <= cfg.max_sphere_rms and f["inliers"] >= 0.6 * f["points"]
                and self._disk_consistent(f, tom_px, d)]
        if not good:
            return NoTarget("no tomato cluster fits a sphere of plausible radius")
        near = [f for f in good if float(np.linalg.norm(f["center"])) <= cfg.max_reach]
        if not near:
            return NoTarget(f"no fruit within reach ({len(good)} seen farther than {cfg.max_reach:.2f} m)")
        good = near
        seen = _stages(good, ripeness, mask.shape, self._fit_ripeness)
        pickable = good if pick is None or not seen else [f for f in good if f["ripeness"] in pick]
        return good, pickable, seen, d, rng

    def _hanging(self, fits: list[dict], peduncle: np.ndarray) -> list[dict]:
        """The fits whose surface lies within `attach_radius` of a peduncle point (m)."""
        if not len(peduncle):
            return []
        sub = peduncle[:: max(1, len(peduncle) // 3000)]
        return [f for f in fits if _gap(sub, f) <= self.cfg.attach_radius]

    def locate_on(self, depth: np.ndarray, mask: np.ndarray, peduncle: np.ndarray, grasp: np.ndarray,
                  ripeness: np.ndarray | None = None, pick: Sequence[str] | None = None,
                  order: str = "top-down", tool: np.ndarray | None = None, skip: Sequence[np.ndarray] = (),
                  skip_radius: float = 0.03, remembered: Sequence[dict] = ()) -> Target | NoTarget:
        """The next fruit to pick from a truss already held: of the fruits hanging from `peduncle`
        (its points, m, robot frame, as seen before the hold) at a stage in `pick`, the highest
        ("top-down") or the one nearest `tool` ("nearest", the tomato gripper's position, m),
        leaving those whose centre lies within `skip_radius` (m) of a point in `skip` (fruits
        already tried). The branch target is `grasp`, where the branch arm holds (m); the peduncle
        is not looked for again (the branch gripper hides part of it).

        `remembered`: the truss's fruits as an earlier look saw them (dicts with "center" m,
        "radius" m, "ripeness", "confidence"; `Target.details["truss_fruits"]`). One the camera
        sees again (a fit within `remember_radius`) takes the new fit; one it no longer sees and
        cannot see through where it was (the arm holding the truss stands in front of it, or it
        hangs out of the frame) is still there, moved as the fruits seen again moved; one it sees
        through is gone. When no fruit in view may be picked, the highest (or nearest) remembered
        one still there is the target (details["remembered"] True), unless a fruit at a stage not
        in `pick` hangs against it (a remembered position could take one for the other).
        details["truss_fruits"] is the memory brought up to date."""
        why = _validate(depth, mask, self.intr)
        if why:
            return NoTarget(why)
        found = self._fruits(depth, mask, ripeness, pick)
        fits, pickable = ([], []) if isinstance(found, NoTarget) else found[:2]
        grasp = np.asarray(grasp, float)
        held = np.asarray(peduncle, float).reshape(-1, 3)
        on_truss = [f for f in self._hanging(fits, held)
                    if abs(float(f["center"][1] - grasp[1])) <= self.cfg.truss_halfwidth]
        memory = self._remember(remembered, on_truss, depth)
        seen = _count(on_truss)
        ids = {id(f) for f in on_truss}

        def untried(f: dict) -> bool:
            return all(float(np.linalg.norm(f["center"] - np.asarray(x, float))) > skip_radius for x in skip)

        mine = [f for f in pickable if id(f) in ids]
        hanging = [f for f in mine if untried(f)]
        recalled = [] if hanging else [f for f in memory if f.get("hidden") and untried(f)
                                       and (pick is None or (f.get("ripeness") in pick
                                                             and not self._beside_other_stage(f, memory, pick)))]
        candidates = hanging or recalled
        if not candidates:
            if isinstance(found, NoTarget) and not on_truss:
                return NoTarget(found.reason, seen=found.seen)
            if pick is not None and seen and not mine:
                return _nothing_to_pick(seen, pick, "on the held truss")
            return NoTarget("no fruit to pick hangs from the held truss", seen=seen)
        if order == "nearest" and tool is not None:
            fruit = min(candidates, key=lambda f: float(np.linalg.norm(f["center"] - tool)))
        else:
            fruit = max(candidates, key=lambda f: float(f["center"][2]))
        conf = fruit["confidence"] if "confidence" in fruit else _confidence(fruit, self.cfg)
        return Target(tomato_center=np.asarray(fruit["center"], float), tomato_radius=float(fruit["radius"]),
                      branch_point=grasp, branch_axis=np.zeros(3), confidence=float(conf),
                      details={"tomato": {k: v for k, v in fruit.items() if k != "center"},
                               "tomato_candidates": len(candidates), "seen": seen, "ripeness": fruit.get("ripeness"),
                               "hanging": len(hanging), "remembered": not hanging, "truss_fruits": memory})

    def _beside_other_stage(self, fruit: dict, memory: list[dict], pick: Sequence[str]) -> bool:
        """A fruit of `memory` at a stage not in `pick` touches `fruit`, or nearly (their surfaces
        within `remember_radius`): a remembered position could take one for the other."""
        c = np.asarray(fruit["center"], float)
        return any(f is not fruit and f.get("ripeness") not in pick
                   and float(np.linalg.norm(np.asarray(f["center"], float) - c)) - fruit["radius"] - f["radius"]
                   <= self.cfg.remember_radius for f in memory)

    def _remember(self, remembered: Sequence[dict], now: list[dict], depth: np.ndarray) -> list[dict]:
        """The memory of a truss's fruits brought up to date with the fits `now` on it (see
        `locate_on`): every fit now, and each remembered fruit no fit matches that the camera
        cannot see through (marked "hidden"), moved by the median shift of the remembered fruits
        seen again (the truss swings and sags as its fruits are picked)."""
        memory = [_memo(f, _confidence(f, self.cfg)) for f in now]
        d = depth_in_metres(depth)
        shifts, hidden = [], []
        for r in remembered:
            c = np.asarray(r["center"], float)
            gaps = [float(np.linalg.norm(f["center"] - c)) for f in now]
            if gaps and min(gaps) <= self.cfg.remember_radius:
                shifts.append(now[int(np.argmin(gaps))]["center"] - c)
            elif not self._seen_through(r, d):
                hidden.append({**r, "center": c, "hidden": True})
        if shifts:  # the truss swung or sagged since: the hidden fruits moved with the ones seen
            shift = np.median(np.array(shifts), axis=0)
            for r in hidden:
                r["center"] = r["center"] + shift
        return memory + hidden

    def _seen_through(self, fruit: dict, d: np.ndarray) -> bool:
        """The camera sees past where `fruit` hangs: most valid depths inside its projected disk lie
        beyond its front surface (it is gone). False when the disk is out of the frame, or nothing
        there has a depth, or something nearer stands in front of it."""
        disk = self._disk({"center": np.asarray(fruit["center"], float), "radius": float(fruit["radius"])})
        if disk is None:
            return False
        u, v, rad, c = disk
        h, w = d.shape
        r = max(1.0, 0.6 * rad)
        x0, x1, y0, y1 = int(max(0, u - r)), int(min(w, u + r + 1)), int(max(0, v - r)), int(min(h, v + r + 1))
        if x0 >= x1 or y0 >= y1:
            return False
        vs, us = np.ogrid[y0:y1, x0:x1]
        inside = d[y0:y1, x0:x1][(us - u) ** 2 + (vs - v) ** 2 <= r * r]
        valid = inside[inside > 0]
        if len(valid) < 0.3 * max(len(inside), 1):
            return False
        front = float(c[2]) - float(fruit["radius"])
        return float(np.mean(valid > front + 0.03)) >= 0.6

    def locate(self, depth: np.ndarray, mask: np.ndarray, ripeness: np.ndarray | None = None,
               pick: Sequence[str] | None = None, avoid: Sequence[np.ndarray] = (),
               avoid_radius: float = 0.03) -> Target | NoTarget:
        """The target in one frame. With a `ripeness` map ((h, w) RIPENESS ids per fruit pixel, −1
        none) and the stages to `pick`, only a fruit at one of those stages is chosen; the others
        are counted in the result's details["seen"] (and in the NoTarget's reason when none may be picked).
        A fruit whose centre lies within `avoid_radius` (m) of a point in `avoid` (robot frame, m:
        where a try just failed) is chosen only when the truss offers no other."""
        found = self._fruits(depth, mask, ripeness, pick)
        if isinstance(found, NoTarget):
            return found
        fits, pickable, seen, d, rng = found
        cfg = self.cfg
        cam = self.cam_to_robot[:3, 3]
        br_px = mask == CLASS_BRANCH
        if not br_px.any():
            if pick is not None and seen and not pickable:
                return _nothing_to_pick(seen, pick, "in view")
            return NoTarget("no branch pixels in the mask")
        pts_b = _to_robot(backproject(d, self.intr, br_px), self.cam_to_robot)
        front = self._front_truss(fits, pts_b)
        peduncle, truss = front
        others = [f for f in pickable if all(float(np.linalg.norm(f["center"] - np.asarray(x, float))) > avoid_radius
                                             for x in avoid)]
        tomato = (self._choose(fits, others, pts_b, cam, front) if others else None) or \
            (self._choose(fits, pickable, pts_b, cam, front) if pickable else None)
        if truss:  # the fruits of the truss in front
            seen = _count(truss)
        if tomato is None:
            return _nothing_to_pick(seen, pick or (), "on the truss in front" if truss else "in view")
        near = pts_b[np.linalg.norm(pts_b - tomato["center"], axis=1) < cfg.branch_search]
        if len(near) < cfg.min_branch_points:
            return NoTarget(f"only {len(near)} branch points near the tomato")
        clusters = _clean(near, cfg, cfg.branch_voxel)
        if truss and len(peduncle):  # the truss's own peduncle first (largest first), a neighbour's never
            cells = {tuple(k) for k in np.floor(peduncle / 0.01).astype(int)}  # 1 cm cells it covers
            own = [c for c in clusters if any(tuple(k) in cells for k in np.floor(c / 0.01).astype(int))]
            clusters = own or clusters
        branch = None
        for c in clusters:
            branch = fit_branch_axis(c, cam, cfg, rng)
            if branch is not None:
                break
        if branch is None:
            return NoTarget("no straight branch segment near the tomato")
        if branch["linearity"] < 0.6:
            return NoTarget(f"branch points are not line-like (linearity {branch['linearity']:.2f})")
        grasp = branch_grasp_point(tomato["center"], tomato["radius"], branch["point"], branch["axis"])
        grasp, axis = refit_grasp(grasp, branch["axis"], near, tomato, cam, cfg, rng)
        conf_t = _confidence(tomato, cfg)
        conf_b = min(1.0, branch["inliers"] / 80.0) * branch["linearity"]
        return Target(tomato_center=tomato["center"], tomato_radius=tomato["radius"], branch_point=grasp,
                      branch_axis=axis, confidence=float(np.sqrt(max(conf_t, 0) * max(conf_b, 0))),
                      details={"tomato": {k: v for k, v in tomato.items() if k != "center"},
                               "branch": {k: v for k, v in branch.items() if k not in ("point", "axis")},
                               "tomato_candidates": len(pickable), "seen": seen,
                               "ripeness": tomato.get("ripeness"),
                               # the truss's peduncle as seen (m, at most 400 points): the next
                               # fruits of a held truss are the ones hanging from it (`locate_on`)
                               "peduncle_points": _at_most(peduncle if truss else near, 400),
                               # its fruits as seen (`locate_on`'s memory of the truss)
                               "truss_fruits": [_memo(f, _confidence(f, cfg)) for f in (truss or [tomato])]})
