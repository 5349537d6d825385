"""Labelled photo sets in the formats people label in, read into one type (`PhotoSet`).

Formats: Supervisely (`meta.json`, `img/NAME`, `ann/NAME.json`; polygon and bitmap objects), YOLO-seg (`images/NAME`,
`labels/NAME.txt` with normalised polygons, `classes.txt` or `data.yaml`) and COCO segmentation
(one JSON file of `images`, `annotations`, `categories`; polygons or run-length masks).

Every labelled class maps to a pixel class (controller.classes): a fruit class (anything that is
not a plant part or the background) → tomato, with its ripeness from the class name
(`ripeness_of_label`); peduncle / branch → branch; leaves, stems and the rest → background. A
broken file costs only its own photo: it is named in `PhotoSet.problems` and the others load.
Coordinates are photo pixels (x right, y down).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from controller.classes import CLASS_BACKGROUND, CLASS_BRANCH, CLASS_TOMATO, RIPENESS

FORMATS = ("supervisely", "yolo-seg", "coco")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_GREEN = {"green", "unripe", "immature", "raw", "breaker0"}
_TURNING = {"half", "turning", "breaker", "pink", "semi", "halfripe", "partially", "partial", "orange", "light"}
_RIPE = {"ripe", "ripened", "fully", "red", "mature", "riped"}
_BRANCH = {"peduncle", "branch", "truss", "rachis"}
_BACKGROUND = {"background", "leaf", "leaves", "stem", "flower", "calyx", "pedicel", "wire", "ignore", "other"}


class PhotoSetError(ValueError):
    """A photo set that cannot be read at all (no photos, unknown format, unreadable class list)."""


def _tokens(label: str) -> set[str]:
    return {t for t in re.split(r"[^a-z0-9]+", label.lower()) if t}


def ripeness_of_label(label: str) -> str | None:
    """The ripeness stage a class name says (green / turning / ripe), or None."""
    t = _tokens(label)
    if t & _GREEN:
        return "green"
    if t & _TURNING:
        return "turning"
    if t & _RIPE:
        return "ripe"
    return None


def pixel_class_of_label(label: str) -> int:
    """The pixel class (controller.classes) a labelled class maps to."""
    t = _tokens(label)
    if t & _BRANCH:
        return CLASS_BRANCH
    if t & _BACKGROUND and ripeness_of_label(label) is None:
        return CLASS_BACKGROUND
    return CLASS_TOMATO


@dataclass(frozen=True)
class LabelledObject:
    """One labelled object: its outline(s) or its own mask, its set's class name, and what that maps to."""

    label: str
    pixel_class: int
    ripeness: str | None  # one of RIPENESS, for fruits whose class says it
    polygons: tuple[np.ndarray, ...] = ()  # each (n, 2) float px; holes in `holes`
    holes: tuple[np.ndarray, ...] = ()
    mask: np.ndarray | None = None  # (height, width) bool, for run-length labels

    def area_mask(self, width: int, height: int, scale_x: float = 1.0, scale_y: float = 1.0) -> np.ndarray:
        """The object's pixels (bool) in an image of `width`×`height` scaled from the photo."""
        if self.mask is not None:
            m = self.mask.astype(np.uint8)
            if m.shape != (height, width):
                m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
            return m.astype(bool)
        out = np.zeros((height, width), np.uint8)
        s = np.array([scale_x, scale_y])
        cv2.fillPoly(out, [np.round(p * s).astype(np.int32) for p in self.polygons], 1)
        if self.holes:
            cv2.fillPoly(out, [np.round(p * s).astype(np.int32) for p in self.holes], 0)
        return out.astype(bool)


@dataclass
class LabelledPhoto:
    """A photo file and its labelled objects."""

    image: Path
    width: int  # px, as the labels were drawn
    height: int
    objects: list[LabelledObject] = field(default_factory=list)

    @property
    def fruits(self) -> list[LabelledObject]:
        return [o for o in self.objects if o.pixel_class == CLASS_TOMATO]

    def read_rgb(self) -> np.ndarray:
        """The photo as (h, w, 3) uint8 RGB; ValueError names the file when it cannot be read."""
        bgr = cv2.imread(str(self.image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{self.image}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def labels(self, width: int | None = None, height: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(class mask uint8, instance ids int32 (0 none, k = fruits[k-1]), ripeness ids int8 (−1 none))
        at `width`×`height` (default: the labels' own size). Larger objects are drawn first, so a
        small fruit in front of a large one keeps its pixels."""
        w, h = width or self.width, height or self.height
        sx, sy = w / self.width, h / self.height
        cls = np.zeros((h, w), np.uint8)
        inst = np.zeros((h, w), np.int32)
        ripe = np.full((h, w), -1, np.int8)
        masks = [(o, o.area_mask(w, h, sx, sy)) for o in self.objects]
        fruit_id = {id(o): k for k, o in enumerate(self.fruits, start=1)}
        for o, m in sorted(masks, key=lambda om: -int(om[1].sum())):
            if o.pixel_class == CLASS_BACKGROUND:
                continue
            cls[m] = o.pixel_class
            if o.pixel_class == CLASS_TOMATO:
                inst[m] = fruit_id[id(o)]
                ripe[m] = -1 if o.ripeness is None else RIPENESS.index(o.ripeness)
            else:
                inst[m] = 0
                ripe[m] = -1
        return cls, inst, ripe


@dataclass
class PhotoSet:
    """The photos of a folder that could be read, and what went wrong with the others."""

    root: Path
    format: str
    photos: list[LabelledPhoto]
    problems: list[str] = field(default_factory=list)  # "<file>: <why>", one per photo left out
    classes: list[str] = field(default_factory=list)  # the set's own class names


def detect_format(root: Path) -> str:
    """The format of a labelled folder, from its layout."""
    root = Path(root)
    if (root / "meta.json").is_file() and (root / "ann").is_dir():
        return "supervisely"
    if (root / "labels").is_dir() and (root / "images").is_dir():
        return "yolo-seg"
    if root.is_file() and root.suffix == ".json" or _coco_file(root) is not None:
        return "coco"
    raise PhotoSetError(f"{root}: not a Supervisely (meta.json, ann/), YOLO-seg (images/, labels/) or COCO "
                        "(a JSON of images/annotations/categories) folder; name the format with --format")


def read_photos(root: str | Path, fmt: str | None = None) -> PhotoSet:
    """Read a labelled folder (or, for COCO, a JSON file) in `fmt` (default: detected)."""
    root = Path(root)
    if not root.exists():
        raise PhotoSetError(f"{root}: no such folder")
    fmt = fmt or detect_format(root)
    if fmt not in FORMATS:
        raise PhotoSetError(f"unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    reader = {"supervisely": _read_supervisely, "yolo-seg": _read_yolo, "coco": _read_coco}[fmt]
    out = reader(root)
    if not out.photos:
        why = "; ".join(out.problems[:3]) or "no labelled photos found"
        raise PhotoSetError(f"{root}: no photo could be read as {fmt} ({why})")
    return out


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not valid JSON ({exc})") from None


def _points(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3 or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} is not a list of at least 3 finite [x, y] points")
    return a


def _object(label: str, polygons=(), holes=(), mask=None) -> LabelledObject:
    return LabelledObject(label, pixel_class_of_label(label), ripeness_of_label(label)
                          if pixel_class_of_label(label) == CLASS_TOMATO else None,
                          tuple(polygons), tuple(holes), mask)


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("not a readable image")
    return int(img.shape[1]), int(img.shape[0])


# ---------------------------------------------------------------------- Supervisely
def _read_supervisely(root: Path) -> PhotoSet:
    try:
        meta = _json(root / "meta.json")
        classes = [c["title"] for c in meta["classes"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise PhotoSetError(f"{root / 'meta.json'}: not a Supervisely project meta ({exc})") from None
    img_dir = root / "img"
    photos, problems = [], []
    for ann_path in sorted((root / "ann").glob("*.json")):
        image = img_dir / ann_path.name[: -len(".json")]
        try:
            if not image.is_file():
                raise ValueError(f"its photo {image.name} is missing")
            ann = _json(ann_path)
            w, h = int(ann["size"]["width"]), int(ann["size"]["height"])
            objs = []
            for k, o in enumerate(ann["objects"]):
                kind = o.get("geometryType", "polygon")
                if kind == "bitmap":
                    objs.append(_object(str(o["classTitle"]), mask=_supervisely_bitmap(o["bitmap"], w, h, k)))
                    continue
                if kind != "polygon":
                    continue  # rectangles, points, lines: no outline to score a mask against
                pts = o["points"]
                objs.append(_object(str(o["classTitle"]), [_points(pts["exterior"], f"objects[{k}].exterior")],
                                    [_points(p, f"objects[{k}].interior") for p in pts.get("interior", [])]))
            photos.append(LabelledPhoto(image, w, h, objs))
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(f"{ann_path}: {exc}")
    return PhotoSet(root, "supervisely", photos, problems, classes)


def _supervisely_bitmap(bitmap: dict, width: int, height: int, k: int) -> np.ndarray:
    """A Supervisely bitmap object (base64 of a zlib-compressed PNG, placed at `origin`) → mask."""
    import base64
    import zlib

    try:
        png = zlib.decompress(base64.b64decode(bitmap["data"]))
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        x0, y0 = (int(v) for v in bitmap["origin"])
    except (KeyError, TypeError, ValueError, zlib.error) as exc:
        raise ValueError(f"objects[{k}].bitmap is not a base64 zlib PNG with an origin ({exc})") from None
    if img is None:
        raise ValueError(f"objects[{k}].bitmap is not a PNG")
    m = (img[..., -1] if img.ndim == 3 else img) > 0
    out = np.zeros((height, width), bool)
    y1, x1 = min(height, y0 + m.shape[0]), min(width, x0 + m.shape[1])
    if x0 < 0 or y0 < 0 or x1 <= x0 or y1 <= y0:
        raise ValueError(f"objects[{k}].bitmap lies outside the {width}x{height} photo")
    out[y0:y1, x0:x1] = m[: y1 - y0, : x1 - x0]
    return out


# ---------------------------------------------------------------------- YOLO-seg
def _yolo_classes(root: Path) -> list[str]:
    txt = root / "classes.txt"
    if txt.is_file():
        return [ln.strip() for ln in txt.read_text().splitlines() if ln.strip()]
    for name in ("data.yaml", "dataset.yaml"):
        y = root / name
        if y.is_file():
            return _yaml_names(y)
    raise PhotoSetError(f"{root}: no classes.txt or data.yaml with the class names")


def _yaml_names(path: Path) -> list[str]:
    """The `names:` of a YOLO data.yaml: an inline list, a block list, or an id: name map."""
    lines = path.read_text().splitlines()
    for i, ln in enumerate(lines):
        m = re.match(r"^names\s*:\s*(.*)$", ln)
        if not m:
            continue
        rest = m.group(1).strip()
        if rest.startswith("["):
            return [s.strip().strip("'\"") for s in rest.strip("[]").split(",") if s.strip()]
        names: dict[int, str] = {}
        for j, sub in enumerate(lines[i + 1:]):
            if not sub.startswith((" ", "\t")) or not sub.strip():
                break
            item = sub.strip()
            km = re.match(r"^(\d+)\s*:\s*(.+)$", item)
            if km:
                names[int(km.group(1))] = km.group(2).strip().strip("'\"")
            elif item.startswith("-"):
                names[len(names)] = item[1:].strip().strip("'\"")
        if names:
            return [names[k] for k in sorted(names)]
    raise PhotoSetError(f"{path}: no `names:` list")


def _read_yolo(root: Path) -> PhotoSet:
    classes = _yolo_classes(root)
    photos, problems = [], []
    images = sorted(p for p in (root / "images").rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    for image in images:
        rel = image.relative_to(root / "images").with_suffix(".txt")
        label = root / "labels" / rel
        try:
            w, h = _image_size(image)
            objs = []
            text = label.read_text() if label.is_file() else ""  # no label file: a photo without fruit
            for n, line in enumerate(text.splitlines(), 1):
                vals = line.split()
                if not vals:
                    continue
                cid = int(vals[0])
                if not 0 <= cid < len(classes):
                    raise ValueError(f"line {n}: class {cid} is not in the {len(classes)} classes")
                xy = np.asarray([float(v) for v in vals[1:]])
                if len(xy) % 2 or not np.all((xy >= -0.01) & (xy <= 1.01)):
                    raise ValueError(f"line {n}: coordinates must be normalised x y pairs")
                pts = _points(xy.reshape(-1, 2) * [w, h], f"line {n}")
                objs.append(_object(classes[cid], [pts]))
            photos.append(LabelledPhoto(image, w, h, objs))
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            problems.append(f"{label if label.exists() else image}: {exc}")
    return PhotoSet(root, "yolo-seg", photos, problems, classes)


# ---------------------------------------------------------------------- COCO
def _coco_file(root: Path) -> Path | None:
    if root.is_file():
        return root
    if not root.is_dir():
        return None
    cands = sorted(root.glob("*.json")) + sorted((root / "annotations").glob("*.json"))
    for c in cands:
        try:
            head = c.read_text()[:4096]
        except (OSError, UnicodeDecodeError):
            continue
        if '"images"' in head or '"annotations"' in head or '"categories"' in head:
            return c
    return cands[0] if len(cands) == 1 else None


def rle_decode(counts, height: int, width: int) -> np.ndarray:
    """A COCO run-length mask (counts as a list, or the compressed string) → (height, width) bool."""
    if isinstance(counts, str):
        counts = _rle_from_string(counts)
    runs = np.asarray(counts, dtype=np.int64)
    if runs.ndim != 1 or np.any(runs < 0) or runs.sum() != height * width:
        raise ValueError(f"run-length counts do not cover {width}×{height} pixels")
    flat = np.repeat(np.arange(len(runs)) % 2, runs).astype(bool)
    return flat.reshape(width, height).T  # column-major, as COCO stores it


def _rle_from_string(s: str) -> list[int]:
    """COCO's compressed RLE string: 5-bit groups (+48), a continuation bit, deltas after the 2nd."""
    counts: list[int] = []
    i = 0
    while i < len(s):
        x, k, more = 0, 0, True
        while more:
            if i >= len(s):
                raise ValueError("compressed run-length string ends inside a number")
            c = ord(s[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _read_coco(root: Path) -> PhotoSet:
    path = _coco_file(root)
    if path is None:
        raise PhotoSetError(f"{root}: no COCO annotation JSON found")
    try:
        d = _json(path)
        cats = {int(c["id"]): str(c["name"]) for c in d["categories"]}
        images = {int(i["id"]): i for i in d["images"]}
        anns = d["annotations"]
    except (ValueError, KeyError, TypeError) as exc:
        raise PhotoSetError(f"{path}: not a COCO segmentation file ({exc})") from None
    base = path.parent.parent if path.parent.name == "annotations" else path.parent
    by_image: dict[int, list] = {k: [] for k in images}
    problems: list[str] = []
    for n, a in enumerate(anns):
        try:
            iid = int(a["image_id"])
            if iid not in images:
                raise ValueError(f"image_id {iid} is not in images")
            by_image[iid].append(a)
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(f"{path}: annotations[{n}]: {exc}")
    photos = []
    for iid, info in images.items():
        try:
            name = str(info["file_name"])
            if ".." in Path(name).parts:
                raise ValueError(f"file name {name!r} leaves the folder")
            image = next((p for p in (base / name, base / "images" / name, path.parent / name) if p.is_file()), None)
            if image is None:
                raise ValueError(f"its photo {name} is missing")
            w, h = int(info["width"]), int(info["height"])
            objs = []
            for a in by_image[iid]:
                label = cats[int(a["category_id"])]
                seg = a["segmentation"]
                if isinstance(seg, list):
                    polys = [_points(np.asarray(p, float).reshape(-1, 2), f"annotation {a.get('id')}") for p in seg]
                    objs.append(_object(label, polys))
                elif isinstance(seg, dict):
                    rh, rw = (int(v) for v in seg.get("size", (h, w)))
                    objs.append(_object(label, mask=rle_decode(seg["counts"], rh, rw)))
                else:
                    raise ValueError(f"annotation {a.get('id')}: segmentation is neither polygons nor RLE")
            photos.append(LabelledPhoto(image, w, h, objs))
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(f"{path}: image {info.get('file_name', iid)}: {exc}")
    return PhotoSet(root, "coco", photos, problems, sorted(cats.values()))


def split_of(photo: LabelledPhoto, val_share: float = 0.2) -> str:
    """"val" or "train" for a photo, from a hash of its file stem before any '_jpg.rf.' suffix, so
    the same photo exported twice (Roboflow renames) lands on the same side in every set."""
    import hashlib

    stem = photo.image.name.split("_jpg.rf.")[0].split(".")[0]
    h = int(hashlib.sha256(stem.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return "val" if h < val_share else "train"
