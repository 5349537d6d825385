"""Scoring a segmenter on labelled photos (`harvest eval-photos`): pixels, fruits and ripeness.

Figures, over every photo scored:
  tomato_iou         pixel IoU of the tomato class (intersections and unions summed over photos)
  fruit_recall       labelled fruits larger than `min_fruit_px`² visible pixels (COCO's "small"
                     limit at 32 px) matched one-to-one to a predicted fruit at IoU ≥ 0.5
                     (greedy, best IoU first)
  fruit_precision    predicted fruits of that size matched to a labelled fruit
  ripeness_accuracy  matched fruits whose predicted stage is the labelled one (fruits whose
                     class names no stage are left out)
  ripe_gate          per probability of ripe required (`harvest.ripe_min_probability`), the
                     matched unripe fruits still called ripe and the share of ripe ones kept
  ms_per_image       segmenter time per photo (preprocessing, network, instances), median
Labels are drawn at the photo's own size; a labelled fruit's pixels are those it shows (a larger
fruit drawn behind a smaller one loses the overlap, controller.photos.LabelledPhoto.labels).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from controller.classes import CLASS_BRANCH, CLASS_TOMATO, RIPENESS
from controller.photos import LabelledPhoto
from controller.segmentation import FruitDetection, OnnxSegmenter, Segmentation

MATCH_IOU = 0.5
MIN_FRUIT_PX = 32  # a fruit counts when it shows more than this squared (px)


def match_fruits(truth: np.ndarray, pred: np.ndarray, min_px: int = MIN_FRUIT_PX) -> dict:
    """Greedy one-to-one matching of labelled (`truth`) and predicted (`pred`) instance maps
    (int, 0 = none, same size) at IoU ≥ MATCH_IOU. Returns the counted fruits on both sides and
    the matches {truth id: (pred id, IoU)}."""
    t = truth.ravel().astype(np.int64)
    p = pred.ravel().astype(np.int64)
    nt, np_ = int(t.max()) + 1, int(p.max()) + 1
    t_area = np.bincount(t, minlength=nt)
    p_area = np.bincount(p, minlength=np_)
    both = (t > 0) & (p > 0)
    inter = np.bincount(t[both] * np_ + p[both], minlength=nt * np_).reshape(nt, np_)
    union = t_area[:, None] + p_area[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    counted_t = [k for k in range(1, nt) if t_area[k] > min_px**2]
    counted_p = [k for k in range(1, np_) if p_area[k] > min_px**2]
    pairs = sorted(((iou[a, b], a, b) for a in range(1, nt) for b in range(1, np_) if iou[a, b] >= MATCH_IOU),
                   reverse=True)
    used_t, used_p, matches = set(), set(), {}
    for v, a, b in pairs:
        if a in used_t or b in used_p:
            continue
        used_t.add(a)
        used_p.add(b)
        matches[a] = (b, float(v))
    return {"truth": counted_t, "pred": counted_p, "matches": matches}


#: the probabilities of ripe `ripe_gate` tries (controller.segmentation.FruitDetection.stage)
RIPE_GATES = (0.5, 0.6, 0.7, 0.8, 0.9)


def ripe_gate(pairs: list[tuple[str, FruitDetection]], gates: tuple[float, ...] = RIPE_GATES) -> dict:
    """What requiring a mean probability of ripe does to matched fruits (`pairs`: labelled stage,
    detection): per gate, the unripe ones (labelled green or turning) still called ripe, and the
    share of the labelled ripe ones still called ripe."""
    unripe = [f for lab, f in pairs if lab != "ripe"]
    ripe = [f for lab, f in pairs if lab == "ripe"]
    return {"unripe": len(unripe), "ripe": len(ripe),
            **{f"{g:.2f}": {"unripe_called_ripe": sum(f.stage(g) == "ripe" for f in unripe),
                            "ripe_kept": sum(f.stage(g) == "ripe" for f in ripe) / len(ripe) if ripe else float("nan")}
               for g in gates}}


def class_mask_png(seg: Segmentation) -> np.ndarray:
    """The 8-bit mask written for a photo: 0 background, 1 tomato, 2 peduncle."""
    out = np.zeros(seg.mask.shape, np.uint8)
    out[seg.mask == CLASS_TOMATO] = 1
    out[seg.mask == CLASS_BRANCH] = 2
    return out


def score_photos(segmenter: OnnxSegmenter, photos: list[LabelledPhoto], masks_out: Path | None = None,
                 min_fruit_px: int = MIN_FRUIT_PX, progress=None) -> tuple[dict, list[tuple]]:
    """Score `segmenter` on `photos`; write each predicted mask to `masks_out/<photo name>.png`
    when given. Returns (figures, per-photo (photo, rgb, prediction, labelled instances) of the
    first few for a picture). A photo that cannot be read is named in figures["problems"]."""
    inter = union = 0
    n_truth = n_pred = n_match = n_match_p = 0
    r_conf = np.zeros((len(RIPENESS), len(RIPENESS)), np.int64)
    times, shown, problems, pairs = [], [], [], []
    if masks_out is not None:
        masks_out.mkdir(parents=True, exist_ok=True)
    for i, photo in enumerate(photos):
        try:
            rgb = photo.read_rgb()
        except ValueError as exc:
            problems.append(str(exc))
            continue
        h, w = rgb.shape[:2]
        t0 = time.perf_counter()
        seg = segmenter.segment(rgb)
        times.append(1000 * (time.perf_counter() - t0))
        cls, inst, ripe = photo.labels(w, h)
        pt, tt = seg.mask == CLASS_TOMATO, cls == CLASS_TOMATO
        inter += int((pt & tt).sum())
        union += int((pt | tt).sum())
        m = match_fruits(inst, seg.instances, min_fruit_px)
        n_truth += len(m["truth"])
        n_pred += len(m["pred"])
        n_match_p += sum(1 for b, _ in m["matches"].values() if b in set(m["pred"]))
        for a in m["truth"]:
            if a not in m["matches"]:
                continue
            n_match += 1
            labelled = photo.fruits[a - 1].ripeness
            got = seg.fruit(m["matches"][a][0])
            if labelled is not None and got is not None:
                r_conf[RIPENESS.index(labelled), RIPENESS.index(got.ripeness)] += 1
                pairs.append((labelled, got))
        if masks_out is not None:
            cv2.imwrite(str(masks_out / f"{photo.image.name}.png"), class_mask_png(seg))
        if len(shown) < 6:
            shown.append((photo, rgb, seg, inst))
        if progress:
            progress(i + 1, len(photos))
    figures = {
        "images": len(times),
        "tomato_iou": inter / union if union else float("nan"),
        "fruit_recall": n_match / n_truth if n_truth else float("nan"),
        "fruit_precision": n_match_p / n_pred if n_pred else float("nan"),
        "ripeness_accuracy": float(np.trace(r_conf) / r_conf.sum()) if r_conf.sum() else float("nan"),
        "ms_per_image": float(np.median(times)) if times else float("nan"),
        "fruits_labelled": n_truth, "fruits_predicted": n_pred, "fruits_matched": n_match,
        "ripeness_confusion": {"rows_labelled_cols_predicted": list(RIPENESS), "counts": r_conf.tolist()},
        "ripe_gate": ripe_gate(pairs),
        "min_fruit_px": min_fruit_px, "match_iou": MATCH_IOU, "problems": problems,
    }
    return figures, shown


_COLOURS = {"green": (60, 200, 60), "turning": (255, 170, 0), "ripe": (255, 40, 40)}


def outline_picture(shown: list[tuple], path: Path, tile_height: int = 360) -> None:
    """A PNG of photos side by side: labelled fruits outlined white, predicted fruits in their
    ripeness colour (green / orange / red) with the stage's initial, peduncle pixels blue."""
    tiles = []
    for photo, rgb, seg, inst in shown:
        img = rgb.copy()
        img[seg.mask == CLASS_BRANCH] = (0.5 * img[seg.mask == CLASS_BRANCH] + [0, 0, 127]).astype(np.uint8)
        for k in range(1, int(inst.max()) + 1):
            cs, _ = cv2.findContours((inst == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, cs, -1, (255, 255, 255), 2)
        for f in seg.fruits:
            cs, _ = cv2.findContours((seg.instances == f.id).astype(np.uint8), cv2.RETR_EXTERNAL,
                                     cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, cs, -1, _COLOURS[f.ripeness], 2)
            cv2.putText(img, f.ripeness[0].upper(), (int(f.centroid[0]) - 6, int(f.centroid[1]) + 6),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.7, _COLOURS[f.ripeness], 2)
        s = tile_height / img.shape[0]
        tile = cv2.resize(img, (int(img.shape[1] * s), tile_height), interpolation=cv2.INTER_AREA)
        cv2.putText(tile, photo.image.name[:28], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
        tiles.append(tile)
    if not tiles:
        return
    row = np.concatenate(tiles, axis=1)
    legend = np.zeros((28, row.shape[1], 3), np.uint8)
    cv2.putText(legend, "white: labelled fruit   green/orange/red: predicted fruit and its ripeness   blue: "
                "predicted peduncle", (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([row, legend], 0), cv2.COLOR_RGB2BGR))
