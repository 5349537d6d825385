"""Segmenter: metrics, the shared pre-processing, a tiny training run, ONNX export, parity and the
checked runtime.

The default tier trains one tiny epoch (2 frames, width 4) and exports that model; the longer
run with its resume is `slow`."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from controller.runtime import FINGERPRINT_KEY, ModelError
from controller.segmentation import INPUT_HEIGHT, INPUT_WIDTH, OnnxSegmenter, confusion, logits_to_mask, preprocess, seg_metrics


def test_metrics_from_the_confusion_matrix():
    truth = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    pred = np.array([0, 0, 0, 1, 1, 1, 2, 0])
    conf = confusion(pred, truth)
    assert conf.tolist() == [[3, 1, 0], [0, 2, 0], [1, 0, 1]]
    m = seg_metrics(conf)
    assert m["pixel_accuracy"] == pytest.approx(6 / 8)
    assert m["iou"]["background"] == pytest.approx(3 / 5) and m["iou"]["tomato"] == pytest.approx(2 / 3)
    assert m["iou"]["branch"] == pytest.approx(1 / 2)
    pe = (4 * 4 + 2 * 3 + 2 * 1) / 64
    assert m["kappa"] == pytest.approx((6 / 8 - pe) / (1 - pe))
    perfect = seg_metrics(confusion(truth, truth))
    assert perfect["miou"] == 1.0 and perfect["kappa"] == 1.0


def test_preprocess_checks_its_input():
    depth = np.full((480, 640), 700, np.uint16)
    depth[0, 0] = 0
    x = preprocess(np.zeros((480, 640, 3), np.uint8), depth)
    assert x.shape == (1, 4, INPUT_HEIGHT, INPUT_WIDTH) and x.dtype == np.float32
    assert abs(x[0, 3, 5, 5]) < 1e-6 and x[0, 3, 0, 0] < -2  # 0.7 m → 0; a hole stands out
    assert np.allclose(preprocess(np.zeros((480, 640, 3), np.uint8), depth / 1000.0), x, atol=1e-5)  # mm or m
    for bad in (np.zeros((480, 640), np.uint8), np.zeros((480, 640, 3), np.float32), "frame"):
        with pytest.raises(ValueError, match="colour image"):
            preprocess(bad, depth)
    for bad in (np.zeros((240, 320), np.uint16), np.zeros((480, 640), np.int32), "depth"):
        with pytest.raises(ValueError, match="depth"):
            preprocess(np.zeros((480, 640, 3), np.uint8), bad)
    none = preprocess(np.zeros((480, 640, 3), np.uint8))  # a photo: every pixel a missing return
    assert np.allclose(none[0, 3], x[0, 3, 0, 0]) and np.allclose(none[0, :3], x[0, :3])
    portrait = preprocess(np.zeros((1008, 756, 3), np.uint8))
    assert portrait.shape == (1, 4, 512, 384)  # half size, the aspect kept
    assert preprocess(np.zeros((3024, 4032, 3), np.uint8)).shape == (1, 4, 384, 512)  # at most 512×384


def test_logits_to_mask_upsamples():
    logits = np.zeros((3, 240, 320), np.float32)
    logits[1, :, :160] = 5.0
    logits[2, :, 160:] = 5.0
    m = logits_to_mask(logits, 480, 640)
    assert m.shape == (480, 640) and m[:, :300].max() == 1 and m[:, 340:].min() == 2


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One epoch of one batch: 2 training frames, 1 validation frame, the narrowest network."""
    from sim.dataset import write_split
    from sim.train_seg import SegArgs, train_segmenter

    d = tmp_path_factory.mktemp("seg-tiny")
    write_split("train", 2, d / "frames", progress=False)
    write_split("val", 1, d / "frames", progress=False)
    args = SegArgs(data=(f"synthetic:{d / 'frames'}",), run=str(d / "run"), epochs=1, steps_per_epoch=1, batch=2,
                   width=4, threads=1)
    run = train_segmenter(args)
    return d, run, args


def test_one_tiny_epoch_checkpoints_refuses_to_overwrite_and_resumes(tiny):
    import csv

    import torch as th

    from sim.train_seg import SegArgs, train_segmenter

    d, run, args = tiny
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1]
    miou = [k for k in rows[0] if k.endswith("_miou")]
    assert miou and float(rows[0]["loss"]) > 0 and 0.0 <= float(rows[0][miou[0]]) <= 1.0
    assert (run / "best.pt").exists() and (run / "last.pt").exists() and (run / "curves.png").exists()
    before = th.load(run / "last.pt", weights_only=False)
    assert before["epoch"] == 1
    with pytest.raises(ValueError, match="already holds a run"):
        train_segmenter(args)
    with pytest.raises(ValueError, match="width-4 v2 segmenter, not width 8"):
        train_segmenter(SegArgs(**{**args.__dict__, "epochs": 2, "width": 8, "resume": True}))
    assert len((run / "metrics.csv").read_text().splitlines()) == 2, "a refused run wrote metrics"
    train_segmenter(SegArgs(**{**args.__dict__, "epochs": 2, "resume": True}))
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]  # one more epoch, from the checkpoint
    after = th.load(run / "last.pt", weights_only=False)
    assert after["epoch"] == 2
    same = [k for k in before["model"] if th.equal(before["model"][k], after["model"][k])
            and before["model"][k].is_floating_point() and not k.endswith(("running_mean", "running_var"))]
    assert not same, f"the resumed epoch did not update {same}"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from sim.dataset import write_split
    from sim.train_seg import SegArgs, train_segmenter

    d = tmp_path_factory.mktemp("seg")
    write_split("train", 4, d / "frames", progress=False)
    write_split("val", 2, d / "frames", progress=False)
    args = SegArgs(data=(f"synthetic:{d / 'frames'}",), run=str(d / "run"), epochs=2, steps_per_epoch=2, batch=2,
                   width=8, threads=1)
    run = train_segmenter(args)
    return d, run, args


def test_a_ripe_call_less_sure_than_the_gate_is_turning_and_the_gate_is_scored():
    from controller.photo_eval import ripe_gate
    from controller.segmentation import FruitDetection, Segmentation

    def fruit(k: int, probs: tuple) -> FruitDetection:
        stage = ("green", "turning", "ripe")[int(np.argmax(probs))]
        return FruitDetection(k, stage, probs, 100, (0, 0, 10, 10), (5.0, 5.0))

    sure, unsure, turning = fruit(1, (0.0, 0.1, 0.9)), fruit(2, (0.0, 0.4, 0.6)), fruit(3, (0.1, 0.8, 0.1))
    assert [f.stage(0.7) for f in (sure, unsure, turning)] == ["ripe", "turning", "turning"]
    assert [f.stage() for f in (sure, unsure, turning)] == ["ripe", "ripe", "turning"]
    inst = np.array([[1, 2, 3, 0]], np.int32)
    seg = Segmentation(mask=(inst > 0).astype(np.uint8), instances=inst, fruits=[sure, unsure, turning])
    assert seg.ripeness_map().tolist() == [[2, 2, 1, -1]] and seg.ripeness_map(0.7).tolist() == [[2, 1, 1, -1]]
    gate = ripe_gate([("ripe", sure), ("turning", unsure), ("ripe", unsure), ("turning", turning)], (0.5, 0.7))
    assert gate["unripe"] == 2 and gate["ripe"] == 2
    assert gate["0.50"] == {"unripe_called_ripe": 1, "ripe_kept": 1.0}
    assert gate["0.70"] == {"unripe_called_ripe": 0, "ripe_kept": 0.5}


@pytest.mark.slow
def test_training_writes_checkpoints_curves_and_resumes(trained):
    from sim.train_seg import SegArgs, train_segmenter

    d, run, args = trained
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3 and "_miou" in rows[0]
    assert (run / "best.pt").exists() and (run / "curves.png").exists()
    with pytest.raises(ValueError, match="already holds a run"):
        train_segmenter(args)
    more = SegArgs(**{**args.__dict__, "epochs": 3, "resume": True})
    train_segmenter(more)
    assert len((run / "metrics.csv").read_text().splitlines()) == 4  # one more epoch, not three


def test_export_parity_and_checked_runtime(tiny, tmp_path):
    """Parity is about the export, not the training: the tiny epoch's network serves."""
    from export.segmenter import argmax_parity, export_segmenter
    from sim.dataset import FrameRenderer
    from sim.train_seg import load_segmenter

    _, run, _ = tiny
    model = load_segmenter(run / "best.pt")
    path = tmp_path / "segmenter.onnx"
    card = export_segmenter(model, path, {"trained": "test"})
    onnx.checker.check_model(onnx.load(str(path)))
    with FrameRenderer() as r:
        frames = [(f.rgb, f.depth) for f in (r.render(s).frame for s in (900_500, 900_501))]
    par = argmax_parity(model, path, frames)
    assert par["argmax_agreement"] >= 0.999 and par["max_abs_logit_diff"] < 1e-3
    seg = OnnxSegmenter(path)
    mask = seg(*frames[0])
    assert mask.shape == (480, 640) and mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 1, 2}
    # a corrupted file and a foreign fingerprint are refused
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    bad.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="SHA-256"):
        OnnxSegmenter(bad)
    m = onnx.load(str(path))
    for p in m.metadata_props:
        if p.key == FINGERPRINT_KEY:
            fp = json.loads(p.value)
            fp["channels"] = ["R", "G", "B"]
            p.value = json.dumps(fp)
    foreign = tmp_path / "foreign.onnx"
    onnx.save(m, str(foreign))
    from controller.runtime import sha256_file
    from controller.signing import write_signed_card

    # signed (this run's key, as the export): the fingerprint check itself must refuse it
    write_signed_card(foreign.with_suffix(".json"), {**card, "sha256": sha256_file(foreign)})
    with pytest.raises(ModelError, match="different channels"):
        OnnxSegmenter(foreign)


def test_training_mixes_rendered_frames_and_labelled_photos(tiny, tmp_path):
    """Photos train tomato against the rest (their peduncles are not labelled); a set too small to
    hold a photo out is trained on and said not to be validated."""
    import csv

    from sim.train_seg import SegArgs, parse_sources, train_segmenter
    from tests.test_photos import supervisely

    d, _, _ = tiny
    photos = supervisely(tmp_path / "photos", names=tuple(f"IMG_{i:04d}.jpg" for i in range(12)))
    args = SegArgs(data=(f"synthetic:{d / 'frames'}", f"real:{photos}:supervisely"), run=str(tmp_path / "run"),
                   epochs=1, steps_per_epoch=2, batch=4, width=4, threads=1, real_share=0.5)
    run = train_segmenter(args)
    row = next(csv.DictReader((run / "metrics.csv").open()))
    assert any(k.startswith("real_photos") and k.endswith("_tomato_iou") for k in row)
    card = json.loads((run / "args.json").read_text())
    assert any(k.startswith("real:") for k in card["sets"])
    for bad, why in (("photos:/x", "expected synthetic"), (f"real:{tmp_path / 'none'}", "does not exist")):
        with pytest.raises(ValueError, match=why):
            parse_sources((bad,))


def test_ripeness_gates_what_the_localizer_picks():
    """A fruit whose stage is not in `pick` is seen, counted, and never the target."""
    from controller.perception import Localizer, NoTarget
    from sim.camera import DEFAULT_EYE, DEFAULT_TARGET, CameraConfig, render
    from sim.sampler import SceneSampler
    from sim.world import HarvestWorld

    with HarvestWorld() as w:
        scene = SceneSampler(world=w).sample(1_000_000)
        w.load_scene(scene)
        cfg = CameraConfig(eye=DEFAULT_EYE, target=DEFAULT_TARGET)
        f = render(w, cfg)
    depth = np.clip(np.round(f.depth * 1000), 0, 65535).astype(np.uint16)
    loc = Localizer(f.intrinsics, f.cam_to_robot)
    ripe = np.where(f.mask == 1, 2, -1).astype(np.int8)
    got = loc.locate(depth, f.mask, ripe, ("ripe",))
    assert not isinstance(got, NoTarget) and got.details["ripeness"] == "ripe" and got.details["seen"] == {"ripe": 1}
    green = np.where(f.mask == 1, 0, -1).astype(np.int8)
    left = loc.locate(depth, f.mask, green, ("ripe",))
    assert isinstance(left, NoTarget) and "no fruit ripe enough" in left.reason and left.seen == {"green": 1}
    assert not isinstance(loc.locate(depth, f.mask, green, ("green", "ripe")), NoTarget)


@pytest.mark.slow
def test_int8_export_keeps_the_metadata_and_the_classes(tiny, tmp_path):
    """The 8-bit network opens through the same checked runtime and agrees with the float one."""
    from export.segmenter import argmax_parity, export_segmenter
    from sim.dataset import FrameRenderer
    from sim.train_seg import load_segmenter

    _, run, _ = tiny
    model = load_segmenter(run / "best.pt")
    with FrameRenderer() as r:
        frames = [(f.rgb, f.depth) for f in (r.render(s).frame for s in (900_502, 900_503, 900_504))]
    i8 = tmp_path / "i8.onnx"
    card = export_segmenter(model, i8, {"trained": "test"}, calibration=frames[:2])
    assert card["precision"] == "int8" and card["quantisation"]["calibration_frames"] == 2
    ops = {n.op_type for n in onnx.load(str(i8)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    seg = OnnxSegmenter(i8, threads=1)
    assert seg.fingerprint["channels"] == ["R", "G", "B", "depth (optional)"]
    par = argmax_parity(model, i8, frames[2:])  # against the float network in torch
    assert par["argmax_agreement"] > 0.9, par
    assert seg(frames[2][0], None).shape == (480, 640)  # colour alone, as for a photo
    assert not (tmp_path / "i8.float.onnx").exists()


def test_architectures_load_from_their_checkpoints(tmp_path):
    import torch as th

    from sim.segnet import UNetLite
    from sim.train_seg import load_segmenter

    x = th.randn(1, 4, 64, 96)
    for arch in ("v1", "v2"):
        th.manual_seed(0)
        net = UNetLite(8, arch=arch).eval()
        th.save({"model": net.state_dict(), "width": 8, **({"arch": arch} if arch == "v2" else {})},
                tmp_path / f"{arch}.pt")  # an earlier (v1) checkpoint names no architecture
        back = load_segmenter(tmp_path / f"{arch}.pt")
        assert back.arch == arch
        with th.inference_mode():
            assert th.allclose(back(x)[0], net(x)[0])
    with th.inference_mode():  # same weights, other layout: another function
        assert not th.allclose(load_segmenter(tmp_path / "v1.pt")(x)[0], load_segmenter(tmp_path / "v2.pt")(x)[0])
    with pytest.raises(ValueError, match="unknown segmenter architecture"):
        UNetLite(8, arch="v3")
