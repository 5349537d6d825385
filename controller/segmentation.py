"""Semantic segmentation shared by training and the robot: classes, input format, metrics, runtime.

The segmenter sees RGB and, when the camera has it, depth. The colour image is resized (area
interpolation) to the working size: half the image's size, or less so that its area stays within
`MAX_AREA`, aspect kept, both sides multiples of 16 (the 640×480 camera frame → 320×240, a
756×1008 photo → 384×512, a 4032×3024 one → 512×384); at that scale a tomato in the camera's
working range and one in a hand-held greenhouse photo both span some 30-60 px. RGB is scaled
to [0, 1] and normalised by `MEAN`/`STD`. A fourth channel holds depth resized with
nearest-neighbour and mapped to (clip(z, 0, 2 m) − 0.7)/0.3, so a missing return (0) reads
−2.33; a photo without depth is all missing returns, and the model is trained to work so
(`depth` is optional everywhere here).

Outputs, all at the working size: `logits` (1, 3, H, W) over `CLASSES`; `ripeness` (1, 3, H, W)
logits over `RIPENESS`, meaningful on tomato pixels; `core` (1, 1, H, W), the logit that a pixel
lies in the inner part of a fruit, which separates touching fruits into instances
(`fruit_instances`). The mask at camera resolution is the argmax of the class logits resized
bilinearly to the frame. All of this is in the model's fingerprint, so a model trained with other
inputs or outputs is refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from controller.classes import CLASS_TOMATO, CLASSES, RIPENESS

INPUT_WIDTH, INPUT_HEIGHT = 320, 240  # px: the working size of the camera's 640×480 frame
SCALE = 0.5  # working size / image size, at most
MAX_AREA = 512 * 384  # px: a larger image is scaled down further (a fruit keeps ~30-60 px across)
SIZE_STEP = 16  # px, the network's total stride
MEAN = (0.485, 0.456, 0.406)  # per RGB channel, after scaling to [0, 1]
STD = (0.229, 0.224, 0.225)
DEPTH_CLIP, DEPTH_MEAN, DEPTH_STD = 2.0, 0.7, 0.3  # m
IN_CHANNELS = 4
OUTPUTS = ("logits", "ripeness", "core")
CORE_THRESHOLD = 0.0  # logit: core probability 0.5
MIN_CORE_PX = 3  # at the working size: smaller core blobs are noise, not fruits
MIN_FRUIT_BLOB_PX = 6  # at the working size: a smaller tomato blob is not a fruit instance


def segmenter_fingerprint() -> dict:
    """What a segmenter must agree on with this code."""
    return {"classes": list(CLASSES), "ripeness": list(RIPENESS), "input_size": f"image x {SCALE}, area <= {MAX_AREA}",
            "size_step": SIZE_STEP, "channels": ["R", "G", "B", "depth (optional)"], "scale": "1/255",
            "mean": list(MEAN), "std": list(STD), "interpolation": "area (colour), nearest (depth)",
            "depth": {"unit": "m", "clip": DEPTH_CLIP, "mean": DEPTH_MEAN, "std": DEPTH_STD, "missing": 0.0},
            "outputs": list(OUTPUTS)}


def working_size(width: int, height: int) -> tuple[int, int]:
    """(w, h) the network sees for an image of `width`×`height` px: the image at half its size, or
    smaller so its area stays within MAX_AREA; aspect kept, sides multiples of 16."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size {width}x{height} is empty")
    s = min(SCALE, float(np.sqrt(MAX_AREA / (width * height))))
    return (max(SIZE_STEP, int(round(width * s / SIZE_STEP)) * SIZE_STEP),
            max(SIZE_STEP, int(round(height * s / SIZE_STEP)) * SIZE_STEP))


def _check(rgb: np.ndarray, depth: np.ndarray | None) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"colour image must be (h, w, 3) uint8, got {getattr(rgb, 'shape', None)} "
                         f"{getattr(rgb, 'dtype', None)}")
    if depth is not None and (not isinstance(depth, np.ndarray) or depth.shape != rgb.shape[:2] or depth.dtype not in (
            np.uint16, np.float32, np.float64)):
        raise ValueError(f"depth must be (h, w) uint16 mm or float m matching the colour image, got "
                         f"{getattr(depth, 'shape', None)} {getattr(depth, 'dtype', None)}")


def depth_channel(depth: np.ndarray | None, size: tuple[int, int] = (INPUT_WIDTH, INPUT_HEIGHT)) -> np.ndarray:
    """Depth (uint16 mm or float m, any size; None = no depth) → the normalised channel at `size` (w, h)."""
    if depth is None:
        return np.full((size[1], size[0]), (0.0 - DEPTH_MEAN) / DEPTH_STD, np.float32)
    # nearest-neighbour first (it picks the same pixels either way), then the arithmetic on the small image
    d = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
    if depth.dtype == np.uint16:
        d *= np.float32(1e-3)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return (np.minimum(d, DEPTH_CLIP) - DEPTH_MEAN) / DEPTH_STD


#: the colour normalisation as one multiply-add per channel: v · _SCALE + _OFFSET
_SCALE = (1.0 / (255.0 * np.asarray(STD, np.float64))).astype(np.float32)
_OFFSET = (-np.asarray(MEAN, np.float64) / np.asarray(STD, np.float64)).astype(np.float32)


def preprocess(rgb: np.ndarray, depth: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """RGB uint8 (h, w, 3) [+ depth (h, w)] → normalised (1, 4, H, W) float32 at the working size."""
    _check(rgb, depth)
    size = working_size(rgb.shape[1], rgb.shape[0])
    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    if out is None or out.shape != (1, IN_CHANNELS, size[1], size[0]):
        out = np.empty((1, IN_CHANNELS, size[1], size[0]), np.float32)
    for c, plane in enumerate(cv2.split(small)):  # (v / 255 − mean) / std, one plane at a time, into `out`
        np.multiply(plane, _SCALE[c], out=out[0, c], casting="unsafe")
        out[0, c] += _OFFSET[c]
    out[0, 3] = depth_channel(depth, size)
    return out


def logits_to_mask(logits: np.ndarray, height: int, width: int) -> np.ndarray:
    """(3, h, w) logits → (height, width) uint8 class mask (bilinear logits, then argmax)."""
    hwc = np.ascontiguousarray(logits.transpose(1, 2, 0), dtype=np.float32)
    if hwc.shape[:2] != (height, width):
        hwc = cv2.resize(hwc, (width, height), interpolation=cv2.INTER_LINEAR)
    l0, l1, l2 = hwc[..., 0], hwc[..., 1], hwc[..., 2]  # three comparisons beat argmax over a short axis
    mask = (l1 > l0).astype(np.uint8)
    mask[l2 > np.maximum(l0, l1)] = 2
    return mask


@dataclass
class FruitDetection:
    """One fruit instance seen by the segmenter (pixels of the frame it was found in)."""

    id: int  # its value in `Segmentation.instances`
    ripeness: str  # one of RIPENESS
    ripeness_probs: tuple[float, float, float]
    pixels: int
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive)
    centroid: tuple[float, float]  # u, v

    def stage(self, min_ripe: float = 0.0) -> str:
        """Its ripeness, "ripe" only when the mean probability of ripe is at least `min_ripe`
        (a ripe call less sure than that is "turning": a harvester that must not pick unripe
        fruit leaves it)."""
        if self.ripeness == "ripe" and self.ripeness_probs[RIPENESS.index("ripe")] < min_ripe:
            return "turning"
        return self.ripeness


@dataclass
class Segmentation:
    """A frame's class mask, its fruit instances and their ripeness, at the frame's size."""

    mask: np.ndarray  # (h, w) uint8 class ids
    instances: np.ndarray  # (h, w) int32: 0 no fruit, k = the fruit with id k
    fruits: list[FruitDetection] = field(default_factory=list)

    def ripeness_map(self, min_ripe: float = 0.0) -> np.ndarray:
        """(h, w) int8: the ripeness id (RIPENESS) of each fruit's pixels, −1 elsewhere; a fruit is
        ripe only with a mean probability of ripe of at least `min_ripe` (`FruitDetection.stage`)."""
        lut = np.full(int(self.instances.max()) + 1, -1, np.int8)
        for f in self.fruits:
            lut[f.id] = RIPENESS.index(f.stage(min_ripe))
        return lut[self.instances]

    def fruit(self, fid: int) -> FruitDetection | None:
        return next((f for f in self.fruits if f.id == fid), None)


def fruit_instances(tomato: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Fruit instances (h, w) int32, numbered 1.., from a tomato mask (bool) and core logits (h, w).

    Each connected blob of core pixels (at least MIN_CORE_PX) inside a tomato blob seeds one fruit,
    and every pixel of that tomato blob joins its nearest seed; a tomato blob without a seed is one
    fruit."""
    tomato = tomato.astype(np.uint8)
    out = np.zeros(tomato.shape, np.int32)
    n_blob, blobs, boxes, _ = cv2.connectedComponentsWithStats(tomato, connectivity=8)
    seeds = ((core > CORE_THRESHOLD) & (tomato > 0)).astype(np.uint8)
    n_seed, seed_ids, seed_stats, _ = cv2.connectedComponentsWithStats(seeds, connectivity=8)
    big = seed_stats[:, cv2.CC_STAT_AREA] >= MIN_CORE_PX
    big[0] = False
    seed_ids = np.where(big[seed_ids], seed_ids, 0)
    nxt = 1
    for b in range(1, n_blob):
        if boxes[b, cv2.CC_STAT_AREA] < MIN_FRUIT_BLOB_PX:
            continue  # specks are not fruits
        x, y, w, h = boxes[b, :4]
        blob = blobs[y:y + h, x:x + w] == b
        ids = np.where(blob, seed_ids[y:y + h, x:x + w], 0)
        mine = np.unique(ids[ids > 0])
        sub = out[y:y + h, x:x + w]
        if len(mine) <= 1:
            sub[blob] = nxt
            nxt += 1
            continue
        # every pixel of the blob → its nearest seed pixel (of this blob) → that seed's fruit
        _, near = cv2.distanceTransformWithLabels((ids == 0).astype(np.uint8), cv2.DIST_L2, 5,
                                                  labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(ids)
        lut = np.zeros(int(near.max()) + 1, np.int32)
        lut[near[ys, xs]] = ids[ys, xs]
        fruit_of_seed = {int(k): nxt + i for i, k in enumerate(mine)}
        relabel = np.zeros(int(mine.max()) + 1, np.int32)
        for k, v in fruit_of_seed.items():
            relabel[k] = v
        sub[blob] = relabel[lut[near]][blob]
        nxt += len(mine)
    return out


def describe_fruits(instances: np.ndarray, ripeness_logits: np.ndarray) -> list[FruitDetection]:
    """Per instance (ids of `instances`, (h, w)): ripeness from the mean softmax of `ripeness_logits`
    (3, h, w) over its pixels, its size, box and centroid (one pass over the pixels)."""
    n = int(instances.max())
    if n == 0:
        return []
    flat = instances.ravel()
    e = np.exp(ripeness_logits - ripeness_logits.max(0, keepdims=True))
    prob = (e / e.sum(0, keepdims=True)).reshape(len(RIPENESS), -1)
    counts = np.bincount(flat, minlength=n + 1)
    sums = np.stack([np.bincount(flat, weights=prob[k], minlength=n + 1) for k in range(len(RIPENESS))], 1)
    h, w = instances.shape
    vs, us = np.divmod(np.arange(h * w), w)
    su = np.bincount(flat, weights=us, minlength=n + 1)
    sv = np.bincount(flat, weights=vs, minlength=n + 1)
    lo_u, lo_v = np.full(n + 1, w), np.full(n + 1, h)
    hi_u, hi_v = np.full(n + 1, -1), np.full(n + 1, -1)
    np.minimum.at(lo_u, flat, us)
    np.minimum.at(lo_v, flat, vs)
    np.maximum.at(hi_u, flat, us)
    np.maximum.at(hi_v, flat, vs)
    out = []
    for k in np.nonzero(counts[1:])[0] + 1:
        p = sums[k] / counts[k]
        out.append(FruitDetection(int(k), RIPENESS[int(np.argmax(p))], tuple(float(v) for v in p), int(counts[k]),
                                  (int(lo_u[k]), int(lo_v[k]), int(hi_u[k]) + 1, int(hi_v[k]) + 1),
                                  (float(su[k] / counts[k]), float(sv[k] / counts[k]))))
    return out


def segmentation_from_outputs(logits: np.ndarray, ripeness: np.ndarray, core: np.ndarray,
                              height: int, width: int) -> Segmentation:
    """The network's outputs ((3|3|1, H, W) at the working size) → a `Segmentation` at `width`×`height`.
    Instances are found at the working size and scaled up inside the full-size tomato mask."""
    mask = logits_to_mask(logits, height, width)
    small_tomato = logits_to_mask(logits, logits.shape[1], logits.shape[2]) == CLASS_TOMATO
    small_inst = fruit_instances(small_tomato, core[0])
    fruits_small = describe_fruits(small_inst, ripeness)
    inst = cv2.resize(small_inst, (width, height), interpolation=cv2.INTER_NEAREST)
    full_tomato = mask == CLASS_TOMATO
    if small_inst.max() == 0:
        inst = np.zeros((height, width), np.int32)
    else:
        missing = full_tomato & (inst == 0)
        if missing.any():  # tomato edge pixels the nearest-neighbour scaling left out
            _, near = cv2.distanceTransformWithLabels((inst == 0).astype(np.uint8), cv2.DIST_L2, 3,
                                                      labelType=cv2.DIST_LABEL_PIXEL)
            ys, xs = np.nonzero(inst)
            lut = np.zeros(int(near.max()) + 1, np.int32)
            lut[near[ys, xs]] = inst[ys, xs]
            inst = np.where(missing, lut[near], inst)
        inst[~full_tomato] = 0
    sx, sy = width / logits.shape[2], height / logits.shape[1]
    fruits = []
    counts = np.bincount(inst.ravel(), minlength=int(inst.max()) + 1)
    for f in fruits_small:
        px = int(counts[f.id]) if f.id < len(counts) else 0
        if px == 0:
            continue
        x0, y0, x1, y1 = f.bbox
        fruits.append(FruitDetection(f.id, f.ripeness, f.ripeness_probs, px,
                                     (int(x0 * sx), int(y0 * sy), int(np.ceil(x1 * sx)), int(np.ceil(y1 * sy))),
                                     ((f.centroid[0] + 0.5) * sx - 0.5, (f.centroid[1] + 0.5) * sy - 0.5)))
    return Segmentation(mask, inst, fruits)


# ---------------------------------------------------------------------- metrics
def confusion(pred: np.ndarray, truth: np.ndarray, n: int = len(CLASSES)) -> np.ndarray:
    """n×n confusion matrix, rows = true class, columns = predicted class (pixel counts)."""
    t = truth.astype(np.int64).ravel()
    p = pred.astype(np.int64).ravel()
    ok = (t >= 0) & (t < n) & (p >= 0) & (p < n)
    return np.bincount(n * t[ok] + p[ok], minlength=n * n).reshape(n, n)


def seg_metrics(conf: np.ndarray) -> dict:
    """mIoU, pixel accuracy, Cohen's kappa and per-class IoU from a confusion matrix."""
    conf = conf.astype(np.float64)
    total = conf.sum()
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    acc = float(tp.sum() / total) if total else float("nan")
    pe = float((conf.sum(0) * conf.sum(1)).sum() / total**2) if total else float("nan")
    kappa = (acc - pe) / (1 - pe) if total and pe < 1 else float("nan")
    return {"miou": float(np.nanmean(iou)), "pixel_accuracy": acc, "kappa": float(kappa),
            "iou": {c: float(v) for c, v in zip(CLASSES, iou)}, "pixels": int(total)}


# ---------------------------------------------------------------------- runtime
class OnnxSegmenter:
    """RGB(-D) frame → class mask (`__call__`) or a full `Segmentation` (`segment`), through the
    checked ONNX model, at any image size (the working size follows the image).

    Two intra-op threads by default: perception runs in PERCEIVE, outside the 30 Hz cycle, when
    nothing else on the robot PC needs the second core."""

    def __init__(self, path: str | Path, threads: int = 2, trusted_keys: Sequence[str] | None = None) -> None:
        from controller.runtime import ModelError, open_checked

        self.path = Path(path)
        self.session, fp, self.card = open_checked(self.path, threads, trusted_keys)
        expected = segmenter_fingerprint()
        diffs = [k for k in expected if fp.get(k) != expected[k]]
        if diffs:
            raise ModelError(f"{self.path.name}: trained with a different {', '.join(diffs)} than this software; "
                             "refusing it (install the segmenter shipped with this version, or retrain and export)")
        names = [o.name for o in self.session.get_outputs()]
        if names != list(OUTPUTS):
            raise ModelError(f"{self.path.name}: outputs {names}, expected {list(OUTPUTS)}")
        self.fingerprint = fp
        self._in = self.session.get_inputs()[0].name
        self._buf = np.zeros((1, IN_CHANNELS, INPUT_HEIGHT, INPUT_WIDTH), np.float32)
        self._camera = self._camera_session(threads)
        for _ in range(2):  # warm-up
            out = self._camera.run(None, {self._in: self._buf})
        shapes = [o.shape[:2] for o in out]
        if shapes != [(1, len(CLASSES)), (1, len(RIPENESS)), (1, 1)] or not all(np.all(np.isfinite(o)) for o in out):
            raise ModelError(f"{self.path.name}: its warm-up output is not finite logits of {len(CLASSES)} classes, "
                             f"{len(RIPENESS)} ripeness stages and a fruit core")

    def _camera_session(self, threads: int):
        """A second session planned for the camera's working size (INPUT_WIDTH×INPUT_HEIGHT): the
        graph's free height and width pinned, which ONNX Runtime runs faster than the general one
        (which serves every other size)."""
        import onnxruntime as ort

        from controller.runtime import session_options

        dims = self.session.get_inputs()[0].shape
        if not (isinstance(dims[2], str) and isinstance(dims[3], str)):
            return self.session  # a graph of one fixed size
        import hashlib

        from controller.runtime import ModelError

        blob = self.path.read_bytes()  # checked again: the file must still be the one its card names
        if hashlib.sha256(blob).hexdigest() != self.card.get("sha256"):
            raise ModelError(f"{self.path.name}: changed while it was being loaded; refusing it")
        fixed = session_options(threads, {dims[2]: INPUT_HEIGHT, dims[3]: INPUT_WIDTH})
        return ort.InferenceSession(blob, sess_options=fixed, providers=["CPUExecutionProvider"])

    def outputs(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(class logits (3, H, W), ripeness logits (3, H, W), core logit (1, H, W)) at the working size."""
        self._buf = preprocess(rgb, depth, self._buf)
        camera = self._buf.shape[2:] == (INPUT_HEIGHT, INPUT_WIDTH)
        lg, rp, core = (self._camera if camera else self.session).run(None, {self._in: self._buf})
        return lg[0], rp[0], core[0]

    def logits(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        return self.outputs(rgb, depth)[0]

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> Segmentation:
        lg, rp, core = self.outputs(rgb, depth)
        return segmentation_from_outputs(lg, rp, core, rgb.shape[0], rgb.shape[1])

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        return logits_to_mask(self.logits(rgb, depth), rgb.shape[0], rgb.shape[1])
