"""Scoring of the shipped perception on frames rendered from scene seeds (never from files).

`eval_segmenter`: confusion-matrix metrics of the ONNX segmenter at camera resolution.
`bench_perception`: segmenter → `controller.perception.Localizer` → errors against the true tomato
centre, radius and branch grasp point, and the time of each stage (`harvest bench perception`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from controller.classes import CLASS_TOMATO, RIPENESS
from controller.perception import Localizer, NoTarget
from controller.segmentation import CLASSES, OnnxSegmenter, confusion, seg_metrics
from controller.stats import EVAL_KEYS, summarise
from sim import MODELS
from sim.dataset import FrameRenderer, visible_fraction

#: m: a located centre this near a fruit of the scene's truss is that fruit (another truss's fruits lie
#: farther off)
ON_TRUSS_M = 0.02

DEFAULT_SEGMENTER = MODELS / "segmenter.onnx"


def off_segment(point, a, b) -> float:
    """Distance (m) of `point` from the segment a-b (m)."""
    p, a, b = (np.asarray(v, float) for v in (point, a, b))
    t = float(np.clip((p - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _pct(v) -> dict:
    """The evaluation summary (median, p95, max, mean) plus p50 and p99; {} for no values."""
    v = np.asarray(v, float)
    return summarise(v, (*EVAL_KEYS, "p50", "p99")) if v.size else {}


def eval_segmenter(seeds: list[int], model: str | Path = DEFAULT_SEGMENTER, progress: bool = True,
                   tier: str = "simple", depth: bool = True) -> dict:
    """Class metrics at camera resolution over frames of `seeds` (with or without the depth channel),
    and the ripeness of every rendered fruit the segmenter finds as an instance (IoU ≥ 0.5)."""
    from tqdm import tqdm

    from controller.photo_eval import match_fruits, ripe_gate

    seg = OnnxSegmenter(model)
    conf = np.zeros((len(CLASSES), len(CLASSES)), np.int64)
    r_conf = np.zeros((len(RIPENESS), len(RIPENESS)), np.int64)
    fruits = matched = 0
    pairs = []
    t0 = time.perf_counter()
    with FrameRenderer(tier) as r:
        for seed in tqdm(seeds, desc="eval-seg", disable=not progress, mininterval=5):
            s = r.render(seed)
            out = seg.segment(s.frame.rgb, s.frame.depth if depth else None)
            conf += confusion(out.mask, s.frame.mask)
            table = s.truth["instances"]
            truth = np.where(s.frame.mask == CLASS_TOMATO, s.frame.instances, 0)
            m = match_fruits(truth, out.instances, min_px=8)
            fruits += len(m["truth"])
            for a in m["truth"]:
                if a in m["matches"] and table.get(str(a), {}).get("ripeness") in RIPENESS:
                    matched += 1
                    got = out.fruit(m["matches"][a][0])
                    r_conf[RIPENESS.index(table[str(a)]["ripeness"]), RIPENESS.index(got.ripeness)] += 1
                    pairs.append((table[str(a)]["ripeness"], got))
    out = seg_metrics(conf)
    out.update({"frames": len(seeds), "seeds": [seeds[0], len(seeds)], "tier": tier, "depth": depth,
                "model": Path(model).name, "model_sha256": seg.card.get("sha256"), "resolution": [640, 480],
                "confusion": conf.tolist(),
                "fruits_shown": fruits, "fruit_recall": matched / fruits if fruits else float("nan"),
                "ripeness_accuracy": float(np.trace(r_conf) / r_conf.sum()) if r_conf.sum() else float("nan"),
                "ripeness_confusion": {"rows_rendered_cols_predicted": list(RIPENESS), "counts": r_conf.tolist()},
                "ripe_gate": ripe_gate(pairs),
                "wall_s": time.perf_counter() - t0,
                "note": "synthetic frames rendered by sim/dataset.py, not real photos; fruits showing more than "
                        "8x8 px counted, matched at IoU >= 0.5"})
    return out


def bench_perception(seeds: list[int], model: str | Path = DEFAULT_SEGMENTER, progress: bool = True,
                     mask_source: str = "segmenter", tier: str = "simple") -> dict:
    """Localisation errors (mm) and stage times (ms) over frames of `seeds`. On a truss the tomato
    error is to the nearest fruit of the truss (the localizer takes the best-seen fruit, not
    necessarily the scene's target), and the branch error counts only when that fruit is the
    target (its grasp point is the scene's)."""
    from tqdm import tqdm

    seg = OnnxSegmenter(model) if mask_source == "segmenter" else None
    rec: dict[str, list] = {k: [] for k in ("tomato_mm", "branch_mm", "off_segment_mm", "radius_mm", "seg_ms", "geo_ms", "dist",
                                            "visible", "total_ms")}
    failures: dict[str, int] = {}
    chose_target = on_truss = 0
    with FrameRenderer(tier) as r:
        warm = r.render(seeds[0]).frame  # imports and first-call allocations stay out of the timings
        Localizer(warm.intrinsics, warm.cam_to_robot).locate(warm.depth, warm.mask)
        if seg is not None:
            seg(warm.rgb, warm.depth)
        for seed in tqdm(seeds, desc="bench perception", disable=not progress, mininterval=5):
            s = r.render(seed)
            f = s.frame
            loc = Localizer(f.intrinsics, f.cam_to_robot)
            depth_mm = np.clip(np.round(f.depth * 1000), 0, 65535).astype(np.uint16)
            t0 = time.perf_counter()
            mask = seg(f.rgb, depth_mm) if seg is not None else f.mask
            t1 = time.perf_counter()
            res = loc.locate(depth_mm, mask)
            t2 = time.perf_counter()
            rec["seg_ms"].append((t1 - t0) * 1e3)
            rec["geo_ms"].append((t2 - t1) * 1e3)
            rec["total_ms"].append((t2 - t0) * 1e3)
            if isinstance(res, NoTarget):
                failures[res.reason] = failures.get(res.reason, 0) + 1
                continue
            t = s.truth
            fruits = t.get("fruits") or [{"center": t["tomato_center"], "radius": t["tomato_radius"]}]
            err = [float(np.linalg.norm(res.tomato_center - np.array(f["center"]))) for f in fruits]
            k = int(np.argmin(err))
            target = k == t.get("target", 0)
            chose_target += int(target)
            on_truss += int(err[k] < ON_TRUSS_M)
            rec["tomato_mm"].append(1e3 * err[k])
            if target:
                rec["branch_mm"].append(1e3 * float(np.linalg.norm(res.branch_point - t["branch_point"])))
            if "grasp_segment" in t and err[k] < ON_TRUSS_M:  # any fruit of the truss: its one grasp segment
                rec["off_segment_mm"].append(1e3 * off_segment(res.branch_point, *t["grasp_segment"]))
            rec["radius_mm"].append(1e3 * abs(res.tomato_radius - fruits[k]["radius"]))
            rec["dist"].append(t["tomato_distance"])
            rec["visible"].append(visible_fraction(s))
    dist = np.array(rec["dist"])
    band = (dist >= 0.4) & (dist <= 0.8)
    tom = np.array(rec["tomato_mm"])
    out = {
        "frames": len(seeds), "seeds": [seeds[0], len(seeds)], "tier": tier, "mask_source": mask_source,
        "located": len(rec["tomato_mm"]), "chose_scene_target": chose_target,
        "chose_a_fruit_of_the_scene_truss": on_truss, "no_target": failures,
        "tomato_center_error_mm": _pct(tom), "branch_point_error_mm": _pct(rec["branch_mm"]),
        "branch_point_off_grasp_segment_mm": _pct(rec["off_segment_mm"]),
        "branch_point_off_grasp_segment_over_10mm": int((np.asarray(rec["off_segment_mm"]) > 10).sum()),
        "radius_error_mm": _pct(rec["radius_mm"]),
        "tomato_center_error_mm_0.4_0.8m": _pct(tom[band]) if band.any() else {},
        "frames_in_0.4_0.8m": int(band.sum()),
        "segment_ms": _pct(rec["seg_ms"]), "geometry_ms": _pct(rec["geo_ms"]), "total_ms": _pct(rec["total_ms"]),
        "model": Path(model).name if seg is not None else None,
        "note": "synthetic frames rendered by sim/dataset.py, not real photos; times on this machine",
    }
    vis = np.array(rec["visible"])
    if vis.size:
        out["tomato_center_error_mm_visible_ge_0.7"] = _pct(tom[vis >= 0.7])
    return out
