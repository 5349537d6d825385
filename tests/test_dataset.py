"""Rendered RGB-D dataset: layout, labels, seed splits, resume, and the camera noise model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sim.dataset import FrameRenderer, read_index, visible_fraction, write_split
from sim.sensor_noise import AXIAL_K, noisy_depth


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("frames")
    index = write_split("train", 3, out, progress=False)
    return out / "train", index


def test_layout_and_index(split):
    root, index = split
    assert index["complete"] and index["count"] == 3 and index["seeds"] == [0, 3]
    assert json.loads((root / "index.json").read_text())["classes"] == {"0": "background", "1": "tomato", "2": "branch"}
    frames = read_index(root)
    assert [f["seed"] for f in frames] == [0, 1, 2]
    for f in frames:
        rgb = cv2.imread(str(root / f["files"]["color"]), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(root / f["files"]["depth"]), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(root / f["files"]["mask"]), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
        assert depth.shape == (480, 640) and depth.dtype == np.uint16
        assert set(np.unique(mask)) <= {0, 1, 2} and (mask == 1).sum() > 500 and (mask == 2).sum() > 100
        t = np.array(f["cam_to_robot"])
        assert t.shape == (4, 4) and np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert f["intrinsics"]["fx"] == 615.0 and len(f["truth"]["tomato_center"]) == 3
        # the depth of tomato pixels is near the distance of the true centre (front surface, mm)
        z = depth[(mask == 1) & (depth > 0)] / 1000.0
        c = np.linalg.inv(t) @ np.append(f["truth"]["tomato_center"], 1.0)
        assert abs(np.median(z) - (c[2] - 0.6 * f["truth"]["tomato_radius"])) < 0.03


def test_resume_skips_rendered_frames(split, tmp_path):
    root, _ = split
    before = (root / "frames.jsonl").read_text()
    write_split("train", 3, root.parent, progress=False)
    assert (root / "frames.jsonl").read_text() == before  # nothing rendered twice


def test_a_cut_index_line_is_rendered_again(tmp_path):
    write_split("val", 2, tmp_path, progress=False)
    lines = (tmp_path / "val" / "frames.jsonl").read_text().splitlines()
    (tmp_path / "val" / "frames.jsonl").write_text(lines[0] + "\n" + lines[1][:40])  # a crash mid-write
    with pytest.raises(ValueError, match="malformed frame record"):
        read_index(tmp_path / "val")
    (tmp_path / "val" / "frames.jsonl").write_text(lines[0] + "\n")
    write_split("val", 2, tmp_path, progress=False)
    assert [f["seed"] for f in read_index(tmp_path / "val")] == [900_000, 900_001]


def test_splits_keep_to_their_seed_ranges(tmp_path):
    with pytest.raises(ValueError, match="leave the train range"):
        write_split("train", 10, tmp_path, start=899_995, progress=False)
    with pytest.raises(ValueError, match="leave the test range"):
        write_split("test", 1, tmp_path, start=999_999, progress=False)
    with pytest.raises(ValueError, match="unknown split"):
        write_split("holdout", 1, tmp_path, progress=False)
    with pytest.raises(ValueError, match="no frames.jsonl"):
        read_index(tmp_path / "nothing")


def test_frames_are_reproducible_and_varied():
    with FrameRenderer() as r:
        a, b, c = r.render(5), r.render(5), r.render(6)
        plain = r.render(5, randomise=False)
    assert np.array_equal(a.frame.rgb, b.frame.rgb) and np.array_equal(a.frame.depth, b.frame.depth)
    assert not np.array_equal(a.frame.rgb, c.frame.rgb)
    assert a.appearance and not plain.appearance
    assert 0.0 < visible_fraction(a) <= 1.0 and visible_fraction(plain) > 0.9


def test_depth_noise_grows_with_distance_and_leaves_holes():
    rng = np.random.default_rng(0)
    flat = np.zeros((240, 320))
    flat[:, :160], flat[:, 160:] = 0.5, 1.0
    noisy = noisy_depth(flat, rng)
    near, far = noisy[20:220, 20:140], noisy[20:220, 180:300]
    s_near, s_far = near[near > 0].std(), far[far > 0].std()
    assert s_far > 2.5 * s_near  # σ ∝ z²: ×4 from 0.5 m to 1.0 m
    assert abs(s_far - AXIAL_K * 1.0) < 0.6 * AXIAL_K
    edge = noisy[:, 157:163]
    assert (edge == 0).mean() > 0.3  # holes along the depth jump
    assert (noisy[flat == 0] == 0).all()  # no return stays no return
