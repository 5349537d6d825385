"""Labelled photo sets (Supervisely, YOLO-seg, COCO), fruit instances, the photo scores and
`harvest eval-photos`: small label sets written here, the shipped segmenter on them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from controller.classes import CLASS_BRANCH, CLASS_TOMATO
from controller.photo_eval import match_fruits
from controller.photos import (
    PhotoSetError,
    detect_format,
    pixel_class_of_label,
    read_photos,
    ripeness_of_label,
    rle_decode,
    split_of,
)
from controller.segmentation import fruit_instances, segmentation_from_outputs, working_size

ROOT = Path(__file__).resolve().parent.parent
W, H = 120, 90
#: two fruits side by side and one small one (x, y, r px), with their class names
FRUITS = [((35, 45, 20), "b_fully_ripened"), ((78, 45, 20), "b_green"), ((105, 15, 8), "l_half_ripened")]


def _photo(path: Path) -> None:
    img = np.full((H, W, 3), (40, 110, 40), np.uint8)
    for (x, y, r), name in FRUITS:
        colour = {"b_fully_ripened": (30, 30, 220), "b_green": (60, 170, 90), "l_half_ripened": (30, 140, 240)}[name]
        cv2.circle(img, (x, y), r, colour, -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def _circle(x, y, r, n=24):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], 1)


def supervisely(root: Path, names=("a.jpg", "b.jpg")) -> Path:
    (root / "ann").mkdir(parents=True)
    (root / "meta.json").write_text(json.dumps({"classes": [{"title": n} for _, n in FRUITS]}))
    for name in names:
        _photo(root / "img" / name)
        objs = [{"classTitle": n, "geometryType": "polygon",
                 "points": {"exterior": _circle(*c).tolist(), "interior": []}} for c, n in FRUITS]
        (root / "ann" / f"{name}.json").write_text(json.dumps({"size": {"width": W, "height": H}, "objects": objs}))
    return root


def yolo(root: Path) -> Path:
    classes = [n for _, n in FRUITS]
    (root / "labels").mkdir(parents=True)
    (root / "classes.txt").write_text("\n".join(classes) + "\n")
    _photo(root / "images" / "c.jpg")
    lines = [" ".join([str(k)] + [f"{v:.5f}" for v in (_circle(*c) / [W, H]).ravel()]) for k, (c, _) in enumerate(FRUITS)]
    (root / "labels" / "c.txt").write_text("\n".join(lines) + "\n")
    return root


def rle_encode(mask: np.ndarray) -> list[int]:
    flat = mask.T.ravel().astype(np.uint8)  # column-major
    runs, cur, n = [], 0, 0
    for v in flat:
        if v != cur:
            runs.append(n)
            cur, n = v, 0
        n += 1
    runs.append(n)
    return runs


def coco(root: Path) -> Path:
    _photo(root / "images" / "d.jpg")
    anns = []
    for k, (c, name) in enumerate(FRUITS[:2]):
        anns.append({"id": k + 1, "image_id": 7, "category_id": k + 1, "segmentation": [_circle(*c).ravel().tolist()]})
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, FRUITS[2][0][:2], FRUITS[2][0][2], 1, -1)
    anns.append({"id": 3, "image_id": 7, "category_id": 3, "segmentation": {"size": [H, W], "counts": rle_encode(m)},
                 "iscrowd": 1})
    d = {"images": [{"id": 7, "file_name": "d.jpg", "width": W, "height": H}], "annotations": anns,
         "categories": [{"id": k + 1, "name": n} for k, (_, n) in enumerate(FRUITS)]}
    (root / "annotations.json").write_text(json.dumps(d))
    return root


def test_class_names_map_to_pixel_classes_and_ripeness():
    assert [ripeness_of_label(n) for n in ("b_fully_ripened", "l_half_ripened", "b_green", "unripe tomato",
                                           "ripe", "Tomato")] == ["ripe", "turning", "green", "green", "ripe", None]
    assert pixel_class_of_label("tomato") == CLASS_TOMATO and pixel_class_of_label("peduncle") == CLASS_BRANCH
    assert pixel_class_of_label("leaf") == 0 and pixel_class_of_label("l_green") == CLASS_TOMATO


@pytest.mark.parametrize("make, fmt", [(supervisely, "supervisely"), (yolo, "yolo-seg"), (coco, "coco")])
def test_each_format_reads_into_one_type(tmp_path, make, fmt):
    root = make(tmp_path / fmt)
    assert detect_format(root) == fmt
    ps = read_photos(root)
    assert ps.format == fmt and not ps.problems and ps.photos
    p = ps.photos[0]
    assert (p.width, p.height) == (W, H) and len(p.fruits) == 3
    assert sorted(f.ripeness for f in p.fruits) == ["green", "ripe", "turning"]
    cls, inst, ripe = p.labels()
    assert cls.shape == (H, W) and set(np.unique(inst)) == {0, 1, 2, 3}
    for k, ((x, y, r), _) in enumerate(FRUITS, start=1):
        assert inst[y, x] == k and cls[y, x] == CLASS_TOMATO  # each fruit where it was drawn
        assert abs((inst == k).sum() - np.pi * r * r) < 0.2 * np.pi * r * r
    small = p.labels(W // 2, H // 2)[0]  # labels scale with the size asked for
    assert small.shape == (H // 2, W // 2) and small[22, 17] == CLASS_TOMATO


def test_a_broken_file_costs_only_its_photo(tmp_path):
    root = supervisely(tmp_path / "s", names=("a.jpg", "b.jpg", "c.jpg"))
    (root / "ann" / "b.jpg.json").write_text("{not json")
    bad = json.loads((root / "ann" / "c.jpg.json").read_text())
    bad["objects"][0]["points"]["exterior"] = [[1, 2]]
    (root / "ann" / "c.jpg.json").write_text(json.dumps(bad))
    ps = read_photos(root)
    assert [p.image.name for p in ps.photos] == ["a.jpg"]
    assert len(ps.problems) == 2 and "b.jpg.json" in ps.problems[0] and "c.jpg.json" in ps.problems[1]
    y = yolo(tmp_path / "y")
    (y / "labels" / "c.txt").write_text("9 0.1 0.1 0.2 0.2 0.3 0.1\n")
    with pytest.raises(PhotoSetError, match="no photo could be read.*class 9"):
        read_photos(y)
    with pytest.raises(PhotoSetError, match="not a Supervisely"):
        read_photos(tmp_path / "s" / "img")
    with pytest.raises(PhotoSetError, match="no such folder"):
        read_photos(tmp_path / "nowhere")


def test_supervisely_bitmaps_are_masks(tmp_path):
    import base64
    import zlib

    root = supervisely(tmp_path / "s", names=("a.jpg",))
    ann = json.loads((root / "ann" / "a.jpg.json").read_text())
    m = np.zeros((10, 12), np.uint8)
    m[2:8, 3:9] = 255
    data = base64.b64encode(zlib.compress(cv2.imencode(".png", m)[1].tobytes())).decode()
    ann["objects"].append({"classTitle": "b_green", "geometryType": "bitmap", "bitmap": {"data": data, "origin": [100, 70]}})
    (root / "ann" / "a.jpg.json").write_text(json.dumps(ann))
    p = read_photos(root).photos[0]
    assert len(p.fruits) == 4
    _, inst, _ = p.labels()
    assert (inst == 4).sum() == 36 and inst[73, 104] == 4


def test_rle_round_trip_and_compressed_strings():
    m = np.zeros((5, 4), bool)
    m[1:4, 1:3] = True
    assert np.array_equal(rle_decode(rle_encode(m), 5, 4), m)
    def compress(counts):
        out = []
        for i, x in enumerate(counts):
            if i > 2:
                x -= counts[i - 2]
            more = True
            while more:
                c = x & 0x1F
                x >>= 5
                more = (x != -1) if c & 0x10 else (x != 0)
                if more:
                    c |= 0x20
                out.append(chr(c + 48))
        return "".join(out)
    assert np.array_equal(rle_decode(compress(rle_encode(m)), 5, 4), m)
    with pytest.raises(ValueError, match="cover"):
        rle_decode([3, 3], 5, 4)


def test_split_is_stable_across_exports_of_one_photo(tmp_path):
    from controller.photos import LabelledPhoto

    a = LabelledPhoto(Path("laboro/IMG_0984.jpg"), 10, 10)
    b = LabelledPhoto(Path("yolo/IMG_0984_jpg.rf.ba5b94e4.jpg"), 10, 10)
    assert split_of(a) == split_of(b)
    sides = [split_of(LabelledPhoto(Path(f"IMG_{i:04d}.jpg"), 1, 1)) for i in range(400)]
    assert 0.12 < sides.count("val") / 400 < 0.28


def test_touching_fruits_become_two_instances_and_match():
    tomato = np.zeros((60, 100), bool)
    cv2.circle(tomato.view(np.uint8), (30, 30), 15, 1, -1)
    cv2.circle(tomato.view(np.uint8), (55, 30), 15, 1, -1)
    core = np.full(tomato.shape, -5.0, np.float32)
    for x in (30, 55):
        cv2.circle(core, (x, 30), 6, 5.0, -1)
    inst = fruit_instances(tomato, core)
    assert set(np.unique(inst)) == {0, 1, 2} and inst[30, 30] != inst[30, 55]
    no_core = fruit_instances(tomato, np.full(tomato.shape, -5.0, np.float32))
    assert set(np.unique(no_core)) == {0, 1}  # one blob without seeds is one fruit
    truth = np.zeros_like(inst)
    truth[:, :43][tomato[:, :43]] = 1
    truth[:, 43:][tomato[:, 43:]] = 2
    m = match_fruits(truth, inst, min_px=5)
    assert len(m["matches"]) == 2 and all(v >= 0.8 for _, v in m["matches"].values())
    assert match_fruits(truth, no_core, min_px=5)["matches"].__len__() <= 1  # one merged blob: at most one match


def test_segmentation_from_outputs_scales_instances_and_ripeness():
    h, w = working_size(640, 480)[::-1]
    logits = np.zeros((3, h, w), np.float32)
    logits[0] = 1.0
    cv2.circle(logits[1], (100, 100), 30, 5.0, -1)
    ripe = np.zeros((3, h, w), np.float32)
    ripe[2] = 4.0
    core = np.full((1, h, w), -4.0, np.float32)
    cv2.circle(core[0], (100, 100), 10, 4.0, -1)
    seg = segmentation_from_outputs(logits, ripe, core, 480, 640)
    assert seg.mask.shape == (480, 640) and len(seg.fruits) == 1
    f = seg.fruits[0]
    assert f.ripeness == "ripe" and abs(f.centroid[0] - 200) < 3 and abs(f.centroid[1] - 200) < 3
    assert np.all(seg.instances[seg.mask != CLASS_TOMATO] == 0) and seg.instances[200, 200] == f.id
    assert seg.ripeness_map()[200, 200] == 2 and seg.ripeness_map()[0, 0] == -1


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "harvest", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def test_eval_photos_scores_writes_masks_and_a_picture(tmp_path):
    root = supervisely(tmp_path / "s")
    out = tmp_path / "out"
    r = _cli("eval-photos", "--data", str(root), "--format", "supervisely", "--json", str(out / "s.json"),
             "--masks-out", str(out / "masks"))
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "s.json").read_text())
    for k in ("images", "tomato_iou", "fruit_recall", "ripeness_accuracy", "ms_per_image"):
        assert k in res
    assert res["images"] == 2 and res["fruits_labelled"] == 4  # the 8 px fruit is under 32²
    for name in ("a.jpg", "b.jpg"):
        m = cv2.imread(str(out / "masks" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert m.shape == (H, W) and m.dtype == np.uint8 and set(np.unique(m)) <= {0, 1, 2}
    assert cv2.imread(str(out / "s.png")) is not None
    bad = _cli("eval-photos", "--data", str(tmp_path / "nowhere"))
    assert bad.returncode == 2 and "no such folder" in bad.stderr
    wrong = _cli("eval-photos", "--data", str(root), "--format", "coco")
    assert wrong.returncode == 2 and "COCO" in wrong.stderr
